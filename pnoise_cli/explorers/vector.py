"""Explorers for K parallel envs (a gymnasium vector env; thesis 5.4 uses 16 simulations). The
training loop acts through one of these for every run, K = 1 included.

Every explorer acts on the K observations of a vector step at once and is told when one env's
episode starts, since the K episodes need not start together.

- :class:`PerEnvExplorers`: one single-env explorer per env (action noise: each env has its own
  state, e.g. its own Ornstein-Uhlenbeck process), all drawing from the run's explorer stream.
  Every explorer whose spec has no ``vector_factory`` runs this way.
- Parameter noise has its own (``explorers.param_noise.VectorParamNoise``): one perturbed copy
  of the policy per env and one shared adapted sigma.
- ``explorers.warmup.VectorRandomWarmup`` wraps either with the Atari agents' random warm-up.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Protocol

import numpy as np

from pnoise_cli.explorers.base import Explorer


def env_slice(obs: Any, k: int) -> Any:
    """Env ``k``'s observation out of a vector env's batch (Dict observations: per key)."""
    if isinstance(obs, Mapping):
        return {key: value[k] for key, value in obs.items()}
    return obs[k]


class VectorExplorer(Protocol):
    """What the training loop needs from an explorer of K envs (K = 1 for a single env)."""

    num_envs: int

    def on_env_episode_start(self, env_index: int, episode: int) -> None:
        """Env ``env_index`` starts training episode ``episode`` (the run's 0-based count)."""

    def select_actions(self, obs: Any) -> np.ndarray:
        """The K behaviour actions for the K observations of a vector step: shape (K,) for
        discrete actions, (K, act_dim) for continuous ones."""

    def after_step(self, vector_step: int) -> None:
        """Called after each vector step (``vector_step`` counts from 1; K env steps each)."""

    def state(self) -> dict[str, float | None]:
        """What to store with each episode (see ``Explorer.state``)."""

    def state_dict(self) -> dict[str, Any]: ...

    def load_state_dict(self, state: dict[str, Any]) -> None: ...


class PerEnvExplorers:
    """K independent single-env explorers, env k acting through ``explorers[k]``."""

    def __init__(self, explorers: list[Explorer]) -> None:
        assert explorers, "a vector explorer needs at least one env"
        self.explorers = explorers
        self.num_envs = len(explorers)

    def on_env_episode_start(self, env_index: int, episode: int) -> None:
        self.explorers[env_index].on_episode_start(episode)

    def select_actions(self, obs: Any) -> np.ndarray:
        return np.asarray([e.select_action(env_slice(obs, k)) for k, e in enumerate(self.explorers)])

    def after_step(self, vector_step: int) -> None:
        for explorer in self.explorers:
            explorer.after_step(vector_step)

    def state(self) -> dict[str, float | None]:
        return self.explorers[0].state()

    def state_dict(self) -> dict[str, Any]:
        return {"explorers": [e.state_dict() for e in self.explorers]}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        # A checkpoint of a single-env explorer (written before every run trained through a
        # vector env) holds that explorer's own state: it applies to each env's copy.
        saved_states = state["explorers"] if "explorers" in state else [state] * self.num_envs
        for explorer, saved in zip(self.explorers, saved_states, strict=True):
            explorer.load_state_dict(saved)
