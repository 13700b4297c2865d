"""SparseMountainCar: the continuous mountain car with a reward only at the goal.

Rule (VIME ``envs/mountain_car_env_x.py``: the reward is ``is_current_done()``): reward 1 on the
step at which the car reaches the goal (and the episode terminates there), 0 on every other step.
The dynamics, observation (position, velocity), start state and action bounds [-1, 1] are those of
gymnasium's ``MountainCarContinuous-v0`` (goal: position >= 0.45); rllab's own mountain car was a
box2d model, which the project replaces with gymnasium's classic equations.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium.envs.classic_control.continuous_mountain_car import Continuous_MountainCarEnv


class SparseMountainCarEnv(Continuous_MountainCarEnv):
    """Continuous mountain car paying 1 only when the goal is reached; ``is_success`` on that step."""

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        obs, _, terminated, truncated, info = super().step(action)
        info = {**info, "is_success": bool(terminated)}
        return obs, 1.0 if terminated else 0.0, terminated, truncated, info
