"""SparseCartpoleSwingup (the thesis' "SparsePendulumSwingup"): swing a pole up from hanging down.

Port of VIME's ``envs/cartpole_swingup_env_x.py`` (on rllab's ``envs/box2d/cartpole_swingup_env.py``
and its box2d model ``cartpole.xml.mako``; MJCF rebuild in ``assets/cartpole_swingup.xml``).

- Observation (4): cart position x, cart velocity x_dot, pole angle theta (0 upright, pi hanging
  down, not wrapped, counter-clockwise positive), pole angular velocity theta_dot.
- Action (1): horizontal force on the cart in [-10, 10] N; control period 0.05 s.
- Start (rllab's reset): uniform x in [-1, 1], x_dot in [-2, 2], theta in [pi - 1, pi + 1],
  theta_dot in [-3, 3], i.e. the pole hangs down; ``reset_noise_scale`` scales these half-widths.
- Termination: |x| > 3.
- Reward: 1 on a step whose resulting state has |x| <= 3 and cos(theta) > 0.8, else 0 (so 0 on
  the terminating step). ``info["is_success"]`` is set exactly when the reward is 1.
"""

from __future__ import annotations

from typing import Any

import mujoco
import numpy as np
from gymnasium import spaces, utils
from gymnasium.envs.mujoco.mujoco_env import MujocoEnv

from envs.sparse import ASSETS_DIR

MAX_CART_POS = 3.0
COS_THRESHOLD = 0.8
FRAME_SKIP = 5  # 5 x 0.01 s = rllab's 0.05 s box2d step
RESET_CENTER = np.array([0.0, 0.0, np.pi, 0.0])  # x, x_dot, theta, theta_dot
RESET_HALF_WIDTH = np.array([1.0, 2.0, 1.0, 3.0])
# Any: MujocoEnv annotates default_camera_config as dict[str, float], but its renderer takes arrays too.
CAMERA: dict[str, Any] = {
    "distance": 9.0,
    "elevation": -5.0,
    "azimuth": 90.0,
    "lookat": np.array([0.0, 0.0, 0.8]),
}


class SparseCartpoleSwingupEnv(MujocoEnv, utils.EzPickle):
    """Cart-pole swing-up paying 1 while cos(theta) > 0.8 (and |x| <= 3); ends when |x| > 3."""

    # gym.Env declares metadata as an instance attribute: ClassVar would be an incompatible override.
    metadata: dict[str, Any] = {  # noqa: RUF012
        "render_modes": ["human", "rgb_array", "depth_array"],
        "render_fps": 20,
    }

    def __init__(self, reset_noise_scale: float = 1.0, render_mode: str | None = None, **kwargs: Any) -> None:
        utils.EzPickle.__init__(self, reset_noise_scale, render_mode, **kwargs)
        self.reset_noise_scale = float(reset_noise_scale)
        observation_space = spaces.Box(-np.inf, np.inf, shape=(4,), dtype=np.float64)
        MujocoEnv.__init__(
            self,
            str(ASSETS_DIR / "cartpole_swingup.xml"),
            FRAME_SKIP,
            observation_space=observation_space,
            render_mode=render_mode,
            default_camera_config=CAMERA,
            **kwargs,
        )

    def _get_obs(self) -> np.ndarray:
        qpos, qvel = self.data.qpos, self.data.qvel
        return np.array([qpos[0], qvel[0], qpos[1], qvel[1]], dtype=np.float64)

    # MujocoEnv.step is annotated with an np.float64 reward; gym.Env.step's contract is a
    # SupportsFloat reward, which the float returned here is.
    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:  # type: ignore[override]
        self.do_simulation(action, self.frame_skip)
        mujoco.mj_forward(self.model, self.data)
        x, theta = float(self.data.qpos[0]), float(self.data.qpos[1])
        terminated = abs(x) > MAX_CART_POS
        success = (not terminated) and np.cos(theta) > COS_THRESHOLD
        if self.render_mode == "human":
            self.render()
        info = {"is_success": bool(success), "cart_x": x, "cos_theta": float(np.cos(theta))}
        return self._get_obs(), float(success), bool(terminated), False, info

    def reset_model(self) -> np.ndarray:
        half = RESET_HALF_WIDTH * self.reset_noise_scale
        x, x_dot, theta, theta_dot = self.np_random.uniform(RESET_CENTER - half, RESET_CENTER + half)
        self.set_state(np.array([x, theta]), np.array([x_dot, theta_dot]))
        return self._get_obs()
