"""The Fetch robotics tasks of thesis 5.4 (Andrychowicz et al. 2017), from gymnasium-robotics.

Four goal-based tasks with the sparse reward of eq. 5.2 (0 when the achieved goal is within
5 cm of the desired goal, else -1), T = 50 steps, 4-dim actions (Cartesian offset of the gripper
and the gripper's open/close command) and ``Dict`` observations with the parts ``observation``,
``achieved_goal`` and ``desired_goal``. ``info["is_success"]`` says whether the goal is achieved.

pnoise registers them as ``pnoise/<Task>-v4`` (the registry lists them by their gymnasium-robotics
ids, ``FetchReach-v4`` etc.), built by :func:`make_fetch`, which adds one option:

``grasp_start`` (FetchPickAndPlace only, default 0 = off): the probability that an episode starts
from "a single demonstration frame that shows a successful grasp" (thesis 5.4.1): the block is
placed between the open fingers at the gripper's start position and the fingers are closed on it
before the first step. The goal is sampled as usual. This is the thesis' learning aid for the
two-stage Pick & Place task, in the form of a reset distribution (cf. Nair et al. 2018's resets
to demonstration states); the episode is otherwise unchanged.

``penetration_penalty`` (the tasks with an object, default 0 = off): thesis 5.4.1 adds "a
penalty to discourage the agent to exploit the soft constrained realization of the physics
simulation" on Push, without a coefficient. MuJoCo's contacts are soft: pressed down, the
fingers sink into the table. Measured on FetchPush over 40 random-action episodes, half with the
gripper driven down, with ``PenetrationPenalty.depth``'s rule per contact pair: a
finger in the table, the deepest point of the contact: median 1.5 mm, 90th percentile 2.1 mm,
max 4.4 mm; a finger in the block up to 2.3 mm; the block resting on the table 0.1 mm (not
counted: only the fingers' contacts are). The penalty is ``penetration_penalty`` x the summed
depth (metres) of the fingers' contacts with the table and the object, subtracted from the
reward and reported as ``info["penetration_penalty"]`` (<= 0). pnoise's value for Push is 100
per metre (0.1 per mm): both fingers pressed into the table (about 3.4 mm) cost 0.34 a step,
a third of a failed step's -1. HER keeps it through relabelling: the relabelled reward is
``compute_reward(ag', g')`` plus the stored penalty of that step (it does not depend on the
goal). The goal agents clip TD targets to [-1/(1 - gamma), 0] (``clip_return``), a bound of the
goal reward alone: where Q is near that bound the penalty's share of a target is cut off.

gymnasium-robotics 1.4.2's Fetch envs fail with mujoco >= 3.12 (AssertionError in
``set_joint_qpos``), hence the pin ``mujoco<3.12`` in pyproject.toml. The package is imported
only when an env is made.
"""

from __future__ import annotations

import contextlib
import io
import warnings
from typing import Any

import gymnasium as gym
import numpy as np

#: Task id (gymnasium-robotics) -> description (thesis 5.4.1).
FETCH_TASKS: dict[str, str] = {
    "FetchReach-v4": "Fetch arm: move the gripper to a goal position (the control task)",
    "FetchPush-v4": "Fetch arm, gripper closed: push a block to a goal on the table",
    "FetchSlide-v4": "Fetch arm, gripper closed: slide a puck to a goal out of reach",
    "FetchPickAndPlace-v4": "Fetch arm and gripper: pick a block up and move it to a goal in the air",
}
PICK_AND_PLACE = "FetchPickAndPlace-v4"
HORIZON = 50  # T of Table 5.4, gymnasium-robotics' max_episode_steps for every Fetch task
GOAL_KEYS = ("observation", "achieved_goal", "desired_goal")

FINGER_JOINTS = ("robot0:l_gripper_finger_joint", "robot0:r_gripper_finger_joint")
FINGERS_OPEN = 0.04  # finger joint position wider than the 5 cm block
CLOSE_STEPS = 5  # control steps with the gripper closing, until the fingers hold the block


def gym_id(task: str) -> str:
    """The gymnasium id pnoise registers ``task`` under: 'pnoise/FetchReach-v4'."""
    return f"pnoise/{task}"


def import_robotics() -> None:
    """Import gymnasium-robotics, which registers its envs. Its import prints a notice about
    unrelated (Adroit) envs to stderr (farama-notifications); that is muted."""
    with warnings.catch_warnings(), contextlib.redirect_stderr(io.StringIO()):
        warnings.simplefilter("ignore")
        import gymnasium_robotics

    gym.register_envs(gymnasium_robotics)


class GraspStart(gym.Wrapper):
    """With probability ``probability`` an episode starts with the block held in the gripper
    (thesis 5.4.1's "single demonstration frame"); the draw uses the env's seeded ``np_random``."""

    def __init__(self, env: gym.Env, probability: float) -> None:
        super().__init__(env)
        if not 0.0 <= probability <= 1.0:
            raise ValueError(f"grasp_start must be a probability in [0, 1], got {probability}")
        self.probability = probability

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict]:
        obs, info = self.env.reset(seed=seed, options=options)
        if self.probability > 0 and self.np_random.random() < self.probability:
            obs = place_block_in_gripper(self.env.unwrapped)
            info = {**info, "grasp_start": True}
        return obs, info


