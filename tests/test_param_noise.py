"""Adaptive parameter noise, checked directly against thesis ch. 4 and the bugs other
implementations are known for (perturbing LayerNorm parameters; one object as measuring and acting
copy, so the behaviour is re-perturbed mid-episode; KL of probabilities instead of
log-probabilities, or in the wrong direction; a "deterministic" evaluation that still acts with
the perturbed network; adapting every step instead of every 50; stored actions overwritten by
unperturbed ones): what is perturbed, when sigma adapts and which way, the distance formula and
its direction, separate measuring copy, consistent behaviour within an episode."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from torch import nn

from pnoise_cli.agents.dqn import kl_of_softmax
from pnoise_cli.explorers.param_noise import AdaptiveParamNoise, kl_threshold_from_eps, perturbable_mask
from pnoise_cli.registry import Seeds, build_agent, build_single_explorer, make_env
from tests.conftest import chain_config


def build(n: int = 10, seed: int = 0, **overrides: object):
    config = chain_config("param", n=n, seed=seed, **overrides)
    seeds = Seeds.from_seed(seed)
    env = make_env(config)
    agent = build_agent(config, env, seeds)
    explorer = build_single_explorer(config, agent, seeds)
    assert isinstance(explorer, AdaptiveParamNoise)
    return env, agent, explorer


def fill_replay(agent, env, transitions: int = 64) -> None:
    rng = np.random.default_rng(0)
    obs, _ = env.reset(seed=0)
    for _ in range(transitions):
        action = int(rng.integers(2))
        next_obs, reward, terminated, truncated, _ = env.step(action)
        agent.observe(obs, action, reward, next_obs, terminated, truncated)
        obs = next_obs if not (terminated or truncated) else env.reset()[0]


def test_delta_from_eps_matches_eq_4_11() -> None:
    assert kl_threshold_from_eps(0.1, 2) == pytest.approx(0.0513, abs=1e-4)
    assert kl_threshold_from_eps(0.1, 18) == pytest.approx(0.0992, abs=1e-4)
    _, _, explorer = build()
    assert explorer.delta == pytest.approx(-math.log(1 - 0.1 + 0.1 / 2))


def test_the_state_stored_per_episode_names_delta() -> None:
    """The report's noise figure and the recordings draw delta beside the distance from it."""
    _, _, explorer = build()
    assert explorer.state()["delta"] == pytest.approx(kl_threshold_from_eps(0.1, 2))


def test_delta_given_directly_wins() -> None:
    _, _, explorer = build(**{"explorer.delta": 0.2})
    assert explorer.delta == 0.2


def test_kl_distance_formula_and_direction() -> None:
    q = torch.tensor([[1.0, 0.0]])
    q_perturbed = torch.tensor([[0.0, 2.0]])
    p = torch.softmax(q, -1)[0]
    p_tilde = torch.softmax(q_perturbed, -1)[0]
    by_hand = float((p * (p / p_tilde).log()).sum())  # eq. 4.9: KL(pi || pi~)
    reverse = float((p_tilde * (p_tilde / p).log()).sum())
    assert float(kl_of_softmax(q, q_perturbed)) == pytest.approx(by_hand, rel=1e-6)
    assert by_hand != pytest.approx(reverse, rel=1e-3)  # the example tells the directions apart


def test_kl_is_invariant_to_a_constant_offset() -> None:
    # Thesis 4.3.1: shifting every Q-value by c leaves the greedy policy, and the distance, unchanged.
    q = torch.randn(16, 4)
    assert float(kl_of_softmax(q, q + 3.7)) == pytest.approx(0.0, abs=1e-6)


def test_only_linear_weights_and_biases_are_perturbed() -> None:
    _, agent, explorer = build()
    explorer.sigma = 0.5
    explorer.perturb(explorer.perturbed_policy)
    for (name, original), perturbed, is_perturbed in zip(
        agent.policy.named_parameters(), explorer.perturbed_policy.parameters(), explorer.mask, strict=True
    ):
        owner = dict(agent.policy.named_modules())[name.rsplit(".", 1)[0]]
        assert is_perturbed == isinstance(owner, nn.Linear), name
        if isinstance(owner, nn.LayerNorm):
            assert torch.equal(original, perturbed), f"layer norm {name} must be copied, not perturbed"
        else:
            assert not torch.equal(original, perturbed), f"{name} should be perturbed"
    assert sum(explorer.mask) == 6  # 3 linear layers x (weight, bias); the 2 layer norms are not


