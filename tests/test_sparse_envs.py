"""The sparse-reward continuous-control envs of thesis 5.3.1.2 (rllab / VIME rules on gymnasium + MuJoCo).

Each reward rule is tested directly: the physics is put into a state that must pay and one that
must not, one step is taken, and the reward and ``info["is_success"]`` are checked.
"""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import envs  # noqa: F401  (registers the ids)
from envs.sparse.swimmer_gather import APPLE, BOMB

OBS_DIM = {
    "SparseMountainCar-v0": 2,
    "SparseCartpoleSwingup-v0": 4,
    "SparseDoublePendulum-v0": 6,
    "SparseHalfCheetah-v0": 17,
    "SparseHalfCheetah-v1": 17,
    "SparseSwimmerGather-v0": 33,
}
IDS = list(OBS_DIM)


def make(env_id: str, **kwargs: object) -> gym.Env:
    env = gym.make(env_id, **kwargs)
    env.reset(seed=0)
    return env


def step(env: gym.Env, action: float | list[float] | None = None) -> tuple[float, bool, dict]:
    """One step with ``action`` (zeros when None); returns (reward, terminated, info)."""
    act = np.zeros(env.action_space.shape, dtype=np.float32) if action is None else np.asarray(action)
    _, reward, terminated, _, info = env.step(act.astype(np.float32))
    return reward, terminated, info


# -- spaces, registration, time limit --------------------------------------------------------------
@pytest.mark.parametrize("env_id", IDS)
def test_spaces_and_time_limit_registration(env_id: str) -> None:
    assert gym.spec(env_id).max_episode_steps == 500
    env = make(env_id)
    assert env.observation_space.shape == (OBS_DIM[env_id],)
    space = env.action_space
    assert isinstance(space, gym.spaces.Box)
    assert np.all(np.isfinite(space.low)) and np.all(np.isfinite(space.high))
    assert np.all(space.low < space.high)
    obs, _ = env.reset(seed=1)
    assert obs.shape == (OBS_DIM[env_id],)
    env.close()


def test_action_bounds_follow_rllab() -> None:
    assert make("SparseCartpoleSwingup-v0").action_space.high.tolist() == [10.0]
    assert make("SparseDoublePendulum-v0").action_space.high.tolist() == [50.0]
    assert make("SparseSwimmerGather-v0").action_space.high.tolist() == [50.0, 50.0]
    assert make("SparseMountainCar-v0").action_space.high.tolist() == [1.0]
    assert make("SparseHalfCheetah-v0").action_space.shape == (6,)


@pytest.mark.parametrize("env_id", IDS)
def test_truncated_after_500_steps(env_id: str) -> None:
    env = make(env_id)
    if env_id == "SparseCartpoleSwingup-v0":
        env.unwrapped.set_state(np.array([0.0, np.pi]), np.zeros(2))  # resting hanging down: stays in bounds
    for t in range(1, 501):
        _, _, terminated, truncated, _ = env.step(np.zeros(env.action_space.shape, dtype=np.float32))
        assert not terminated
        assert truncated == (t == 500)
    env.close()


# -- SparseMountainCar ---------------------------------------------------------------------------
def test_mountain_car_pays_only_at_the_goal() -> None:
    env = make("SparseMountainCar-v0")
    env.unwrapped.state = np.array([0.44, 0.05])  # just before the goal (0.45), moving right
    reward, terminated, info = step(env, [1.0])
    assert (reward, terminated, info["is_success"]) == (1.0, True, True)

    env.reset(seed=0)
    env.unwrapped.state = np.array([0.3, 0.01])  # on the slope, not reaching the goal this step
    reward, terminated, info = step(env, [1.0])
    assert (reward, terminated, info["is_success"]) == (0.0, False, False)

    env.reset(seed=0)
    env.unwrapped.state = np.array([-0.5, 0.0])  # in the valley
    assert step(env, [-1.0])[:2] == (0.0, False)


# -- SparseCartpoleSwingup -------------------------------------------------------------------------
def cartpole_at(x: float, theta: float, x_dot: float = 0.0) -> gym.Env:
    env = make("SparseCartpoleSwingup-v0")
    env.unwrapped.set_state(np.array([x, theta]), np.array([x_dot, 0.0]))
    return env


@pytest.mark.parametrize(
    ("theta", "paid"),
    [(0.0, True), (0.5, True), (-0.5, True), (0.8, False), (np.pi / 2, False), (np.pi, False)],
)
def test_cartpole_pays_while_cos_theta_above_0_8(theta: float, paid: bool) -> None:
    reward, terminated, info = step(cartpole_at(0.0, theta))  # cos(0.5) = 0.88, cos(0.8) = 0.70
    assert not terminated
    assert reward == float(paid)
    assert info["is_success"] is paid


