"""SparseSwimmerGather: a swimmer collecting apples (+1) and avoiding bombs (-1) in an arena.

Port of rllab's ``envs/mujoco/gather/gather_env.py`` with ``swimmer_gather_env.py`` (the
SwimmerGather that VIME and thesis 5.3.1.2 use); the swimmer is rllab's
``vendor/mujoco_models/swimmer.xml`` and the arena its GatherEnv walls (MJCF in
``assets/swimmer_gather.xml``). Parameters are rllab's GatherEnv defaults: 8 apples and 8 bombs,
activity_range 6, robot_object_spacing 2, catch_range 1, n_bins 10, sensor_range 6,
sensor_span pi.

- Objects: at reset each is put on a free cell of the grid {-6, -4, ..., 4}^2 (rllab's
  ``randint(-3, 3) * 2``) at distance >= 2 from the origin, no two on one cell.
- Observation (33): the swimmer's own 13 (rllab's SwimmerEnv: qpos (x, y, heading, 2 joints),
  qvel (5), centre of mass of the swimmer (3)), then 10 apple readings and 10 bomb readings. The
  sensors cover the half-plane in front of the swimmer (sensor_span pi around its heading, qpos[2])
  in n_bins equal sectors; an object within sensor_range of the centre of mass writes
  1 - distance / sensor_range into its sector, nearer objects overwriting farther ones.
- Action (2): torques on the two body joints in [-50, 50].
- Reward: each step, +1 for every apple and -1 for every bomb within catch_range of the
  swimmer's centre of mass; those objects are removed. All else rewards 0. The episode terminates
  when no object is left. ``info["is_success"]`` is True on steps where an apple was collected.
"""

from __future__ import annotations

import math
from typing import Any

import mujoco
import numpy as np
from gymnasium import spaces, utils
from gymnasium.envs.mujoco.mujoco_env import MujocoEnv

from envs.sparse import ASSETS_DIR

APPLE, BOMB = 0, 1
FRAME_SKIP = 50  # rllab's swimmer.xml: frame_skip 50 of 0.001 s
N_MARKERS = 8  # apple and bomb marker bodies in the MJCF (rendering only)
SELF_OBS_DIM = 13
HIDDEN_Z = -10.0  # collected objects' markers are sunk below the floor
# Any: MujocoEnv annotates default_camera_config as dict[str, float], but its renderer takes arrays too.
CAMERA: dict[str, Any] = {
    "distance": 24.0,
    "elevation": -90.0,
    "azimuth": 90.0,
    "lookat": np.array([0.0, 0.0, 0.0]),
}

Object = tuple[float, float, int]  # x, y, APPLE or BOMB


