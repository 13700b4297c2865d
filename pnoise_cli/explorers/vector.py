"""Explorers for K parallel envs (a gymnasium vector env; thesis 5.4 uses 16 simulations).

Every explorer acts on the K observations of a vector step at once and is told when one env's
episode starts, since the K episodes need not start together.

- :class:`PerEnvExplorers`: one single-env explorer per env (action noise: each env has its own
  state, e.g. its own Ornstein-Uhlenbeck process), all drawing from the run's explorer stream.
- :class:`VectorParamNoise`: adaptive parameter noise with K perturbed copies of the policy, one
  per env, each re-sampled when *that* env's episode starts (so every env's policy stays fixed
  through its episode, thesis 4.1), and one shared sigma adapted on a separate measuring copy
  every ``adapt_interval`` env steps counted over all K envs (Algorithm 5: T_adapt = 50
  transitions, as for a single env; with 16 envs, every 3 or 4 vector steps).
"""

from __future__ import annotations

import copy
from typing import Any, Protocol

import numpy as np
import torch
from torch import nn

from pnoise_cli.agents.base import Agent
from pnoise_cli.config.run_config import ParamNoiseConfig
from pnoise_cli.explorers.base import Explorer
from pnoise_cli.explorers.param_noise import AdaptiveParamNoise


def env_slice(obs: Any, k: int) -> Any:
    """Env ``k``'s observation out of a vector env's batch (Dict observations: per key)."""
    if isinstance(obs, dict):
        return {key: value[k] for key, value in obs.items()}
    return obs[k]


class VectorExplorer(Protocol):
    """What the vector training loop needs from an explorer."""

    num_envs: int

    def on_env_episode_start(self, env_index: int, episode: int) -> None:
        """Env ``env_index`` starts training episode ``episode`` (the run's 0-based count)."""

    def select_actions(self, obs: Any) -> np.ndarray:
        """The K behaviour actions for the K observations of a vector step, shape (K, act_dim)."""

    def after_step(self, vector_step: int) -> None:
        """Called after each vector step (``vector_step`` counts from 1)."""

    def state(self) -> dict[str, float | None]: ...

    def state_dict(self) -> dict[str, Any]: ...

    def load_state_dict(self, state: dict[str, Any]) -> None: ...


class PerEnvExplorers:
    """K independent single-env explorers, env k acting through ``explorers[k]``."""

    def __init__(self, explorers: list[Explorer]) -> None:
        if not explorers:
            raise ValueError("a vector explorer needs at least one env")
        self.explorers = explorers
        self.num_envs = len(explorers)

    def on_env_episode_start(self, env_index: int, episode: int) -> None:
        self.explorers[env_index].on_episode_start(episode)

    def select_actions(self, obs: Any) -> np.ndarray:
        return np.stack([e.select_action(env_slice(obs, k)) for k, e in enumerate(self.explorers)])

    def after_step(self, vector_step: int) -> None:
        for explorer in self.explorers:
            explorer.after_step(vector_step)

    def state(self) -> dict[str, float | None]:
        return self.explorers[0].state()

    def state_dict(self) -> dict[str, Any]:
        return {"explorers": [e.state_dict() for e in self.explorers]}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        for explorer, saved in zip(self.explorers, state["explorers"], strict=True):
            explorer.load_state_dict(saved)


class VectorParamNoise(AdaptiveParamNoise):
    """Adaptive parameter noise over K envs: ``perturbed_policies[k]`` acts in env k."""

    def __init__(
        self,
        agent: Agent,
        rng: np.random.Generator,
        config: ParamNoiseConfig,
        noise_generator: torch.Generator,
        num_envs: int,
    ) -> None:
        super().__init__(agent, rng, config, noise_generator)
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        self.num_envs = num_envs
        # Separate objects from each other and from the measuring copy (AdaptiveParamNoise's).
        self.perturbed_policies: list[nn.Module] = [self.perturbed_policy] + [
            copy.deepcopy(self.perturbed_policy) for _ in range(num_envs - 1)
        ]

    def after_step(self, vector_step: int) -> None:
        """Adapt sigma every T_adapt = 50 *env* steps (transitions), as in the single-env case:
        a vector step of K envs is K env steps, so an adaptation happens each time the env-step
        count crosses a multiple of T_adapt (every ceil(50 / K) vector steps)."""
        interval = self.config.adapt_interval
        before, after = (vector_step - 1) * self.num_envs, vector_step * self.num_envs
        for _ in range(after // interval - before // interval):
            self.measure_and_adapt()

    def on_env_episode_start(self, env_index: int, episode: int) -> None:
        """theta~_k <- theta + N(0, sigma^2 I) (eq. 4.4) for env ``env_index`` only."""
        self.perturb(self.perturbed_policies[env_index])

    def on_episode_start(self, episode: int) -> None:
        self.on_env_episode_start(0, episode)

    def select_actions(self, obs: Any) -> np.ndarray:
        actions = []
        for k, policy in enumerate(self.perturbed_policies):
            if self.config.eps > 0 and self.rng.random() < self.config.eps:
                actions.append(np.asarray(self.agent.random_action(self.rng), dtype=np.float32))
            else:
                actions.append(self.agent.act_with(policy, env_slice(obs, k)))
        return np.stack(actions)
