"""Uniformly random actions while the agent warms up its replay memory, then the real explorer.

Thesis 5.2.2 (Atari): "In all cases, we perform 50 000 random actions to collect initial data
for the replay buffer before training starts." The agent says when warm-up is over
(``agent.warming_up``, from the transitions it has stored), so a trained agent loaded for
evaluation is never in warm-up.

The registry wraps the run's explorer in one of these when ``config.agent.random_warmup`` is
set: :class:`VectorRandomWarmup` for the training loop's vector explorer, :class:`RandomWarmup`
for a single-env one. Both draw the random action from the explorer stream the wrapped explorer
uses too, one draw per env in env order, so with one env they draw the same numbers.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from pnoise_cli.agents.base import Agent
from pnoise_cli.explorers.vector import VectorExplorer


def warming_up(agent: Agent) -> bool:
    return bool(getattr(agent, "warming_up", False))


class VectorRandomWarmup:
    """Wraps the vector explorer ``inner``: while ``agent.warming_up``, a uniform random action
    for each of the K envs (drawn in env order), ``inner``'s actions after. Episode starts,
    steps and state always go to ``inner`` (its eps schedule counts from step 0, as "anneal eps over
    the first 1 000 000 steps" reads; parameter noise perturbs as usual)."""

    def __init__(self, inner: VectorExplorer, agent: Agent, rng: np.random.Generator) -> None:
        self.inner = inner
        self.agent = agent
        self.rng = rng
        self.num_envs = inner.num_envs

    def on_env_episode_start(self, env_index: int, episode: int) -> None:
        self.inner.on_env_episode_start(env_index, episode)

    def select_actions(self, obs: Any) -> np.ndarray:
        if warming_up(self.agent):
            return np.stack([np.asarray(self.agent.random_action(self.rng)) for _ in range(self.num_envs)])
        return self.inner.select_actions(obs)

    def after_step(self, vector_step: int) -> None:
        self.inner.after_step(vector_step)

    def state(self) -> dict[str, float | None]:
        return self.inner.state()

    def state_dict(self) -> dict[str, Any]:
        return self.inner.state_dict()

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.inner.load_state_dict(state)