def test_cartpole_terminates_when_cart_leaves_the_track() -> None:
    reward, terminated, info = step(cartpole_at(2.9, 0.0))
    assert (reward, terminated, info["is_success"]) == (1.0, False, True)
    # Upright but past |x| = 3 after the step: terminates, and the terminating step pays 0 (VIME).
    for x, x_dot in ((2.95, 3.0), (-2.95, -3.0)):
        reward, terminated, info = step(cartpole_at(x, 0.0, x_dot))
        assert (reward, terminated, info["is_success"]) == (0.0, True, False)


def test_cartpole_starts_hanging_down() -> None:
    env = gym.make("SparseCartpoleSwingup-v0")
    for seed in range(20):
        x, x_dot, theta, theta_dot = env.reset(seed=seed)[0]
        assert abs(x) <= 1 and abs(x_dot) <= 2 and abs(theta_dot) <= 3
        assert abs(theta - np.pi) <= 1 and math.cos(theta) < 0  # rllab: theta ~ U[pi - 1, pi + 1]


# -- SparseDoublePendulum ---------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("a1", "a2", "paid"),
    [
        (np.pi, np.pi, True),  # fully upright: tip at (0, 2)
        (np.pi, np.pi - 0.5, True),  # elbow bent: tip at (0.48, 1.88), 0.49 from the target
        (np.pi, np.pi / 2, False),  # second link horizontal: tip at (1, 1), 1.41 away
        (np.pi / 2, np.pi, False),  # first link horizontal, second up: tip at (1, 1)
        (0.0, 0.0, False),  # hanging down
    ],
)
def test_double_pendulum_pays_within_1_of_upright_tip(a1: float, a2: float, paid: bool) -> None:
    env = make("SparseDoublePendulum-v0")
    env.unwrapped.set_state(np.array([a1, a2 - a1]), np.zeros(2))  # absolute angles -> joint angles
    reward, terminated, info = step(env)
    assert not terminated
    assert reward == float(paid)
    assert info["is_success"] is paid


def test_double_pendulum_observation_and_base_actuation() -> None:
    env = make("SparseDoublePendulum-v0")
    pend = env.unwrapped
    pend.set_state(np.array([np.pi / 2, np.pi / 2]), np.array([0.3, 0.2]))  # a1 = pi/2, a2 = pi
    np.testing.assert_allclose(pend._get_obs(), [1, 0, 0.3, 0, -1, 0.5], atol=1e-12)
    # One actuator, on the base joint: torque from rest hanging down spins link 1 (not the elbow first).
    assert pend.model.nu == 1 and pend.model.actuator_trnid[0, 0] == pend.model.joint("base").id
    pend.set_state(np.zeros(2), np.zeros(2))
    step(env, [50.0])
    assert pend.data.qvel[0] > 0.1
    elbow = make("SparseDoublePendulum-v0", actuated_joint="elbow").unwrapped
    assert elbow.model.actuator_trnid[0, 0] == elbow.model.joint("elbow").id


def test_double_pendulum_keeps_box2d_speed_limit() -> None:
    """box2d's rotation limit (pi/2 per 0.01 s step) holds per link: without it, this smooth
    random policy (seed 25) spun the links up until MuJoCo diverged at step 402 and reset the
    state under the agent."""
    import mujoco

    from envs.sparse.double_pendulum import MAX_ANGULAR_SPEED

    assert round(MAX_ANGULAR_SPEED, 2) == 157.08  # 0.5 pi / 0.01 s
    env = gym.make("SparseDoublePendulum-v0")
    pend = env.unwrapped
    warn = mujoco.mjtWarning
    unstable = (warn.mjWARN_BADQACC, warn.mjWARN_BADQVEL, warn.mjWARN_BADQPOS)
    rng = np.random.default_rng(25)
    w1, w2 = rng.normal(size=(6, 8)), rng.normal(size=8)
    obs, _ = env.reset(seed=25)
    fastest = 0.0
    for _ in range(500):
        action = 50 * np.tanh(np.tanh(obs @ w1) @ w2 * 3)
        obs, *_ = env.step(np.array([action], dtype=np.float32))
        fastest = max(fastest, float(np.abs(obs[[2, 5]]).max()))  # absolute angular velocities
        assert sum(pend.data.warning[w].number for w in unstable) == 0
    assert MAX_ANGULAR_SPEED - 1 < fastest <= MAX_ANGULAR_SPEED + 1e-9  # it reached the limit, not beyond


