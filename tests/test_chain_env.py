"""The chain of thesis 5.1 exactly as defined: states, rewards, horizon, thermometer code."""

import gymnasium as gym
import numpy as np
import pytest

import envs  # noqa: F401
from envs.chain import LEFT, RIGHT, ChainEnv, optimal_return


def test_start_state_and_thermometer_observation() -> None:
    env = ChainEnv(n=6)
    obs, info = env.reset(seed=0)
    assert info["state"] == 2
    np.testing.assert_array_equal(obs, [1, 1, 0, 0, 0, 0])
    obs, *_ = env.step(RIGHT)
    np.testing.assert_array_equal(obs, [1, 1, 1, 0, 0, 0])
    assert obs.dtype == np.float32


def test_rewards_at_the_ends_and_self_loops() -> None:
    env = ChainEnv(n=5)
    env.reset()
    _, reward, *_ = env.step(LEFT)  # s2 -> s1
    assert reward == pytest.approx(0.001)
    _, reward, *_ = env.step(LEFT)  # s1 stays s1
    assert env.state == 1 and reward == pytest.approx(0.001)
    for _ in range(3):
        _, reward, *_ = env.step(RIGHT)  # s1 -> s4
    assert env.state == 4 and reward == 0.0
    _, reward, *_ = env.step(RIGHT)  # s5 = sN
    assert env.state == 5 and reward == 1.0
    _, reward, *_ = env.step(RIGHT)  # sN stays sN
    assert env.state == 5 and reward == 1.0


@pytest.mark.parametrize("n", [4, 10, 57, 100])
def test_horizon_is_n_plus_9(n: int) -> None:
    env = ChainEnv(n=n)
    env.reset()
    for t in range(1, n + 10):
        _, _, terminated, truncated, _ = env.step(RIGHT)
        assert not terminated
        assert truncated == (t == n + 9)


@pytest.mark.parametrize("n", [4, 10, 100])
def test_optimal_return_by_rolling_out_always_right(n: int) -> None:
    # N-2 moves reach sN, then the remaining 11 of the N+9 steps pay 1 each: 12 in all.
    assert optimal_return(n) == pytest.approx(12.0)
    # Always-left earns 0.001 on each of its N+9 steps: far below, for every N up to 100.
    assert 0.001 * (n + 9) < optimal_return(n)


def test_n_below_four_is_refused() -> None:
    with pytest.raises(ValueError, match=">= 4"):
        ChainEnv(n=3)


def test_registered_with_gymnasium() -> None:
    env = gym.make("Chain-v0", n=20)
    obs, _ = env.reset(seed=1)
    assert obs.shape == (20,)
    assert env.action_space.n == 2
