"""Hindsight Experience Replay (Andrychowicz et al. 2017; thesis 2.3.4, 5.4): the episode replay,
the "future" relabelling and its probability, reward recomputation, and the goal agent."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch

from pnoise_cli.agents.goal_replay import EpisodeGoalReplay, relabel_probability
from pnoise_cli.agents.her import GoalDDPGAgent, GoalNormalizer, policy_input
from pnoise_cli.config.agents import GoalDDPGConfig, HERConfig
from pnoise_cli.errors import UsageError
from pnoise_cli.explorers.eps_gaussian import EpsGaussianConfig, EpsGaussianNoise
from pnoise_cli.registry import resolve_config

OBS_DIM, GOAL_DIM, ACT_DIM = 2, 3, 2


def obs_at(episode: int, i: int) -> dict[str, np.ndarray]:
    """Observation i of a test episode: achieved goal (i, episode, 0) names its step exactly."""
    return {
        "observation": np.array([i, episode], dtype=np.float32),
        "achieved_goal": np.array([i, episode, 0.0], dtype=np.float32),
        "desired_goal": np.array([-1.0, -1.0, -1.0], dtype=np.float32),
    }


def fill(replay: EpisodeGoalReplay, lengths: list[int], reward: float = 7.0) -> None:
    """Store one episode per entry of ``lengths``; every stored reward is ``reward``."""
    for e, n in enumerate(lengths):
        for i in range(n):
            replay.add(0, obs_at(e, i), np.zeros(ACT_DIM), reward, obs_at(e, i + 1), False, i == n - 1)


class RewardSpy:
    """A compute_reward(achieved_goal, desired_goal, info) that records its calls: 0 when the
    goals match, else -1 (eq. 5.2)."""

    def __init__(self) -> None:
        self.calls: list[tuple[np.ndarray, np.ndarray, dict[str, Any]]] = []

    def __call__(self, achieved: np.ndarray, desired: np.ndarray, info: dict[str, Any]) -> np.ndarray:
        self.calls.append((achieved.copy(), desired.copy(), info))
        return -(np.linalg.norm(achieved - desired, axis=-1) > 0.05).astype(np.float32)


def make_replay(seed: int = 0, strategy: str = "future", p: float = 0.8, horizon: int = 5, **kw: Any):
    spy = RewardSpy()
    replay = EpisodeGoalReplay(
        kw.pop("capacity", 1000),
        horizon,
        OBS_DIM,
        GOAL_DIM,
        ACT_DIM,
        np.random.default_rng(seed),
        compute_reward=spy,
        strategy=strategy,
        relabel_probability=p,
    )
    return replay, spy


def test_ratio_4_to_1_is_relabel_probability_0_8() -> None:
    assert relabel_probability(4) == 0.8
    assert relabel_probability(0) == 0.0
    assert HERConfig().replay_k == 4 and HERConfig().replay_strategy == "future"
    with pytest.raises(ValueError):
        relabel_probability(-1)


def test_future_relabelling_draws_exactly_as_specified() -> None:
    """Same seed, same draws: t uniform over stored transitions, relabel w.p. 0.8, then the goal
    ag_i with i ~ U{t+1, ..., L} (eq. 2.13), in that order."""
    replay, _ = make_replay(seed=3)
    fill(replay, [5, 5, 5])
    got = replay.sample_transitions(64)

    rng = np.random.default_rng(3)
    flat = rng.integers(0, 15, size=64)
    episodes, steps = flat // 5, flat % 5
    relabel = rng.random(64) < 0.8
    future = rng.integers(steps + 1, 5 + 1)
    np.testing.assert_array_equal(got.episodes, episodes)
    np.testing.assert_array_equal(got.steps, steps)
    np.testing.assert_array_equal(got.relabelled, relabel)
    np.testing.assert_array_equal(got.goal_steps, np.where(relabel, future, -1))
    # The new goal is the achieved goal of step i of the same episode; the others keep theirs.
    np.testing.assert_array_equal(got.goals[relabel, 0], future[relabel])
    np.testing.assert_array_equal(got.goals[relabel, 1], episodes[relabel])
    np.testing.assert_array_equal(got.goals[~relabel], np.full((int((~relabel).sum()), 3), -1.0))
    # o_t and o_{t+1} of the right transition.
    np.testing.assert_array_equal(got.obs[:, 0], steps)
    np.testing.assert_array_equal(got.next_obs[:, 0], steps + 1)


def test_relabel_probability_and_future_indices_statistically() -> None:
    replay, _ = make_replay(seed=1)
    fill(replay, [5] * 4)
    got = replay.sample_transitions(40_000)
    assert abs(got.relabelled.mean() - 0.8) < 0.01  # binomial sd 0.002
    r = got.relabelled
    assert np.all(got.goal_steps[r] >= got.steps[r] + 1) and np.all(got.goal_steps[r] <= 5)
    # i uniform over {t+1, ..., L}: for t = 0, each of 1..5 with probability 1/5.
    first = r & (got.steps == 0)
    counts = np.bincount(got.goal_steps[first], minlength=6)[1:]
    assert np.all(np.abs(counts / counts.sum() - 0.2) < 0.03)
    # The final transition can only be relabelled with the final achieved goal.
    assert np.all(got.goal_steps[r & (got.steps == 4)] == 5)


def test_rewards_recomputed_with_compute_reward_for_relabelled_transitions_only() -> None:
    replay, spy = make_replay(seed=2)
    fill(replay, [5, 5], reward=7.0)
    got = replay.sample_transitions(256)
    r = got.relabelled
    assert len(spy.calls) == 1
    achieved, desired, info = spy.calls[0]
    # compute_reward(ag_{t+1}, g', info), exactly on the relabelled transitions.
    np.testing.assert_array_equal(achieved[:, 0], got.steps[r] + 1)
    np.testing.assert_array_equal(desired, got.goals[r])
    assert "is_success" in info and len(info["is_success"]) == r.sum()
    np.testing.assert_array_equal(got.rewards[r], spy(achieved, desired, {}))
    # g' = ag_{t+1} gives 0 (success), later goals -1; transitions keeping their goal keep r = 7.
    np.testing.assert_array_equal(got.rewards[r] == 0.0, got.goal_steps[r] == got.steps[r] + 1)
    assert np.all(got.rewards[~r] == 7.0)
    batch = replay.sample(32)
    assert batch.obs.shape == (32, OBS_DIM + GOAL_DIM) and batch.next_obs.shape == (32, OBS_DIM + GOAL_DIM)


def test_strategies_none_and_final() -> None:
    replay, spy = make_replay(strategy="none")
    fill(replay, [5, 5])
    got = replay.sample_transitions(500)
    assert not got.relabelled.any() and not spy.calls and np.all(got.goal_steps == -1)
    replay, _ = make_replay(strategy="final", p=1.0)
    fill(replay, [5, 3])
    got = replay.sample_transitions(500)
    assert got.relabelled.all()
    np.testing.assert_array_equal(got.goal_steps, np.where(got.episodes == 0, 5, 3))


def test_episodes_stored_per_stream_and_overwritten_oldest_first() -> None:
    replay, _ = make_replay(capacity=10, horizon=5)  # two episode slots
    assert replay.max_episodes == 2
    for i in range(3):  # two envs interleaved
        for stream in (0, 1):
            over = i == 2
            slot = replay.add(
                stream, obs_at(stream, i), np.zeros(2), -1.0, obs_at(stream, i + 1), False, over
            )
            assert (slot is not None) == over
    assert len(replay) == 6 and replay.stored_episodes == 2
    # Each slot holds one env's episode, in order, with o_L and ag_L after its last step.
    np.testing.assert_array_equal(replay.obs[0, :4, 0], [0, 1, 2, 3])
    np.testing.assert_array_equal(replay.obs[1, :4, 1], [1, 1, 1, 1])
    for i in range(5):  # an episode of horizon length is stored without ending
        replay.add(2, obs_at(9, i), np.zeros(2), -1.0, obs_at(9, i + 1), False, False)
    assert replay.lengths[0] == 5 and replay.obs[0, 0, 1] == 9 and len(replay) == 8


def test_transitions_uniform_over_stored_steps_with_unequal_lengths() -> None:
    replay, _ = make_replay()
    fill(replay, [5, 1])
    episodes, steps = replay.sample_steps(60_000)
    assert abs((episodes == 1).mean() - 1 / 6) < 0.01
    assert np.all(steps[episodes == 1] == 0) and np.all(steps < replay.lengths[episodes])


def test_goal_normalizer_keeps_separate_statistics_clipped_at_5() -> None:
    norm = GoalNormalizer(2, 1, clip=5.0)
    rng = np.random.default_rng(0)
    norm.update_parts(rng.normal(10.0, 2.0, (5000, 2)), rng.normal(-3.0, 0.5, (5000, 1)))
    assert np.allclose(norm.obs.mean, 10.0, atol=0.1) and np.allclose(norm.goal.mean, -3.0, atol=0.05)
    out = norm(torch.tensor([[10.0, 10.0, -3.0], [1000.0, -1000.0, 0.0]]))
    assert torch.allclose(out[0], torch.zeros(3), atol=0.1)
    assert out[1].tolist() == [5.0, -5.0, 5.0]
    restored = GoalNormalizer(2, 1, clip=5.0)
    restored.load_state_dict(norm.state_dict())
    assert np.allclose(restored.goal.var, norm.goal.var)


def goal_space() -> gym.spaces.Dict:
    return gym.spaces.Dict(
        {
            "observation": gym.spaces.Box(-np.inf, np.inf, (OBS_DIM,)),
            "achieved_goal": gym.spaces.Box(-np.inf, np.inf, (GOAL_DIM,)),
            "desired_goal": gym.spaces.Box(-np.inf, np.inf, (GOAL_DIM,)),
        }
    )


def make_agent(**changes: Any) -> GoalDDPGAgent:
    torch.manual_seed(0)
    config = HERConfig(batch_size=16, buffer_size=1000, horizon=5, **changes)
    space = gym.spaces.Box(-1.0, 1.0, (ACT_DIM,), np.float32)
    return GoalDDPGAgent(goal_space(), space, config, np.random.default_rng(0), compute_reward=RewardSpy())


def test_goal_agent_acts_on_observation_and_desired_goal() -> None:
    agent = make_agent()
    # Table 5.4 networks: 3 x 64 with LayerNorm, the critic takes the action at its first layer.
    assert [m.out_features for m in agent.actor.modules() if isinstance(m, torch.nn.Linear)] == [
        64,
        64,
        64,
        2,
    ]
    assert agent.critic.state_layers is not None and len(agent.critic.state_layers) == 0
    single = obs_at(0, 1)
    np.testing.assert_array_equal(policy_input(single), [1, 0, -1, -1, -1])  # achieved goal not used
    assert agent.act_with(agent.actor, single).shape == (ACT_DIM,)
    batch = {k: np.stack([v, v, v]) for k, v in single.items()}
    actions = agent.act_with(agent.actor, batch)
    assert actions.shape == (3, ACT_DIM) and np.allclose(actions[0], agent.eval_action(single), atol=1e-6)
    changed = dict(single, achieved_goal=np.array([9.0, 9.0, 9.0], dtype=np.float32))
    assert np.allclose(agent.eval_action(changed), agent.eval_action(single))


def test_goal_agent_stores_episodes_updates_normalizer_and_learns() -> None:
    agent = make_agent()
    for e in range(4):
        for i in range(5):
            agent.observe(
                obs_at(e, i), np.zeros(ACT_DIM), -1.0, obs_at(e, i + 1), False, i == 4, env_index=e % 2
            )
    assert len(agent.replay) == 20 and agent.replay.stored_episodes == 4
    assert agent.normalizer.obs.count == 20 and agent.normalizer.goal.count == 20
    # The goal statistics see the relabelled goals (achieved goals, here >= 0), not only -1.
    assert agent.normalizer.goal.mean[0] > -1.0
    assert agent.sample_states(8).shape == (8, OBS_DIM + GOAL_DIM)
    before = [p.detach().clone() for p in agent.actor.parameters()]
    for step in range(1, 6):
        agent.learn(step, 4)
    assert agent.gradient_steps == 5
    assert any(not torch.equal(a, b) for a, b in zip(before, agent.actor.parameters(), strict=True))


def test_goal_agent_refuses_flat_observations() -> None:
    with pytest.raises(ValueError, match="Dict observation space"):
        GoalDDPGAgent(
            gym.spaces.Box(-1, 1, (3,)),
            gym.spaces.Box(-1, 1, (2,)),
            GoalDDPGConfig(),
            np.random.default_rng(0),
        )


class FixedPolicyAgent:
    """The part of an agent EpsGaussianNoise uses: a constant behaviour action."""

    def behaviour_action(self, obs: Any) -> np.ndarray:
        return np.full(4, 0.5, dtype=np.float32)

    def random_action(self, rng: np.random.Generator) -> np.ndarray:
        return rng.uniform(-1.0, 1.0, size=4).astype(np.float32)


def test_eps_gaussian_is_uniform_w_p_eps_else_gaussian_around_the_policy() -> None:
    explorer = EpsGaussianNoise(FixedPolicyAgent(), np.random.default_rng(0), EpsGaussianConfig())  # type: ignore[arg-type]
    actions = np.stack([explorer.select_action(None) for _ in range(20_000)])
    near = np.all(np.abs(actions - 0.5) < 0.5, axis=1)  # > 4.99 sigma from 0.5 is never Gaussian
    assert abs((~near).mean() - 0.2 * (1 - 0.5**4)) < 0.01  # uniform ones that fall outside
    gaussian = actions[np.all(np.abs(actions - 0.5) < 0.45, axis=1)]
    assert abs(gaussian.std() - 0.1) < 0.01 and abs(gaussian.mean() - 0.5) < 0.01
    assert explorer.state() == {"epsilon": 0.2, "sigma": 0.1}


def test_table_5_4_defaults_for_the_fetch_family() -> None:
    config = resolve_config("her", "param", "FetchPush-v4", {}, 0)
    a = config.agent
    assert isinstance(a, HERConfig)
    assert (a.actor_hidden_sizes, a.critic_hidden_sizes, a.critic_action_layer, a.layer_norm) == (
        [64, 64, 64],
        [64, 64, 64],
        1,
        True,
    )
    assert (a.tau, a.batch_size, a.actor_learning_rate, a.critic_learning_rate, a.gamma) == (
        1e-3,
        128,
        1e-3,
        1e-3,
        0.98,
    )
    assert (a.buffer_size, a.horizon, a.num_envs, a.replay_strategy, a.replay_k) == (
        100_000,
        50,
        16,
        "future",
        4,
    )
    assert (a.normalize_observations, a.observation_clip) == (True, 5.0)
    e = config.explorer
    assert (e.sigma_init, e.action_sigma, e.adapt_interval, e.delta) == (0.03, 0.1, 50, None)
    p = config.protocol
    assert (p.steps, p.eval_every_steps, p.episodes, p.stop_when_solved) == (500_000, 2500, None, False)
    noise = resolve_config("her", "eps-gaussian", "FetchPush-v4", {}, 0).explorer
    assert (noise.eps, noise.sigma) == (0.2, 0.1)
    assert resolve_config("ddpg", "gaussian", "FetchPush-v4", {}, 0).explorer.sigma == 0.1


def test_the_four_thesis_configurations_are_selectable() -> None:
    for agent, strategy in (("ddpg", "none"), ("her", "future")):
        for explorer in ("eps-gaussian", "param"):
            config = resolve_config(agent, explorer, "FetchPickAndPlace-v4", {}, 0, {"num_envs": 1})
            assert isinstance(config.agent, GoalDDPGConfig) and config.agent.replay_strategy == strategy
            assert config.agent.num_envs == 1
    with pytest.raises(UsageError, match="fetch"):
        resolve_config("her", "param", "HalfCheetah-v5", {}, 0)
    with pytest.raises(UsageError, match="replay_strategy"):
        resolve_config("her", "param", "FetchReach-v4", {}, 0, {"replay_strategy": "episode"})
    with pytest.raises(UsageError, match="num_envs"):
        resolve_config("her", "param", "FetchReach-v4", {}, 0, {"num_envs": 0})
    # Dense DDPG keeps its own defaults.
    assert resolve_config("ddpg", "param", "HalfCheetah-v5", {}, 0).agent.critic_action_layer == 2


def test_envs_num_and_envs_mode_name_the_parallel_env_settings() -> None:
    """``--set envs.num=K`` and ``envs.mode`` are the agent's num_envs and vector_env; a run
    without parallel envs (the chain's DQN) refuses them with the name the user typed, and who
    uses it (issue 28: a setting the run's agent does not read)."""
    config = resolve_config("her", "param", "FetchReach-v4", {}, 0, {"envs.num": 1, "envs.mode": "async"})
    assert (config.agent.num_envs, config.agent.vector_env) == (1, "async")
    with pytest.raises(
        UsageError, match=r"--set envs\.num: dqn does not use this setting \(ddpg on fetch envs, her"
    ):
        resolve_config("dqn", "param", "Chain-v0", {}, 0, {"envs.num": 2})


def test_vector_param_noise_adapts_every_50_env_steps_over_all_envs() -> None:
    """T_adapt counts transitions: with 16 envs a vector step is 16 env steps, so sigma moves each
    time the env-step count crosses a multiple of 50 (vector steps 4, 7, 10, 13, 16, ...)."""
    from pnoise_cli.explorers.param_noise import VectorParamNoise

    adapted: list[int] = []

    class Counting(VectorParamNoise):
        def measure_and_adapt(self) -> None:
            adapted.append(self.current)

    explorer = Counting.__new__(Counting)
    explorer.num_envs = 16
    explorer.config = type("C", (), {"adapt_interval": 50})()
    for step in range(1, 17):
        explorer.current = step
        explorer.after_step(step)
    assert adapted == [4, 7, 10, 13, 16]  # 16 * 16 = 256 env steps: 5 multiples of 50


def test_raw_observations_are_clipped_before_the_statistics_and_the_networks() -> None:
    """The HER reference's clip_obs = 200: a reading of 1e6 counts as 200 in the running
    statistics and reaches the networks as 200; values inside the range are left as they are."""
    clipped, plain = GoalNormalizer(2, 1, clip=5.0, raw_clip=200.0), GoalNormalizer(2, 1, clip=5.0)
    rows = np.array([[1e6, 1.0], [3.0, -2.0]]), np.array([[-1e6], [0.5]])
    clipped.update_parts(*rows)
    plain.update_parts(np.array([[200.0, 1.0], [3.0, -2.0]]), np.array([[-200.0], [0.5]]))
    np.testing.assert_allclose(clipped.obs.mean, plain.obs.mean)
    np.testing.assert_allclose(clipped.goal.mean, plain.goal.mean)
    states = torch.tensor([[1e6, 1.0, -1e6], [3.0, -2.0, 0.5]])
    expected = plain(torch.tensor([[200.0, 1.0, -200.0], [3.0, -2.0, 0.5]]))
    torch.testing.assert_close(clipped(states), expected)
    torch.testing.assert_close(clipped(states[1:]), plain(states[1:]))  # in range: unchanged