def test_double_pendulum_speed_limit_scales_absolute_velocities() -> None:
    pend = make("SparseDoublePendulum-v0").unwrapped
    pend.set_state(np.zeros(2), np.array([300.0, -100.0]))  # w1 = 300, w2 = 200 (absolute)
    pend.limit_angular_speed()
    limit = 0.5 * np.pi / 0.01
    np.testing.assert_allclose(pend.data.qvel, [limit, 0.0], rtol=1e-12, atol=1e-9)
    pend.set_state(np.zeros(2), np.array([-20.0, 5.0]))  # under the limit: untouched
    pend.limit_angular_speed()
    np.testing.assert_array_equal(pend.data.qvel, [-20.0, 5.0])


# -- SparseHalfCheetah ------------------------------------------------------------------------------
#: ddpg + param on SparseHalfCheetah-v0, seed 0, before ``frame_skip`` existed (commit a8c60f1).
DEFAULT_SPARSE_HALF_CHEETAH_HASH = "35e0a61362669cd5633c52b2ee08526633c49ec27750ba6b338cf54ef297a664"


@pytest.mark.parametrize(("x", "paid"), [(6.0, True), (5.2, True), (4.0, False), (0.0, False)])
def test_half_cheetah_pays_past_5m(x: float, paid: bool) -> None:
    env = make("SparseHalfCheetah-v0")
    cheetah = env.unwrapped
    qpos = cheetah.init_qpos.copy()
    qpos[0] = x
    cheetah.set_state(qpos, np.zeros(cheetah.model.nv))
    reward, terminated, info = step(env)
    assert not terminated
    assert reward == float(paid)
    assert info["is_success"] is paid


def test_half_cheetah_frame_skip_is_gymnasiums_by_default_and_rllabs_on_request() -> None:
    """The control step: gymnasium's 5 x 0.01 s by default (a run at the default hashes as before
    the kwarg existed), rllab's 1 x 0.01 s with ``frame_skip=1``, where T = 500 steps are the 5 s
    in which VIME's rule has the cheetah pass x = 5 m."""
    from pnoise_cli.registry import resolve_config
    from pnoise_cli.registry.build import make_env

    default = resolve_config("ddpg", "param", "SparseHalfCheetah-v0", {}, 0)
    assert default.env.kwargs == {}
    assert default.config_hash() == DEFAULT_SPARSE_HALF_CHEETAH_HASH
    assert make_env(default).unwrapped.dt == pytest.approx(0.05)
    rllab = resolve_config("ddpg", "param", "SparseHalfCheetah-v0", {"frame_skip": 1}, 0)
    assert rllab.config_hash() != default.config_hash()
    env = make_env(rllab)
    assert env.unwrapped.dt == pytest.approx(0.01)
    env.reset(seed=0)
    for _ in range(500):  # the whole episode: a 0.01 s step, 5 s in all
        _, _, terminated, truncated, _ = env.step(np.zeros(6))
        assert not terminated
    assert truncated


def test_half_cheetah_v1_is_the_thesis_task_with_rllabs_step_stored() -> None:
    """SparseHalfCheetah-v1: rllab's 0.01 s step by default, in gymnasium's registry and in a
    run's config (its kwargs name it, so its env key says which task it is); the rule is v0's."""
    from pnoise_cli.registry import resolve_config
    from pnoise_cli.registry.build import make_env

    assert make("SparseHalfCheetah-v1").unwrapped.dt == pytest.approx(0.01)
    config = resolve_config("ddpg", "param", "SparseHalfCheetah-v1", {}, 0)
    assert config.env.kwargs == {"frame_skip": 1}
    assert make_env(config).unwrapped.dt == pytest.approx(0.01)
    gymnasiums = resolve_config("ddpg", "param", "SparseHalfCheetah-v1", {"frame_skip": 5}, 0)
    assert make_env(gymnasiums).unwrapped.dt == pytest.approx(0.05)
    env = make("SparseHalfCheetah-v1")
    cheetah = env.unwrapped
    qpos = cheetah.init_qpos.copy()
    qpos[0] = 6.0
    cheetah.set_state(qpos, np.zeros(cheetah.model.nv))
    reward, _, info = step(env)
    assert reward == 1.0 and info["is_success"]


# -- SparseSwimmerGather ------------------------------------------------------------------------------
def swimmer_with(objects: list[tuple[float, float, int]]) -> gym.Env:
    """A swimmer at rest with ``objects`` given relative to its centre of mass."""
    env = make("SparseSwimmerGather-v0")
    sw = env.unwrapped
    sw.set_state(np.zeros(sw.model.nq), np.zeros(sw.model.nv))
    cx, cy = sw.com()[:2]
    sw.set_objects([(cx + dx, cy + dy, typ) for dx, dy, typ in objects])
    return env


def test_gather_apple_in_front_pays_and_is_removed() -> None:
    env = swimmer_with([(0.5, 0.0, APPLE), (-4.0, 3.0, BOMB)])
    reward, terminated, info = step(env)
    assert (reward, terminated, info["is_success"], info["apples"]) == (1.0, False, True, 1)
    assert [typ for *_, typ in env.unwrapped.objects] == [BOMB]
    assert step(env)[0] == 0.0  # collected once only


