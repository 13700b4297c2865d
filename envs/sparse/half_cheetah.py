"""SparseHalfCheetah: gymnasium's HalfCheetah-v5 paying only once the torso is past x = 5 m.

Port of VIME's ``envs/half_cheetah_env_x.py`` (on rllab's ``envs/mujoco/half_cheetah_env.py``).
Dynamics, 17-dim observation (x excluded), action space [-1, 1]^6 and start state are
gymnasium's HalfCheetah-v5. Rule: reward 1 on every step after which the torso's x position
(``qpos[0]``) is > 5, else 0; no termination. ``info["is_success"]`` is set exactly when the
reward is 1. (VIME thresholds the x of the torso's subtree centre of mass, a few cm from the
torso frame used here.)
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import utils
from gymnasium.envs.mujoco.half_cheetah_v5 import HalfCheetahEnv

GOAL_X = 5.0


class SparseHalfCheetahEnv(HalfCheetahEnv):
    """HalfCheetah-v5 with reward 1 while torso x > ``goal_x`` (5 m), else 0."""

    def __init__(self, goal_x: float = GOAL_X, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        utils.EzPickle.__init__(self, goal_x, **kwargs)
        self.goal_x = float(goal_x)

    # MujocoEnv.step is annotated with an np.float64 reward; gym.Env.step's contract is a
    # SupportsFloat reward, which the float returned here is.
    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:  # type: ignore[override]
        obs, _, terminated, truncated, info = super().step(action)
        success = float(self.data.qpos[0]) > self.goal_x
        info = {**info, "is_success": bool(success)}
        return obs, float(success), terminated, truncated, info
