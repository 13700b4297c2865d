"""The Atari envs (thesis 5.2.1), checked frame by frame against their definition: a raw ALE env
stepped alongside with the same seed and actions says what each preprocessed observation,
reward, no-op start and life-loss flag must be."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from ale_py.env import AtariEnv

from envs.atari import MAX_FRAMES, THESIS_GAMES, DQNPreprocessing, make_atari_env
from pnoise_cli.errors import UsageError
from pnoise_cli.registry import ENVS, make_env, resolve_config


def raw_env(game: str) -> AtariEnv:
    """The ALE env the preprocessing wraps, one emulator frame per step, no sticky actions."""
    return AtariEnv(
        game=game,
        frameskip=1,
        repeat_action_probability=0.0,
        full_action_space=False,
        max_num_frames_per_episode=MAX_FRAMES,
    )


def preprocessing_of(env: gym.Env) -> DQNPreprocessing:
    while not isinstance(env, DQNPreprocessing):
        env = env.env
    return env


def reference_preprocess(rgb: np.ndarray) -> np.ndarray:
    """The definition, written out plainly: luminance 0.299 R + 0.587 G + 0.114 B, then each of
    the 84 x 84 output pixels is the area-weighted mean of the input pixels it covers."""
    gray = np.rint(rgb.astype(np.float64) @ np.array([0.299, 0.587, 0.114]))
    height, width = gray.shape
    out = np.zeros((84, 84))
    sy, sx = height / 84, width / 84

    def weights(i: int, scale: float) -> tuple[int, np.ndarray]:
        lo, hi = i * scale, (i + 1) * scale
        first = int(np.floor(lo))
        last = min(int(np.ceil(hi)), round(scale * 84))
        cells = np.arange(first, last)
        return first, (np.minimum(hi, cells + 1) - np.maximum(lo, cells)) / scale

    for i in range(84):
        y0, wy = weights(i, sy)
        for j in range(84):
            x0, wx = weights(j, sx)
            out[i, j] = wy @ gray[y0 : y0 + len(wy), x0 : x0 + len(wx)] @ wx
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)


def test_the_21_thesis_games_are_registered_with_their_action_sets() -> None:
    for game, (rom, n_actions) in THESIS_GAMES.items():
        spec = ENVS[game]
        assert spec.family == "atari" and spec.action_kind == "discrete"
        assert gym.spec(spec.gym_id).kwargs == {"game": rom}
        env = raw_env(rom)
        assert env.action_space.n == n_actions, game  # the |A| listed in thesis 5.2.1
        env.close()


def test_observations_are_four_stacked_84x84_uint8_frames() -> None:
    env = make_env(resolve_config("dqn", "eps-greedy", "Pong", {}, 0))
    obs, _ = env.reset(seed=0)
    assert env.observation_space == gym.spaces.Box(0, 255, (4, 84, 84), np.uint8)
    assert obs.shape == (4, 84, 84) and obs.dtype == np.uint8
    # At reset the stack repeats the first frame (FrameStackObservation, padding "reset").
    assert all(np.array_equal(obs[k], obs[3]) for k in range(3))
    next_obs, *_ = env.step(0)
    assert np.array_equal(next_obs[:3], obs[1:])
    env.close()


def test_preprocess_is_luminance_then_area_resize() -> None:
    pre = preprocessing_of(make_atari_env("pong"))
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 256, (210, 160, 3), dtype=np.uint8)]
    env = raw_env("pong")
    env.reset(seed=0)
    frames += [env.step(int(rng.integers(6)))[0] for _ in range(40)][-2:]
    for rgb in frames:
        ours, reference = pre.preprocess(rgb).astype(int), reference_preprocess(rgb).astype(int)
        # Equal up to the rounding of values within float error of a half (fixed-point luma).
        assert np.abs(ours - reference).max() <= 1
        assert (ours != reference).mean() < 0.01


@pytest.mark.parametrize("game", ["space_invaders", "pong"])
def test_frame_skip_max_pools_the_last_two_raw_frames_and_sums_true_rewards(game: str) -> None:
    env = make_atari_env(game)
    pre = preprocessing_of(env)
    raw = raw_env(game)
    obs, info = env.reset(seed=7)
    frame, _ = raw.reset(seed=7)
    for _ in range(info["noops"]):
        frame = raw.step(0)[0]
    assert np.array_equal(obs[-1], pre.preprocess(frame))
    rng = np.random.default_rng(1)
    rewards, max_pool_mattered = [], False
    for _ in range(250):
        action = int(rng.integers(env.action_space.n))
        obs, reward, terminated, truncated, _ = env.step(action)
        raw_rewards, last_two = [], [frame]
        for _ in range(4):  # frame skip 4: the action repeated on 4 emulator frames
            frame, r, raw_terminated, raw_truncated, _ = raw.step(action)
            raw_rewards.append(r)
            last_two = [last_two[-1], frame]
            if raw_terminated or raw_truncated:
                break
        expected = pre.preprocess(np.maximum(*last_two))
        assert np.array_equal(obs[-1], expected)
        max_pool_mattered |= not np.array_equal(expected, pre.preprocess(last_two[-1]))
        assert reward == sum(raw_rewards)  # the true score, not clipped
        rewards.append(reward)
        assert (terminated, truncated) == (raw_terminated, raw_truncated)
        if terminated or truncated:
            break
    assert max_pool_mattered
    assert any(r != 0 for r in rewards)
    if game == "space_invaders":
        assert max(rewards) > 1  # an unclipped score: aliens are worth 5 to 30


def test_noop_starts_play_between_1_and_30_noop_frames() -> None:
    env = make_atari_env("breakout")
    counts = []
    for episode in range(25):
        _, info = env.reset(seed=0 if episode == 0 else None)  # seeding reloads the ROM: once
        assert 1 <= info["noops"] <= 30
        assert info["episode_frame_number"] == info["noops"]  # raw emulator frames of NOOP
        counts.append(info["noops"])
    assert len(set(counts)) > 5
    _, info = make_atari_env("breakout", noop_max=0).reset(seed=0)
    assert info["noops"] == 0 and info["episode_frame_number"] == 0


def test_life_loss_is_flagged_without_ending_the_episode() -> None:
    env = make_atari_env("breakout")
    _, info = env.reset(seed=3)
    lives = info["lives"]
    assert lives == 5
    rng = np.random.default_rng(0)
    losses = 0
    for _ in range(2000):
        _, _, terminated, truncated, info = env.step(int(rng.integers(4)))
        assert info["life_lost"] == (info["lives"] < lives)
        lives = info["lives"]
        losses += info["life_lost"]
        if info["life_lost"] and lives > 0:
            assert not terminated  # the episode goes on after a lost life
        if terminated or truncated:
            break
    assert terminated and lives == 0 and losses == 5


def test_sticky_actions_are_an_env_kwarg_stored_with_the_run() -> None:
    default = resolve_config("dqn", "eps-greedy", "Pong", {}, 0)
    assert default.to_dict()["env"]["kwargs"] == {"fire": 0, "sticky": 0.0}
    sticky = resolve_config("dqn", "eps-greedy", "Pong", {"sticky": 0.25}, 0)
    assert sticky.to_dict()["env"]["kwargs"] == {"fire": 0, "sticky": 0.25}
    assert sticky.config_hash() != default.config_hash()
    for config, p in ((default, 0.0), (sticky, 0.25)):
        env = make_env(config)
        assert env.unwrapped.ale.getFloat("repeat_action_probability") == pytest.approx(p)
        assert env.action_space.n == 6  # the minimal action set, not the full 18
        env.close()
    with pytest.raises(UsageError, match="sticky"):
        resolve_config("dqn", "eps-greedy", "Pong", {"sticky": 1.5}, 0)


def test_any_ale_game_by_its_ale_id() -> None:
    assert "ALE/Pong-v5" in ENVS and ENVS["ALE/Pong-v5"].gym_id == ENVS["Pong"].gym_id
    config = resolve_config("dqn", "param-eps", "ALE/Asteroids-v5", {"sticky": 0.25}, 0)
    env = make_env(config)
    assert env.observation_space.shape == (4, 84, 84)
    assert env.unwrapped.ale.getFloat("repeat_action_probability") == pytest.approx(0.25)
    env.close()
    assert "ALE/Asteroids-v5" not in dict(ENVS)  # usable, not listed by `pnoise list`
    for unknown in ("ALE/NoSuchGame-v5", "ALE/Pong-ram-v5", "Asteroids"):
        assert unknown not in ENVS
        with pytest.raises(UsageError, match="unknown env"):
            resolve_config("dqn", "eps-greedy", unknown, {}, 0)


def test_atari_renders_rgb_frames() -> None:
    env = make_env(resolve_config("dqn", "eps-greedy", "Pong", {}, 0), render=True)
    env.reset(seed=0)
    assert env.render().shape == (210, 160, 3)
    env.close()


def noop_play(env: gym.Env, steps: int) -> tuple[int, bool]:
    """Lives lost, and whether the game ended, when only NOOP is played for ``steps`` steps."""
    env.reset(seed=1)
    lost = 0
    for _ in range(steps):
        _, _, terminated, truncated, info = env.step(0)
        lost += info["life_lost"]
        if terminated or truncated:
            return lost, True
    return lost, False


def test_breakout_waits_for_fire_unless_fire_is_set() -> None:
    """Without FIRE the ball is never served: NOOP play loses nothing (and would run to the
    108 000-frame limit, as a greedy policy that never fires does). With fire=1 the env serves at
    the start of every life, so NOOP play loses all 5 lives and ends the game."""
    assert noop_play(make_atari_env("breakout"), 1000) == (0, False)
    assert noop_play(make_atari_env("breakout", fire=1), 5000) == (5, True)


def test_fire_is_an_env_kwarg_checked_against_the_game() -> None:
    config = resolve_config("dqn", "eps-greedy", "Breakout", {"fire": 1}, 0)
    assert config.to_dict()["env"]["kwargs"] == {"fire": 1, "sticky": 0.0}
    assert config.config_hash() != resolve_config("dqn", "eps-greedy", "Breakout", {}, 0).config_hash()
    env = make_env(config)
    assert noop_play(env, 5000) == (5, True)
    env.close()
    with pytest.raises(UsageError, match="freeway has none"):
        resolve_config("dqn", "eps-greedy", "Freeway", {"fire": 1}, 0)
    with pytest.raises(UsageError, match="fire"):
        resolve_config("dqn", "eps-greedy", "Breakout", {"fire": 2}, 0)