def test_perturbation_scale_is_sigma() -> None:
    _, agent, explorer = build()
    explorer.sigma = 0.3
    explorer.perturb(explorer.perturbed_policy)
    diffs = torch.cat(
        [
            (p_tilde - p).detach().flatten()
            for p, p_tilde, m in zip(
                agent.policy.parameters(), explorer.perturbed_policy.parameters(), explorer.mask, strict=True
            )
            if m
        ]
    )
    assert float(diffs.std()) == pytest.approx(0.3, rel=0.15)
    assert float(diffs.mean()) == pytest.approx(0.0, abs=0.05)


def test_layer_norm_excluded_by_type_not_by_name() -> None:
    net = nn.Sequential(nn.Linear(3, 4), nn.LayerNorm(4), nn.ReLU(), nn.Linear(4, 2))
    assert perturbable_mask(net) == [True, True, False, False, True, True]


def test_acting_and_measuring_copies_are_separate_objects() -> None:
    _, agent, explorer = build()
    assert explorer.perturbed_policy is not explorer.measuring_policy
    assert explorer.perturbed_policy is not agent.policy
    shared = {id(p) for p in explorer.perturbed_policy.parameters()} & {
        id(p) for p in explorer.measuring_policy.parameters()
    }
    assert not shared


def test_measuring_never_changes_the_behaviour_policy_mid_episode() -> None:
    env, agent, explorer = build()
    fill_replay(agent, env)
    explorer.on_episode_start(0)
    before = [p.clone() for p in explorer.perturbed_policy.parameters()]
    for step in range(1, 201):  # four adaptations happen in here
        explorer.after_step(step)
    assert explorer.last_distance is not None
    for old, new in zip(before, explorer.perturbed_policy.parameters(), strict=True):
        assert torch.equal(old, new)


def test_perturbed_once_per_episode_so_actions_are_consistent() -> None:
    env, _agent, explorer = build()
    explorer.sigma = 1.0
    explorer.on_episode_start(0)
    obs, _ = env.reset(seed=0)
    first = [explorer.select_action(obs) for _ in range(20)]
    assert len(set(first)) == 1  # same state, same action, throughout the episode
    weights = [p.clone() for p in explorer.perturbed_policy.parameters()]
    explorer.on_episode_start(1)
    assert any(
        not torch.equal(a, b) for a, b in zip(weights, explorer.perturbed_policy.parameters(), strict=True)
    )


def test_sigma_adapts_every_50_steps_only() -> None:
    env, agent, explorer = build()
    fill_replay(agent, env)
    sigma0 = explorer.sigma
    for step in range(1, 50):
        explorer.after_step(step)
    assert explorer.sigma == sigma0 and explorer.last_distance is None
    explorer.after_step(50)
    assert explorer.sigma != sigma0 and explorer.last_distance is not None
    sigma1 = explorer.sigma
    for step in range(51, 100):
        explorer.after_step(step)
    assert explorer.sigma == sigma1
    explorer.after_step(100)
    assert explorer.sigma != sigma1


@pytest.mark.parametrize(("delta", "direction"), [(1e3, "up"), (1e-12, "down")])
def test_sigma_direction(delta: float, direction: str) -> None:
    # eq. 4.7: d <= delta grows sigma by alpha, d > delta shrinks it by alpha.
    env, agent, explorer = build(**{"explorer.delta": delta})
    fill_replay(agent, env)
    sigma0 = explorer.sigma
    explorer.after_step(50)
    expected = sigma0 * 1.01 if direction == "up" else sigma0 / 1.01
    assert explorer.sigma == pytest.approx(expected, rel=1e-12)


def test_alpha_one_keeps_sigma_fixed_while_the_distance_is_still_measured() -> None:
    """The non-adaptive ablation: alpha = 1 is accepted and leaves sigma where it started."""
    env, agent, explorer = build(**{"explorer.alpha": 1.0})
    fill_replay(agent, env)
    sigma0 = explorer.sigma
    for step in range(1, 201):
        explorer.after_step(step)
    assert explorer.sigma == sigma0 and explorer.last_distance is not None


def test_no_adaptation_before_the_replay_holds_a_batch() -> None:
    _, _, explorer = build()
    sigma0 = explorer.sigma
    explorer.after_step(50)
    assert explorer.sigma == sigma0


