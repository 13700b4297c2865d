"""The action-space exploration of the Fetch experiments (thesis 5.4.1.1, Table 5.4), after
Andrychowicz et al. (2017): "With probability eps, we take a completely random action by
uniformly sampling from the action space, and with probability 1 - eps, we execute the action
predicted by the policy plus the additive Gaussian noise" (eps = 0.2, sigma = 0.1)."""

from __future__ import annotations

import numpy as np

from pnoise_cli.agents.base import Agent
from pnoise_cli.config.run_config import EpsGaussianConfig
from pnoise_cli.explorers.base import Explorer


class EpsGaussianNoise(Explorer):
    """a = uniform over [-1, 1]^d with probability eps, else clip(pi(s) + N(0, sigma^2 I), -1, 1),
    in the agent's normalized action space."""

    def __init__(self, agent: Agent, rng: np.random.Generator, config: EpsGaussianConfig) -> None:
        super().__init__(agent, rng)
        if not 0.0 <= config.eps <= 1.0 or config.sigma < 0:
            raise ValueError(
                f"eps-gaussian needs 0 <= eps <= 1, sigma >= 0; got {config.eps}, {config.sigma}"
            )
        self.config = config

    def select_action(self, obs: object) -> np.ndarray:
        if self.rng.random() < self.config.eps:
            return np.asarray(self.agent.random_action(self.rng), dtype=np.float32)
        action = self.agent.behaviour_action(obs)
        noise = self.rng.normal(0.0, self.config.sigma, size=np.shape(action))
        return np.clip(action + noise, -1.0, 1.0).astype(np.float32)

    def state(self) -> dict[str, float | None]:
        return {"epsilon": self.config.eps, "sigma": self.config.sigma}
