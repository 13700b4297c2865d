"""DDPG (thesis 5.3.2) and the continuous explorers, checked directly on real MuJoCo envs."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from pnoise_cli.agents.ddpg import Critic, DDPGAgent, rms_action_distance, soft_update
from pnoise_cli.agents.normalizer import RunningNormalizer
from pnoise_cli.errors import UsageError
from pnoise_cli.explorers.action_noise import GaussianActionNoise, OrnsteinUhlenbeckNoise
from pnoise_cli.explorers.param_noise import AdaptiveParamNoise
from pnoise_cli.registry import Seeds, build_agent, build_explorer, make_env, resolve_config


def build(explorer: str = "param", env: str = "HalfCheetah-v5", **overrides: object):
    config = resolve_config("ddpg", explorer, env, {}, 0, dict(overrides))
    seeds = Seeds.from_seed(0)
    e = make_env(config)
    agent = build_agent(config, e, seeds)
    return config, e, agent, build_explorer(config, agent, seeds)


def test_thesis_hyperparameters_are_the_defaults() -> None:
    config, _, _agent, explorer = build()
    a = config.agent
    assert (a.actor_hidden_sizes, a.critic_hidden_sizes, a.layer_norm, a.critic_action_layer) == (
        [64, 64],
        [64, 64],
        True,
        2,
    )
    assert (a.tau, a.actor_learning_rate, a.critic_learning_rate, a.critic_l2) == (1e-3, 1e-4, 1e-3, 1e-2)
    assert (a.batch_size, a.buffer_size, a.gamma, a.observation_clip) == (128, 100_000, 0.99, 5.0)
    assert isinstance(explorer, AdaptiveParamNoise)
    assert explorer.delta == 0.2 and explorer.sigma == 0.1
    p = config.protocol
    assert (p.steps, p.eval_every_steps, p.eval_episodes) == (1_000_000, 10_000, 10)


def test_sparse_family_uses_sigma_0_6() -> None:
    for name in ("gaussian", "ou"):
        config = resolve_config("ddpg", name, "SparseMountainCar-v0", {}, 0)
        assert config.explorer.sigma == 0.6
    assert resolve_config("ddpg", "param", "SparseMountainCar-v0", {}, 0).explorer.action_sigma == 0.6


def test_actor_is_tanh_bounded_and_rescaled_to_env_bounds() -> None:
    _, env, agent, _ = build(env="InvertedPendulum-v5")  # actions in [-3, 3]
    assert np.allclose(agent.env_action(np.array([-1.0])), [-3.0])
    assert np.allclose(agent.env_action(np.array([0.5])), [1.5])
    assert np.allclose(agent.env_action(np.array([7.0])), [3.0])  # clipped first
    with torch.no_grad():
        agent.actor.body.layers[-1].bias.fill_(100.0)
    obs, _ = env.reset(seed=0)
    action = agent.act_with(agent.actor, obs)
    assert np.all(action <= 1.0) and np.all(action > 0.99)


def test_critic_takes_the_action_at_its_second_layer() -> None:
    critic = Critic(17, 6, [64, 64], True, action_layer=2)
    first = critic.state_layers[0]
    assert isinstance(first, nn.Linear) and first.in_features == 17
    assert critic.joint_layers[0].in_features == 64 + 6
    at_input = Critic(17, 6, [64, 64], True, action_layer=1)
    assert len(at_input.state_layers) == 0 and at_input.joint_layers[0].in_features == 17 + 6
    kinds = [type(m).__name__ for m in critic.joint_layers]
    assert kinds == ["Linear", "LayerNorm", "ReLU"]
    # L2 applies to the hidden weights only, not the output layer.
    l2 = {id(w) for w in critic.l2_weights()}
    assert id(critic.output.weight) not in l2 and len(l2) == 2


def test_rms_distance_is_eq_4_12() -> None:
    a = torch.tensor([[0.0, 0.0], [1.0, -1.0]])
    b = torch.tensor([[0.3, -0.4], [1.0, -0.2]])
    by_hand = np.sqrt(np.mean([0.09, 0.16, 0.0, 0.64]))
    assert float(rms_action_distance(a, b)) == pytest.approx(by_hand)


def test_param_noise_perturbs_the_actor_only_and_never_layer_norm() -> None:
    _, _env, agent, explorer = build()
    explorer.sigma = 0.3
    critic_before = [p.clone() for p in agent.critic.parameters()]
    explorer.on_episode_start(0)
    for module_name, module in agent.actor.named_modules():
        twin = dict(explorer.perturbed_policy.named_modules())[module_name]
        for (_, p), (_, q) in zip(
            module.named_parameters(recurse=False), twin.named_parameters(recurse=False), strict=True
        ):
            if isinstance(module, nn.LayerNorm):
                assert torch.equal(p, q)
            elif isinstance(module, nn.Linear):
                assert not torch.equal(p, q)
    for old, new in zip(critic_before, agent.critic.parameters(), strict=True):
        assert torch.equal(old, new)


def test_param_noise_distance_is_measured_in_normalized_action_space() -> None:
    _, env, agent, explorer = build()
    obs, _ = env.reset(seed=0)
    for _ in range(200):
        action = agent.random_action(np.random.default_rng(1))
        next_obs, reward, terminated, truncated, _ = env.step(agent.env_action(action))
        agent.observe(obs, action, reward, next_obs, terminated, truncated)
        obs = next_obs
    explorer.sigma = 0.5
    states = agent.replay.sample_states(128)
    explorer.perturb(explorer.measuring_policy)
    with torch.no_grad():
        normalized = agent.normalizer(states)
        expected = float(
            torch.sqrt(((agent.actor(normalized) - explorer.measuring_policy(normalized)) ** 2).mean())
        )
    assert agent.policy_distance(explorer.measuring_policy, states) == pytest.approx(expected)
    assert 0 < expected <= 2.0


def test_gaussian_noise_has_sigma_and_stays_in_bounds() -> None:
    _, env, agent, _ = build("gaussian")
    explorer = build_explorer(
        resolve_config("ddpg", "gaussian", "HalfCheetah-v5", {}, 0), agent, Seeds.from_seed(3)
    )
    assert isinstance(explorer, GaussianActionNoise)
    obs, _ = env.reset(seed=0)
    base = agent.behaviour_action(obs)
    samples = np.array([explorer.select_action(obs) for _ in range(3000)])
    assert np.all(np.abs(samples) <= 1.0)
    inside = np.abs(base) < 0.3  # far from the clip, the spread is sigma
    assert np.std(samples[:, inside] - base[inside]) == pytest.approx(0.2, rel=0.1)


def test_ou_noise_is_correlated_and_reset_each_episode() -> None:
    _, _env, agent, _ = build("ou", **{"explorer.sigma": 0.6})
    explorer = OrnsteinUhlenbeckNoise(agent, np.random.default_rng(0), agent_config_ou(0.6))
    xs = np.array([explorer.next_noise((1,))[0] for _ in range(20000)])
    lag1 = np.corrcoef(xs[:-1], xs[1:])[0, 1]
    assert lag1 > 0.99  # theta * dt = 0.0015: strongly correlated from step to step
    explorer.on_episode_start(1)
    assert explorer.x is None
    first = explorer.next_noise((1,))
    assert abs(first[0]) < 0.6 * np.sqrt(1e-2) * 5  # one step from 0


def agent_config_ou(sigma: float):
    from pnoise_cli.config import OrnsteinUhlenbeckConfig

    return OrnsteinUhlenbeckConfig(sigma=sigma)


def test_running_normalizer_matches_numpy_and_clips() -> None:
    rng = np.random.default_rng(0)
    data = rng.normal(3.0, 2.0, size=(1000, 4))
    norm = RunningNormalizer((4,), clip=5.0)
    for chunk in np.array_split(data, 7):
        norm.update(chunk)
    assert np.allclose(norm.mean, data.mean(0)) and np.allclose(norm.var, data.var(0))
    out = norm(torch.tensor([[3.0, 3.0, 3.0, 1000.0]], dtype=torch.float32))
    assert float(out[0, 0]) == pytest.approx((3.0 - data.mean(0)[0]) / data.std(0)[0], abs=1e-4)
    assert float(out[0, 3]) == 5.0


def test_soft_update_moves_targets_by_tau() -> None:
    online, target = nn.Linear(3, 2), nn.Linear(3, 2)
    before = [p.detach().clone() for p in target.parameters()]
    soft_update(list(target.parameters()), list(online.parameters()), 0.001)
    for b, t, o in zip(before, target.parameters(), online.parameters(), strict=True):
        assert torch.allclose(t, 0.999 * b + 0.001 * o)


def test_critic_l2_is_weight_decay_on_hidden_weights_only() -> None:
    # Adam's coupled weight decay adds l2 * w to the gradient: the gradient of 0.5 * l2 * ||w||^2.
    _, _, agent, _ = build()
    groups = agent.critic_optimizer.param_groups
    assert groups[0]["weight_decay"] == 1e-2 and groups[1]["weight_decay"] == 0.0
    decayed = {id(p) for p in groups[0]["params"]}
    assert decayed == {id(w) for w in agent.critic.l2_weights()}
    assert id(agent.critic.output.weight) not in decayed
    assert all(id(p) not in decayed for p in agent.critic.output.parameters())
    assert len(groups[0]["params"]) + len(groups[1]["params"]) == len(list(agent.critic.parameters()))


def test_ddpg_learns_a_fixed_target_and_stores_normalized_actions() -> None:
    _, env, agent, _ = build(env="InvertedPendulum-v5")
    assert isinstance(agent, DDPGAgent)
    obs, _ = env.reset(seed=0)
    for _ in range(256):
        agent.observe(obs, np.array([0.5], dtype=np.float32), 1.0, obs, True, False)
    assert np.allclose(agent.replay.actions[:256], 0.5)
    for _ in range(400):
        agent.update(agent.replay.sample(128))
    with torch.no_grad():
        q = agent.critic(
            agent.normalizer(torch.as_tensor(obs[None], dtype=torch.float32)), torch.tensor([[0.5]])
        )
    assert float(q) == pytest.approx(1.0, abs=0.15)


@pytest.mark.parametrize(
    ("agent", "explorer", "env", "reason"),
    [
        ("dqn", "param", "HalfCheetah-v5", "dqn needs a discrete action space"),
        ("ddpg", "param", "Chain-v0", "ddpg needs a continuous action space"),
        ("ddpg", "eps-greedy", "HalfCheetah-v5", "eps-greedy works on discrete actions"),
        ("dqn", "ou", "Chain-v0", "ou works on continuous actions"),
    ],
)
def test_combinations_that_cannot_work_are_refused(agent: str, explorer: str, env: str, reason: str) -> None:
    with pytest.raises(UsageError, match=reason):
        resolve_config(agent, explorer, env, {}, 0)


def test_actor_backward_adds_nothing_to_the_critic_gradients() -> None:
    import copy

    _, env, agent, _ = build(env="InvertedPendulum-v5")
    obs, _ = env.reset(seed=0)
    rng = np.random.default_rng(0)
    for _ in range(200):
        agent.observe(obs + rng.normal(size=obs.shape), agent.random_action(rng), 0.5, obs, False, False)
    batch = agent.replay.sample(128)
    twin = copy.deepcopy(agent)
    agent.update(batch)
    # The critic's gradients after the full update must be those of the critic loss alone.
    o, o2 = twin.normalizer(batch.obs), twin.normalizer(batch.next_obs)
    with torch.no_grad():
        target = batch.rewards + 0.99 * (1 - batch.dones) * twin.target_critic(o2, twin.target_actor(o2))
    ((twin.critic(o, batch.actions) - target) ** 2).mean().backward()
    for mine, reference in zip(agent.critic.parameters(), twin.critic.parameters(), strict=True):
        torch.testing.assert_close(mine.grad, reference.grad)