def test_measured_distance_is_the_kl_of_the_measuring_copy() -> None:
    env, agent, explorer = build()
    fill_replay(agent, env)
    explorer.sigma = 0.2
    states = agent.replay.sample_states(32)
    explorer.perturb(explorer.measuring_policy)
    with torch.no_grad():
        expected = float(kl_of_softmax(agent.q_net(states), explorer.measuring_policy(states)))
    assert agent.policy_distance(explorer.measuring_policy, states) == pytest.approx(expected)


def test_distance_grows_with_sigma() -> None:
    env, agent, explorer = build()
    fill_replay(agent, env)
    states = agent.replay.sample_states(64)
    distances = []
    for sigma in (0.01, 0.1, 1.0):
        explorer.sigma = sigma
        explorer.perturb(explorer.measuring_policy)
        distances.append(agent.policy_distance(explorer.measuring_policy, states))
    assert distances[0] < distances[1] < distances[2]


def test_param_eps_keeps_a_small_eps_greedy() -> None:
    config = chain_config("param-eps")
    assert config.explorer.eps == 0.01
    seeds = Seeds.from_seed(0)
    env = make_env(config)
    agent = build_agent(config, env, seeds)
    explorer = build_single_explorer(config, agent, seeds)
    explorer.config.eps = 1.0  # all random: both actions must appear
    explorer.on_episode_start(0)
    obs, _ = env.reset(seed=0)
    assert {explorer.select_action(obs) for _ in range(50)} == {0, 1}


# -- calibrate: the first measurement searches sigma so the distance starts at delta ------------
def test_calibration_finds_the_sigma_whose_distance_is_delta() -> None:
    """On the chain sigma_init = 0.01 gives a KL of ~1e-6 against delta = 0.0513 (eq. 4.11), which
    eq. 4.7 alone needs thousands of steps to close; the search closes it at the first measurement."""
    env, agent, explorer = build(**{"explorer.calibrate": True})
    fill_replay(agent, env)
    start = explorer.sigma
    explorer.after_step(50)
    assert explorer.calibrated
    assert explorer.sigma > 4 * start  # far beyond one step of eq. 4.7 (x1.01)
    states = agent.replay.sample_states(32)
    distances = [explorer.measure(states) for _ in range(20)]
    # A fresh perturbation per measurement: the distance is noisy, its median sits near delta.
    assert explorer.delta / 2 < float(np.median(distances)) < 2 * explorer.delta


def test_calibration_happens_once_then_eq_4_7_goes_on() -> None:
    env, agent, explorer = build(**{"explorer.calibrate": True})
    fill_replay(agent, env)
    explorer.after_step(50)
    found = explorer.sigma
    explorer.after_step(100)
    one_step = (pytest.approx(found * 1.01, rel=1e-12), pytest.approx(found / 1.01, rel=1e-12))
    assert explorer.sigma in one_step


def test_without_calibration_the_first_measurement_is_one_step_of_eq_4_7() -> None:
    env, agent, explorer = build()
    assert explorer.calibrated  # nothing to search for
    fill_replay(agent, env)
    sigma0 = explorer.sigma
    explorer.after_step(50)
    one_step = (pytest.approx(sigma0 * 1.01, rel=1e-12), pytest.approx(sigma0 / 1.01, rel=1e-12))
    assert explorer.sigma in one_step


def test_calibration_waits_for_states_and_survives_a_checkpoint() -> None:
    env, agent, explorer = build(**{"explorer.calibrate": True})
    explorer.after_step(50)  # an empty replay: nothing measured, nothing searched yet
    assert not explorer.calibrated and explorer.sigma == explorer.config.sigma_init
    assert explorer.state_dict()["calibrated"] is False
    fill_replay(agent, env)
    explorer.after_step(100)
    state = explorer.state_dict()
    _, _, fresh = build(**{"explorer.calibrate": True})
    fresh.load_state_dict(state)
    assert fresh.calibrated and fresh.sigma == explorer.sigma


def test_calibrate_off_keeps_the_config_hash_of_runs_stored_before_it_existed() -> None:
    from pnoise_cli.registry import config_from_dict

    config = chain_config("param")
    stored = config.to_dict()
    del stored["explorer"]["calibrate"]  # a run stored before the setting was added
    assert config_from_dict(stored).config_hash() == config.config_hash()
    assert chain_config("param", **{"explorer.calibrate": True}).config_hash() != config.config_hash()
