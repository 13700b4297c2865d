"""The explorer interface: how the behaviour policy differs from the agent's own policy."""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any

import numpy as np

from pnoise_cli.agents.base import Agent


class Explorer(ABC):
    """Chooses training actions. Evaluation never goes through an explorer: it calls
    ``agent.eval_action`` directly, so noise is truly off there."""

    def __init__(self, agent: Agent, rng: np.random.Generator) -> None:
        self.agent = agent
        self.rng = rng

    def on_episode_start(self, episode: int) -> None:
        """Called before training episode ``episode`` (0-based)."""

    @abstractmethod
    def select_action(self, obs: np.ndarray) -> Any:
        """The behaviour action in ``obs``."""

    def after_step(self, global_step: int) -> None:
        """Called after each training env step (``global_step`` counts from 1)."""

    def state(self) -> dict[str, float | None]:
        """What to store with each episode (its ``explorer_state``; ``epsilon``, ``sigma`` and
        ``distance`` also fill the episode columns of those names). None: not applicable."""
        return {}

    def state_dict(self) -> dict[str, Any]:
        return {}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        pass
