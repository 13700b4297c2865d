"""The Push penetration penalty (thesis 5.4.1; envs/fetch.py): it fires on a finger pressed into
the table, is zero in the air, is part of the reward the env returns, survives HER's relabelling,
and leaves the env key and config hash of runs without it as they were."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import pytest

from envs.fetch import PUSH_PENETRATION_PENALTY, PenetrationPenalty
from pnoise_cli.agents.goal_replay import EpisodeGoalReplay
from pnoise_cli.errors import UsageError
from pnoise_cli.registry import make_env, resolve_config


def push_config(**env_kwargs: Any) -> Any:
    return resolve_config("her", "eps-gaussian", "FetchPush-v4", env_kwargs, 0, {})


def driven(env: gym.Env, z: float, steps: int) -> list[tuple[float, dict[str, Any], dict[str, Any]]]:
    """(reward, obs, info) of ``steps`` steps with the gripper driven up (z > 0) or down into the
    table (z < 0), from a reset."""
    env.reset(seed=0)
    out = []
    for _ in range(steps):
        obs, reward, _, _, info = env.step(np.array([0.0, 0.0, z, 0.0]))
        out.append((float(reward), obs, info))
    return out


def penalty_wrapper(env: gym.Env) -> PenetrationPenalty:
    while not isinstance(env, PenetrationPenalty):
        env = env.env  # type: ignore[attr-defined]
    return env


def test_the_penalty_fires_on_the_table_and_is_part_of_the_reward() -> None:
    env = make_env(push_config(penetration_penalty=PUSH_PENETRATION_PENALTY))
    steps = driven(env, -1.0, 30)
    penalties = [info["penetration_penalty"] for _, _, info in steps]
    # Both fingers a few millimetres into the table, at 0.1 per mm.
    assert all(-1.0 < p < -0.1 for p in penalties[5:])
    fetch: Any = env.unwrapped
    for reward, obs, info in steps:
        goal_reward = float(fetch.compute_reward(obs["achieved_goal"], obs["desired_goal"], info))
        assert reward == pytest.approx(goal_reward + info["penetration_penalty"])
    # Lifted off the table, nothing touches: no penalty.
    lifted = [info["penetration_penalty"] for _, _, info in driven(env, 1.0, 10)]
    assert lifted[-1] == 0.0


def test_the_penalty_is_the_deepest_point_of_each_finger_contact() -> None:
    """Read from MuJoCo directly: per (finger, table/block) pair the deepest contact point, summed."""
    import mujoco

    env = make_env(push_config(penetration_penalty=50.0))
    driven(env, -1.0, 20)
    fetch: Any = env.unwrapped
    model, data = fetch.model, fetch.data

    def body(geom: int) -> str:
        return mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, model.geom_bodyid[geom]) or ""

    deepest: dict[tuple[str, str], float] = {}
    for c in data.contact[: data.ncon]:
        pair = tuple(sorted((body(c.geom1), body(c.geom2))))
        if c.dist < 0 and any("finger" in b for b in pair) and any(b in ("table0", "object0") for b in pair):
            deepest[pair] = max(deepest.get(pair, 0.0), -c.dist)  # type: ignore[index]
    assert len(deepest) >= 2  # both fingers touch the table
    assert penalty_wrapper(env).depth() == pytest.approx(sum(deepest.values()))


def test_off_by_default_and_runs_keep_their_hash() -> None:
    config = push_config()
    assert config.env.kwargs == {}  # as stored before the option existed: same env key and hash
    env = make_env(config)
    assert all("penetration_penalty" not in info for _, _, info in driven(env, -1.0, 5))
    assert push_config(penetration_penalty=100.0).env.kwargs == {"penetration_penalty": 100.0}


def test_bad_uses_are_refused() -> None:
    with pytest.raises(UsageError, match="penetration_penalty"):
        resolve_config("her", "eps-gaussian", "FetchReach-v4", {"penetration_penalty": 1.0}, 0, {})
    with pytest.raises(UsageError, match="penetration_penalty"):
        push_config(penetration_penalty=-1.0)


def test_her_relabelling_keeps_the_penalty() -> None:
    """A relabelled reward is compute_reward(ag', g') plus the stored penalty of that step."""

    def compute_reward(achieved: np.ndarray, goal: np.ndarray, info: Any) -> np.ndarray:
        return -(np.linalg.norm(achieved - goal, axis=-1) > 0.05).astype(np.float32)

    replay = EpisodeGoalReplay(
        100, 4, 2, 3, 4, np.random.default_rng(0), compute_reward=compute_reward, relabel_probability=1.0
    )
    penalties = [-0.1, 0.0, -0.3, -0.2]
    for t in range(4):
        obs = {
            "observation": np.zeros(2),
            "achieved_goal": np.full(3, float(t)),
            "desired_goal": np.full(3, 9.0),
        }
        nxt = {
            "observation": np.zeros(2),
            "achieved_goal": np.full(3, float(t + 1)),
            "desired_goal": np.full(3, 9.0),
        }
        replay.add(
            0,
            obs,
            np.zeros(4),
            -1.0 + penalties[t],
            nxt,
            False,
            t == 3,
            info={"penetration_penalty": penalties[t]},
        )
    sample = replay.transitions(np.zeros(200, dtype=np.int64), np.arange(200) % 4)
    goal_rewards = compute_reward(sample.achieved_next, sample.goals, None)
    expected = goal_rewards + np.array(penalties, dtype=np.float32)[sample.steps]
    np.testing.assert_allclose(sample.rewards, expected, rtol=0, atol=1e-6)
    assert (goal_rewards == 0).any() and (goal_rewards == -1).any()  # both kinds were relabelled