def place_block_in_gripper(fetch: Any) -> dict[str, np.ndarray]:
    """Open the fingers, put the block at the grip site, close the fingers on it; the observation."""
    utils, mujoco, model, data = fetch._utils, fetch._mujoco, fetch.model, fetch.data
    for joint in FINGER_JOINTS:
        utils.set_joint_qpos(model, data, joint, FINGERS_OPEN)
    mujoco.mj_forward(model, data)
    qpos = utils.get_joint_qpos(model, data, "object0:joint").copy()
    qpos[:3] = utils.get_site_xpos(model, data, "robot0:grip")
    qpos[3:] = (1.0, 0.0, 0.0, 0.0)
    utils.set_joint_qpos(model, data, "object0:joint", qpos)
    utils.set_joint_qvel(model, data, "object0:joint", np.zeros(6))
    mujoco.mj_forward(model, data)
    for _ in range(CLOSE_STEPS):
        fetch._set_action(np.array([0.0, 0.0, 0.0, -1.0]))
        mujoco.mj_step(model, data, nstep=fetch.n_substeps)
    return fetch._get_obs()


#: Penetration penalty per metre of depth that pnoise suggests for Push (see the module docstring).
PUSH_PENETRATION_PENALTY = 100.0
#: Bodies whose contacts the penalty counts: the fingers, against the table or the object.
PENALIZED_BODIES = ("robot0:l_gripper_finger_link", "robot0:r_gripper_finger_link")
PENETRABLE_BODIES = ("table0", "object0")
OBJECT_TASKS = ("FetchPush-v4", "FetchSlide-v4", "FetchPickAndPlace-v4")


class PenetrationPenalty(gym.Wrapper):
    """reward - coefficient x the fingers' penetration depth into the table and the object (m)."""

    def __init__(self, env: gym.Env, coefficient: float) -> None:
        super().__init__(env)
        if coefficient < 0:
            raise ValueError(f"penetration_penalty must be >= 0, got {coefficient}")
        self.coefficient = float(coefficient)
        fetch: Any = env.unwrapped
        mujoco, model = fetch._mujoco, fetch.model
        body = mujoco.mjtObj.mjOBJ_BODY
        fingers = {mujoco.mj_name2id(model, body, name) for name in PENALIZED_BODIES}
        others = {mujoco.mj_name2id(model, body, name) for name in PENETRABLE_BODIES}
        # Body-id pairs, either order: a contact's two geoms belong to a finger and a penetrable body.
        self._pairs = {(a, b) for a in fingers for b in others} | {(b, a) for a in fingers for b in others}

    def depth(self) -> float:
        """The penetration now, m: for each finger and each body it touches, the deepest of their
        contact points (-dist; a box contact comes as up to 4 points of one overlap), summed."""
        fetch: Any = self.env.unwrapped
        data, geom_body = fetch.data, fetch.model.geom_bodyid
        deepest: dict[tuple[int, int], float] = {}
        for contact in data.contact[: data.ncon]:
            pair = (int(geom_body[contact.geom1]), int(geom_body[contact.geom2]))
            if contact.dist < 0 and pair in self._pairs:
                key = (min(pair), max(pair))
                deepest[key] = max(deepest.get(key, 0.0), -float(contact.dist))
        return sum(deepest.values())

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        penalty = -self.coefficient * self.depth()
        return obs, float(reward) + penalty, terminated, truncated, {**info, "penetration_penalty": penalty}


def make_fetch(
    task: str, grasp_start: float = 0.0, penetration_penalty: float = 0.0, **kwargs: Any
) -> gym.Env:
    """``task`` from gymnasium-robotics (with its TimeLimit of T = 50), plus the grasp start and
    the penetration penalty."""
    import_robotics()
    env = gym.make(task, **kwargs)
    if grasp_start:
        if task != PICK_AND_PLACE:
            raise ValueError(f"grasp_start is an option of {PICK_AND_PLACE} only, not of {task}")
        env = GraspStart(env, float(grasp_start))
    if penetration_penalty:
        if task not in OBJECT_TASKS:
            raise ValueError(f"penetration_penalty is an option of {', '.join(OBJECT_TASKS)}, not of {task}")
        env = PenetrationPenalty(env, float(penetration_penalty))
    return env


def register_fetch() -> None:
    """Register ``pnoise/<Task>-v4`` for the four tasks (made lazily by :func:`make_fetch`)."""
    for task in FETCH_TASKS:
        if gym_id(task) not in gym.registry:
            # The inner env has its own TimeLimit and checker; the outer make adds none.
            gym.register(
                id=gym_id(task),
                entry_point="envs.fetch:make_fetch",
                kwargs={"task": task},
                disable_env_checker=True,
                order_enforce=False,
            )


register_fetch()
