"""Uniformly random actions while the agent warms up its replay memory, then the real explorer.

Thesis 5.2.2 (Atari): "In all cases, we perform 50 000 random actions to collect initial data
for the replay buffer before training starts." The agent says when warm-up is over
(``agent.warming_up``, from the transitions it has stored), so a trained agent loaded for
evaluation is never in warm-up.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from pnoise_cli.agents.base import Agent
from pnoise_cli.explorers.base import Explorer


class RandomWarmup(Explorer):
    """Wraps ``inner``: uniform random actions while ``agent.warming_up``, ``inner``'s after.
    Episode starts, steps and state always go to ``inner`` (its eps schedule counts from step 0,
    as "anneal eps over the first 1 000 000 steps" reads; parameter noise perturbs as usual)."""

    def __init__(self, inner: Explorer, agent: Agent, rng: np.random.Generator) -> None:
        super().__init__(agent, rng)
        self.inner = inner

    def on_episode_start(self, episode: int) -> None:
        self.inner.on_episode_start(episode)

    def select_action(self, obs: np.ndarray) -> Any:
        if getattr(self.agent, "warming_up", False):
            return self.agent.random_action(self.rng)
        return self.inner.select_action(obs)

    def after_step(self, global_step: int) -> None:
        self.inner.after_step(global_step)

    def state(self) -> dict[str, float | None]:
        return self.inner.state()

    def state_dict(self) -> dict[str, Any]:
        return self.inner.state_dict()

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.inner.load_state_dict(state)
