"""SparseDoublePendulum (the thesis' "SparseDoublePendulumSwingup"): swing a double pendulum up.

Port of VIME's ``envs/double_pendulum_env_x.py`` (on rllab's ``envs/box2d/double_pendulum_env.py``
and its box2d model ``double_pendulum.xml.mako``; MJCF rebuild in ``assets/double_pendulum.xml``):
two 1 m links of 0.5 kg under a fixed pivot, gravity 10, 0.02 s control period.

- Observation (6, rllab's order): sin(a1), cos(a1), w1, sin(a2), cos(a2), w2, where a1, a2 are
  the absolute (world) angles of link 1 and link 2 (0 hanging down, counter-clockwise positive)
  and w1, w2 their absolute angular velocities.
- Action (1): torque in [-50, 50] N m on one joint only: the base joint (pivot to link 1) by
  default, as thesis 5.3.1.2 describes; ``actuated_joint="elbow"`` puts it between the links,
  which is where rllab's box2d model has its (only) motor.
- Start (rllab's reset): a1, a2 ~ N(0, 0.1^2), w1, w2 ~ N(0, 0.01^2), i.e. hanging down.
- Reward: 1 when the tip of link 2 is within distance 1 of the fully upright tip position
  (0, 2 * link length) above the pivot, else 0 (VIME: ``dist < 1``). No termination.
  ``info["is_success"]`` is set exactly when the reward is 1. (rllab computes the tip x with a
  mirrored sign, ``x - L sin(a2)``; the true tip position is used here.)
- Speed limit (box2d's ``b2_maxRotation``): box2d never turns a body by more than pi/2 in one
  world step, so in rllab's 0.01 s steps no link spins faster than 157 rad/s. Full torque held
  for a few seconds spins the links up to that, and MuJoCo, which has no such limit, went on to
  diverge (|w| ~ 1e20, "the simulation is unstable") in 2 of 100 episodes of random smooth
  policies; it then resets the state silently, after the agent has seen the diverged
  observation. So each 0.01 s step scales a link's absolute angular velocity down to the limit,
  as box2d's solver does.
"""

from __future__ import annotations

from typing import Any, Literal

import mujoco
import numpy as np
from gymnasium import spaces, utils
from gymnasium.envs.mujoco.mujoco_env import MujocoEnv

from envs.sparse import ASSETS_DIR

LINK_LENGTH = 1.0
TIP_DISTANCE = 1.0
FRAME_SKIP = 2  # rllab: frame_skip 2 of 0.01 s box2d steps
RESET_STD = np.array([0.1, 0.1, 0.01, 0.01])  # a1, a2, w1, w2
# box2d's b2_maxRotation (0.5 pi per world step) over rllab's 0.01 s step: rad/s per link.
MAX_ANGULAR_SPEED = 0.5 * np.pi / 0.01
# Any: MujocoEnv annotates default_camera_config as dict[str, float], but its renderer takes arrays too.
CAMERA: dict[str, Any] = {
    "distance": 7.0,
    "elevation": 0.0,
    "azimuth": 90.0,
    "lookat": np.array([0.0, 0.0, 0.0]),
}


class SparseDoublePendulumEnv(MujocoEnv, utils.EzPickle):
    """Double pendulum paying 1 while its tip is within 1 of the upright tip position."""

    # gym.Env declares metadata as an instance attribute: ClassVar would be an incompatible override.
    metadata: dict[str, Any] = {  # noqa: RUF012
        "render_modes": ["human", "rgb_array", "depth_array"],
        "render_fps": 50,
    }

    def __init__(
        self,
        actuated_joint: Literal["base", "elbow"] = "base",
        render_mode: str | None = None,
        **kwargs: Any,
    ) -> None:
        if actuated_joint not in ("base", "elbow"):
            raise ValueError(f"actuated_joint must be 'base' or 'elbow', got {actuated_joint!r}")
        utils.EzPickle.__init__(self, actuated_joint, render_mode, **kwargs)
        self.actuated_joint = actuated_joint
        observation_space = spaces.Box(-np.inf, np.inf, shape=(6,), dtype=np.float64)
        MujocoEnv.__init__(
            self,
            str(ASSETS_DIR / "double_pendulum.xml"),
            FRAME_SKIP,
            observation_space=observation_space,
            render_mode=render_mode,
            default_camera_config=CAMERA,
            **kwargs,
        )
        # The model's single motor drives the base joint; retarget it for rllab's elbow variant.
        self.model.actuator_trnid[0, 0] = self.model.joint(actuated_joint).id
        self._tip_site = self.model.site("tip").id
        self._target = np.array([0.0, 2.0 * LINK_LENGTH])  # (x, z) above the pivot at the origin

    def _get_obs(self) -> np.ndarray:
        q1, q2 = self.data.qpos
        v1, v2 = self.data.qvel
        a1, a2, w1, w2 = q1, q1 + q2, v1, v1 + v2
        return np.array([np.sin(a1), np.cos(a1), w1, np.sin(a2), np.cos(a2), w2], dtype=np.float64)

    def tip_position(self) -> np.ndarray:
        """The (x, z) position of the tip of link 2, relative to the pivot."""
        return self.data.site_xpos[self._tip_site][[0, 2]].copy()

    # MujocoEnv.step is annotated with an np.float64 reward; gym.Env.step's contract is a
    # SupportsFloat reward, which the float returned here is.
    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:  # type: ignore[override]
        self.do_simulation(action, self.frame_skip)
        mujoco.mj_forward(self.model, self.data)
        dist = float(np.linalg.norm(self.tip_position() - self._target))
        success = dist < TIP_DISTANCE
        if self.render_mode == "human":
            self.render()
        info = {"is_success": bool(success), "tip_distance": dist}
        return self._get_obs(), float(success), False, False, info

    def _step_mujoco_simulation(self, ctrl: np.ndarray, n_frames: int) -> None:
        """MujocoEnv's stepping, one 0.01 s step at a time with box2d's speed limit after each."""
        self.data.ctrl[:] = ctrl
        for _ in range(n_frames):
            mujoco.mj_step(self.model, self.data)
            self.limit_angular_speed()
        mujoco.mj_rnePostConstraint(self.model, self.data)

    def limit_angular_speed(self) -> None:
        """Scale each link's absolute angular velocity to at most MAX_ANGULAR_SPEED (box2d's
        b2Island::Solve: ``if rotation^2 > maxRotation^2: w *= maxRotation / |rotation|``)."""
        v1, v2 = self.data.qvel
        w1, w2 = v1, v1 + v2  # absolute: the elbow's joint velocity is relative to link 1
        w1, w2 = (w * min(1.0, MAX_ANGULAR_SPEED / abs(w)) if w else w for w in (w1, w2))
        self.data.qvel[:] = (w1, w2 - w1)

    def reset_model(self) -> np.ndarray:
        a1, a2, w1, w2 = self.np_random.normal(size=4) * RESET_STD
        self.set_state(np.array([a1, a2 - a1]), np.array([w1, w2 - w1]))
        return self._get_obs()
