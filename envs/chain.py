"""The chain of thesis section 5.1 (Osband et al. 2016), a scalable test of deep exploration.

States s_1 ... s_N in a line; the agent starts in s_2 and chooses left (0) or right (1). The ends
are self-connected: left in s_1 stays in s_1, right in s_N stays in s_N. Entering (or staying in)
s_1 pays 0.001 and s_N pays 1; everything else pays 0. An episode lasts N + 9 steps.
The observation is the thermometer code phi(s_n) = (1{x <= n})_{x=1..N} of thesis 5.1.1.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

LEFT, RIGHT = 0, 1
REWARD_LEFT_END = 0.001
REWARD_RIGHT_END = 1.0
MIN_LENGTH = 4  # thesis 5.1: N > 3


class ChainEnv(gym.Env[np.ndarray, int | np.integer]):
    """Chain of length ``n`` with horizon ``n + 9``; the episode ends truncated at the horizon."""

    # gym.Env declares metadata as an instance attribute: ClassVar would be an incompatible override.
    metadata: dict[str, Any] = {"render_modes": ["ansi"]}  # noqa: RUF012

    def __init__(self, n: int = 10, render_mode: str | None = None) -> None:
        if not isinstance(n, int | np.integer) or isinstance(n, bool):
            raise ValueError(f"chain length n must be an integer, got {n!r}")
        if n < MIN_LENGTH:
            raise ValueError(f"chain length n must be >= {MIN_LENGTH} (thesis 5.1), got {n}")
        self.n = int(n)
        self.horizon = self.n + 9
        self.render_mode = render_mode
        self.observation_space = spaces.Box(0.0, 1.0, shape=(self.n,), dtype=np.float32)
        self.action_space = spaces.Discrete(2)
        self._state = 2  # 1-based index of the current state
        self._t = 0
        # Thermometer codes for every state, built once: row k-1 is phi(s_k).
        self._codes = np.tril(np.ones((self.n, self.n), dtype=np.float32))

    @property
    def state(self) -> int:
        """The current state's 1-based index."""
        return self._state

    def _observation(self) -> np.ndarray:
        return self._codes[self._state - 1].copy()

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        self._state = 2
        self._t = 0
        return self._observation(), {"state": self._state}

    def step(self, action: int | np.integer) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if action == RIGHT:
            self._state = min(self._state + 1, self.n)
        elif action == LEFT:
            self._state = max(self._state - 1, 1)
        else:
            raise ValueError(f"chain action must be 0 (left) or 1 (right), got {action!r}")
        self._t += 1
        if self._state == self.n:
            reward = REWARD_RIGHT_END
        elif self._state == 1:
            reward = REWARD_LEFT_END
        else:
            reward = 0.0
        truncated = self._t >= self.horizon
        return self._observation(), reward, False, truncated, {"state": self._state}

    def render(self) -> str:
        return "".join("A" if k == self._state else "." for k in range(1, self.n + 1))


def optimal_return(n: int) -> float:
    """The optimal return for chain length ``n``, by rolling out the always-right policy."""
    env = ChainEnv(n=n)
    env.reset()
    total, done = 0.0, False
    while not done:
        _, reward, terminated, truncated, _ = env.step(RIGHT)
        total += reward
        done = terminated or truncated
    return total