class SparseSwimmerGatherEnv(MujocoEnv, utils.EzPickle):
    """rllab's SwimmerGather: +1 per apple, -1 per bomb caught, 0 otherwise; 33-dim observation."""

    # gym.Env declares metadata as an instance attribute: ClassVar would be an incompatible override.
    metadata: dict[str, Any] = {  # noqa: RUF012
        "render_modes": ["human", "rgb_array", "depth_array"],
        "render_fps": 20,
    }

    def __init__(
        self,
        n_apples: int = 8,
        n_bombs: int = 8,
        activity_range: float = 6.0,
        robot_object_spacing: float = 2.0,
        catch_range: float = 1.0,
        n_bins: int = 10,
        sensor_range: float = 6.0,
        sensor_span: float = math.pi,
        render_mode: str | None = None,
        **kwargs: Any,
    ) -> None:
        if not (0 <= n_apples <= N_MARKERS and 0 <= n_bombs <= N_MARKERS):
            raise ValueError(f"at most {N_MARKERS} apples and {N_MARKERS} bombs, got {n_apples}, {n_bombs}")
        half = int(activity_range / 2)
        cells = [(2 * i, 2 * j) for i in range(-half, half) for j in range(-half, half)]
        free = [c for c in cells if c[0] ** 2 + c[1] ** 2 >= robot_object_spacing**2]
        if len(free) < n_apples + n_bombs:
            raise ValueError(f"only {len(free)} free grid cells for {n_apples + n_bombs} objects")
        utils.EzPickle.__init__(
            self,
            n_apples,
            n_bombs,
            activity_range,
            robot_object_spacing,
            catch_range,
            n_bins,
            sensor_range,
            sensor_span,
            render_mode,
            **kwargs,
        )
        self.n_apples, self.n_bombs = int(n_apples), int(n_bombs)
        self.activity_range = float(activity_range)
        self.robot_object_spacing = float(robot_object_spacing)
        self.catch_range = float(catch_range)
        self.n_bins = int(n_bins)
        self.sensor_range = float(sensor_range)
        self.sensor_span = float(sensor_span)
        self._grid_half = half
        self.objects: list[Object] = []
        observation_space = spaces.Box(
            -np.inf, np.inf, shape=(SELF_OBS_DIM + 2 * self.n_bins,), dtype=np.float64
        )
        MujocoEnv.__init__(
            self,
            str(ASSETS_DIR / "swimmer_gather.xml"),
            FRAME_SKIP,
            observation_space=observation_space,
            render_mode=render_mode,
            default_camera_config=CAMERA,
            **kwargs,
        )
        self._torso = self.model.body("torso").id
        self._markers = {
            kind: [int(self.model.body_mocapid[self.model.body(f"{name}_{i}").id]) for i in range(N_MARKERS)]
            for kind, name in ((APPLE, "apple"), (BOMB, "bomb"))
        }

    # -- state --------------------------------------------------------------------------------
    def com(self) -> np.ndarray:
        """The swimmer's centre of mass (rllab's ``get_body_com("torso")``: the torso subtree)."""
        return self.data.subtree_com[self._torso].copy()

    def set_objects(self, objects: list[Object]) -> None:
        """Replace the objects in the arena (and move the rendering markers to them)."""
        kinds = [typ for *_, typ in objects]
        if kinds.count(APPLE) > N_MARKERS or kinds.count(BOMB) > N_MARKERS:
            raise ValueError(f"at most {N_MARKERS} objects of each kind")
        self.objects = [(float(x), float(y), int(t)) for x, y, t in objects]
        self._place_markers()

    def _place_markers(self) -> None:
        used = {APPLE: 0, BOMB: 0}
        for x, y, typ in self.objects:
            self.data.mocap_pos[self._markers[typ][used[typ]]] = (x, y, 0.0)
            used[typ] += 1
        for typ, ids in self._markers.items():
            for mocap in ids[used[typ] :]:
                self.data.mocap_pos[mocap] = (0.0, 0.0, HIDDEN_Z)

    def _sample_objects(self) -> list[Object]:
        objects: list[Object] = []
        taken: set[tuple[int, int]] = set()
        for typ, count in ((APPLE, self.n_apples), (BOMB, self.n_bombs)):
            placed = 0
            while placed < count:
                x, y = (2 * self.np_random.integers(-self._grid_half, self._grid_half, size=2)).tolist()
                if x**2 + y**2 < self.robot_object_spacing**2 or (x, y) in taken:
                    continue
                taken.add((x, y))
                objects.append((float(x), float(y), typ))
                placed += 1
        return objects

    # -- observation ------------------------------------------------------------------------
    def get_readings(self) -> tuple[np.ndarray, np.ndarray]:
        """rllab's range sensors: (apple readings, bomb readings), ``n_bins`` each."""
        apple = np.zeros(self.n_bins)
        bomb = np.zeros(self.n_bins)
        rx, ry = self.com()[:2]
        heading = float(self.data.qpos[2])
        half_span = 0.5 * self.sensor_span
        bin_res = self.sensor_span / self.n_bins
        # Farthest first, so that nearer objects overwrite (occlude) farther ones in a sector.
        by_distance = sorted(self.objects, key=lambda o: (o[0] - rx) ** 2 + (o[1] - ry) ** 2, reverse=True)
        for ox, oy, typ in by_distance:
            dist = math.hypot(ox - rx, oy - ry)
            if dist > self.sensor_range:
                continue
            angle = (math.atan2(oy - ry, ox - rx) - heading) % (2 * math.pi)
            if angle > math.pi:
                angle -= 2 * math.pi
            if abs(angle) > half_span:
                continue
            sector = min(int((angle + half_span) / bin_res), self.n_bins - 1)
            (apple if typ == APPLE else bomb)[sector] = 1.0 - dist / self.sensor_range
        return apple, bomb

    def _get_obs(self) -> np.ndarray:
        apple, bomb = self.get_readings()
        return np.concatenate([self.data.qpos, self.data.qvel, self.com(), apple, bomb]).astype(np.float64)

    # -- dynamics ---------------------------------------------------------------------------
    # MujocoEnv.step is annotated with an np.float64 reward; gym.Env.step's contract is a
    # SupportsFloat reward, which the float returned here is.
    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:  # type: ignore[override]
        self.do_simulation(action, self.frame_skip)
        mujoco.mj_forward(self.model, self.data)
        x, y = self.com()[:2]
        apples = bombs = 0
        remaining: list[Object] = []
        for obj in self.objects:
            ox, oy, typ = obj
            if (ox - x) ** 2 + (oy - y) ** 2 < self.catch_range**2:
                if typ == APPLE:
                    apples += 1
                else:
                    bombs += 1
            else:
                remaining.append(obj)
        if apples or bombs:
            self.objects = remaining
            self._place_markers()
        terminated = not self.objects
        if self.render_mode == "human":
            self.render()
        info = {"is_success": apples > 0, "apples": apples, "bombs": bombs}
        return self._get_obs(), float(apples - bombs), terminated, False, info

    def reset_model(self) -> np.ndarray:
        self.set_objects(self._sample_objects())
        qpos = self.init_qpos + self.np_random.normal(size=self.model.nq) * 0.01
        qvel = self.init_qvel + self.np_random.normal(size=self.model.nv) * 0.1
        self.set_state(qpos, qvel)
        return self._get_obs()