def test_gather_bomb_costs_and_far_apple_pays_nothing() -> None:
    reward, _, info = step(swimmer_with([(0.5, 0.0, BOMB), (3.0, 0.0, APPLE)]))
    assert (reward, info["is_success"], info["bombs"]) == (-1.0, False, 1)
    reward, terminated, info = step(swimmer_with([(3.0, 0.0, APPLE), (0.0, 2.0, BOMB)]))
    assert (reward, terminated, info["is_success"]) == (0.0, False, False)


def test_gather_terminates_when_every_object_is_collected() -> None:
    reward, terminated, info = step(swimmer_with([(0.5, 0.0, APPLE), (0.0, 0.5, APPLE)]))
    assert (reward, terminated, info["apples"]) == (2.0, True, 2)


def test_gather_range_sensors() -> None:
    env = swimmer_with([(3.0, 0.0, APPLE), (-3.0, 0.0, BOMB), (0.0, 4.5, BOMB), (7.0, 0.0, BOMB)])
    obs = env.unwrapped._get_obs()
    apples, bombs = obs[13:23], obs[23:33]
    # Straight ahead at distance 3 of range 6: sector 5 of 10 over [-pi/2, pi/2], reading 1 - 3/6.
    np.testing.assert_allclose(apples, np.eye(10)[5] * 0.5, atol=1e-9)
    # The bomb behind and the one beyond range are not seen; the one on the left edge (+pi/2) is.
    np.testing.assert_allclose(bombs, np.eye(10)[9] * 0.25, atol=1e-9)
    np.testing.assert_allclose(obs[10:13], env.unwrapped.com())  # own obs: qpos, qvel, centre of mass


def test_gather_objects_on_rllab_grid() -> None:
    env = gym.make("SparseSwimmerGather-v0")
    for seed in range(5):
        env.reset(seed=seed)
        objects = env.unwrapped.objects
        assert sorted(typ for *_, typ in objects) == [APPLE] * 8 + [BOMB] * 8
        cells = {(x, y) for x, y, _ in objects}
        assert len(cells) == 16
        assert all(x in range(-6, 5, 2) and y in range(-6, 5, 2) and x * x + y * y >= 4 for x, y in cells)


# -- all envs --------------------------------------------------------------------------------------
@pytest.mark.parametrize("env_id", IDS)
def test_seeded_reset_is_deterministic(env_id: str) -> None:
    first, second, other = gym.make(env_id), gym.make(env_id), gym.make(env_id)
    obs_a, _ = first.reset(seed=123)
    obs_b, _ = second.reset(seed=123)
    obs_c, _ = other.reset(seed=124)
    np.testing.assert_array_equal(obs_a, obs_b)
    assert not np.array_equal(obs_a, obs_c)
    actions = np.random.default_rng(0).uniform(
        first.action_space.low, first.action_space.high, (5, *first.action_space.shape)
    )
    for action in actions.astype(np.float32):
        np.testing.assert_array_equal(first.step(action)[0], second.step(action)[0])
    if env_id == "SparseSwimmerGather-v0":
        assert first.unwrapped.objects == second.unwrapped.objects


@pytest.mark.parametrize("env_id", IDS)
def test_random_rollout(env_id: str) -> None:
    env = gym.make(env_id)
    env.action_space.seed(0)
    env.reset(seed=0)
    for _ in range(300):
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        assert obs.shape == (OBS_DIM[env_id],) and np.all(np.isfinite(obs))
        assert isinstance(info["is_success"], bool)
        if env_id == "SparseSwimmerGather-v0":
            assert reward == int(reward) and info["is_success"] == (info["apples"] > 0)
        else:
            assert reward in (0.0, 1.0) and info["is_success"] == (reward == 1.0)
        if terminated or truncated:
            env.reset()
    env.close()


@pytest.mark.filterwarnings("ignore::UserWarning")  # advice on unbounded obs / unnormalized actions
@pytest.mark.parametrize("env_id", IDS)
def test_passes_gymnasium_env_checker(env_id: str) -> None:
    check_env(gym.make(env_id).unwrapped, skip_render_check=True)


def test_rgb_array_mode_is_accepted() -> None:
    # Rendering itself needs a GL backend (MUJOCO_GL=egl/osmesa); only construction is checked here.
    for env_id in ("SparseCartpoleSwingup-v0", "SparseDoublePendulum-v0", "SparseSwimmerGather-v0"):
        env = gym.make(env_id, render_mode="rgb_array")
        assert env.unwrapped.render_mode == "rgb_array"
        env.close()
