"""Action space noise: none, eps-greedy (eq. 4.1), Boltzmann (eq. 4.2)."""

from __future__ import annotations

from typing import Any

import numpy as np

from pnoise_cli.agents.base import Agent
from pnoise_cli.config import BoltzmannConfig, EpsGreedyConfig
from pnoise_cli.explorers.base import Explorer, random_action


class NoExplorer(Explorer):
    """The agent's behaviour policy as it is (Bootstrapped DQN explores through its heads)."""

    def select_action(self, obs: np.ndarray) -> Any:
        return self.agent.behaviour_action(obs)


def linear_schedule(start: float, end: float, length: int, t: int) -> float:
    """``start`` at t = 0, moving linearly to ``end`` at t = length, then constant."""
    if length <= 0:
        return end
    return start + (end - start) * min(t / length, 1.0)


class EpsGreedy(Explorer):
    """With probability eps a uniformly random action, else the greedy one (eq. 4.1)."""

    def __init__(self, agent: Agent, rng: np.random.Generator, config: EpsGreedyConfig) -> None:
        super().__init__(agent, rng)
        if config.anneal_unit not in ("episodes", "steps"):
            raise ValueError(f"anneal_unit must be 'episodes' or 'steps', got {config.anneal_unit!r}")
        self.config = config
        self.episode = 0
        self.steps = 0

    @property
    def epsilon(self) -> float:
        c = self.config
        t = self.episode if c.anneal_unit == "episodes" else self.steps
        return linear_schedule(c.eps_start, c.eps_end, c.anneal_length, t)

    def on_episode_start(self, episode: int) -> None:
        self.episode = episode

    def after_step(self, global_step: int) -> None:
        self.steps = global_step

    def select_action(self, obs: np.ndarray) -> Any:
        if self.rng.random() < self.epsilon:
            return random_action(self.agent.action_space, self.rng)
        return self.agent.behaviour_action(obs)

    def state(self) -> dict[str, float | None]:
        return {"epsilon": self.epsilon}

    def state_dict(self) -> dict[str, Any]:
        return {"episode": self.episode, "steps": self.steps}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.episode, self.steps = int(state["episode"]), int(state["steps"])


class Boltzmann(Explorer):
    """Sample a ~ softmax(Q(s, .) / T) (eq. 4.2 with a temperature T)."""

    def __init__(self, agent: Agent, rng: np.random.Generator, config: BoltzmannConfig) -> None:
        super().__init__(agent, rng)
        if config.temperature <= 0:
            raise ValueError(f"Boltzmann temperature must be > 0, got {config.temperature}")
        self.config = config

    def select_action(self, obs: np.ndarray) -> int:
        logits = self.agent.action_values(obs).astype(np.float64) / self.config.temperature
        probs = np.exp(logits - logits.max())
        probs /= probs.sum()
        return int(self.rng.choice(len(probs), p=probs))
