"""Action space noise: none, eps-greedy (eq. 4.1), Boltzmann (eq. 4.2), Gaussian (eq. 4.3) and
Ornstein-Uhlenbeck (correlated, Lillicrap et al. 2015)."""

from __future__ import annotations

from typing import Any

import numpy as np

from pnoise_cli.agents.base import Agent
from pnoise_cli.config.run_config import (
    BoltzmannConfig,
    EpsGreedyConfig,
    GaussianConfig,
    OrnsteinUhlenbeckConfig,
)
from pnoise_cli.explorers.base import Explorer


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
            return self.agent.random_action(self.rng)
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


class GaussianActionNoise(Explorer):
    """a = pi(s) + N(0, sigma^2 I) (eq. 4.3), clipped to the normalized bounds [-1, 1]."""

    def __init__(self, agent: Agent, rng: np.random.Generator, config: GaussianConfig) -> None:
        super().__init__(agent, rng)
        if config.sigma < 0:
            raise ValueError(f"Gaussian sigma must be >= 0, got {config.sigma}")
        self.config = config

    def select_action(self, obs: np.ndarray) -> np.ndarray:
        action = self.agent.behaviour_action(obs)
        noise = self.rng.normal(0.0, self.config.sigma, size=np.shape(action))
        return np.clip(action + noise, -1.0, 1.0).astype(np.float32)

    def state(self) -> dict[str, float | None]:
        return {"sigma": self.config.sigma}


class OrnsteinUhlenbeckNoise(Explorer):
    """a_t = pi(s_t) + x_t with x_{t+1} = x_t + theta (0 - x_t) dt + sigma sqrt(dt) N(0, I),
    x reset to 0 at every episode start (thesis 5.3.2; the reference's dt = 1e-2)."""

    def __init__(self, agent: Agent, rng: np.random.Generator, config: OrnsteinUhlenbeckConfig) -> None:
        super().__init__(agent, rng)
        if config.sigma < 0 or config.theta < 0 or config.dt <= 0:
            raise ValueError("Ornstein-Uhlenbeck needs sigma >= 0, theta >= 0 and dt > 0")
        self.config = config
        self.x: np.ndarray | None = None

    def on_episode_start(self, episode: int) -> None:
        self.x = None

    def next_noise(self, shape: tuple[int, ...]) -> np.ndarray:
        c = self.config
        x = np.zeros(shape) if self.x is None else self.x
        self.x = x + c.theta * (0.0 - x) * c.dt + c.sigma * np.sqrt(c.dt) * self.rng.normal(size=shape)
        return self.x

    def select_action(self, obs: np.ndarray) -> np.ndarray:
        action = self.agent.behaviour_action(obs)
        return np.clip(action + self.next_noise(np.shape(action)), -1.0, 1.0).astype(np.float32)

    def state(self) -> dict[str, float | None]:
        return {"sigma": self.config.sigma}
