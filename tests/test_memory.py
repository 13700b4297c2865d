"""The memory estimate of pnoise_cli/config/memory.py against what the agents really allocate,
and the refusal of a run that does not fit (issue 14.6)."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest

from envs.atari import THESIS_GAMES
from pnoise_cli.config.memory import FAMILY_SHAPES, available_memory, check_memory, estimate, format_bytes
from pnoise_cli.errors import UsageError
from pnoise_cli.registry import ENVS, EXPLORERS, Seeds, build_agent, make_env, resolve_config
from pnoise_cli.registry.envs.chain import MAX_LENGTH


def replay_bytes(replay: object) -> int:
    return sum(value.nbytes for value in vars(replay).values() if isinstance(value, np.ndarray))


def built(agent: str, explorer: str, env: str, kwargs: dict, overrides: dict) -> tuple:
    config = resolve_config(agent, explorer, env, kwargs, 0, overrides)
    environment = make_env(config)
    try:
        built_agent = build_agent(config, environment, Seeds.from_seed(0))
    finally:
        environment.close()
    run = estimate(config, ENVS[env].family, perturbs_policy=EXPLORERS[explorer].perturbs_policy)
    return built_agent, run


@pytest.mark.parametrize(
    ("agent", "env", "kwargs", "overrides"),
    [
        ("dqn", "Chain-v0", {"n": 100}, {"buffer_size": 5000}),
        ("bootstrapped-dqn", "Chain-v0", {"n": 30}, {"buffer_size": 3000, "heads": 7}),
        ("ddpg", "HalfCheetah-v5", {}, {"buffer_size": 4000}),
    ],
)
def test_the_replay_estimate_is_what_the_agent_allocates(
    agent: str, env: str, kwargs: dict, overrides: dict
) -> None:
    built_agent, run = built(agent, "none", env, kwargs, overrides)
    assert run.parts["replay"] == replay_bytes(built_agent.replay)


def test_the_goal_replay_is_counted_with_the_flat_buffer_built_before_it() -> None:
    built_agent, run = built("her", "param", "FetchPush-v4", {}, {"buffer_size": 5000})
    flat = 5000 * (2 * 28 + 4 + 2) * 4  # DDPG's ReplayBuffer over obs || goal (25 + 3), allocated first
    assert run.parts["replay"] == replay_bytes(built_agent.replay) + flat


def test_the_atari_frame_replay_is_7_07_gb_at_a_million_slots() -> None:
    """docs/results/atari.md: nbytes of the default frame replay = 7 073 000 000."""
    config = resolve_config("dqn", "none", "Pong", {}, 0)
    assert estimate(config, "atari", perturbs_policy=False).parts["replay"] == 7_073_000_000
    built_agent, run = built("dqn", "none", "Pong", {}, {"buffer_size": 1000, "learning_starts_steps": 10})
    assert run.parts["replay"] == built_agent.replay.nbytes


@pytest.mark.parametrize(
    ("agent", "env", "kwargs", "overrides"),
    [
        ("dqn", "Chain-v0", {"n": 50}, {"hidden_sizes": [64, 32]}),
        ("bootstrapped-dqn", "Chain-v0", {"n": 20}, {"heads": 5, "shared_layers": 1}),
    ],
)
def test_the_network_estimate_counts_every_parameter(
    agent: str, env: str, kwargs: dict, overrides: dict
) -> None:
    """Five copies of each parameter (weights, target, gradient, Adam's two moments) when the
    explorer keeps none."""
    built_agent, run = built(agent, "none", env, kwargs, overrides)
    params = sum(p.numel() for p in built_agent.q_net.parameters())
    assert run.parts["networks"] == params * 4 * 5


def test_the_atari_network_estimate_bounds_the_nature_cnn() -> None:
    """18 actions (the most of any game) are counted; Pong has 6: a little more than built."""
    built_agent, run = built("dqn", "none", "Pong", {}, {"buffer_size": 1000, "learning_starts_steps": 10})
    params = sum(p.numel() for p in built_agent.q_net.parameters())
    assert params * 4 * 5 <= run.parts["networks"] <= params * 4 * 5 * 1.01


def test_ddpg_networks_and_parameter_noise_copies() -> None:
    built_agent, run = built("ddpg", "param", "HalfCheetah-v5", {}, {"buffer_size": 1000})
    actor = sum(p.numel() for p in built_agent.actor.parameters())
    critic = sum(p.numel() for p in built_agent.critic.parameters())
    # Parameter noise keeps a perturbed and a measuring copy of the policy (the actor).
    assert run.parts["networks"] == (actor * (5 + 2) + critic * 5) * 4


def test_every_listed_env_fits_its_family_bounds() -> None:
    """FAMILY_SHAPES must bound every env of its family, or the estimate would be low."""
    for env_id, entry in ENVS.items():
        if entry.family in ("chain", "atari"):
            continue
        agent = {"fetch": "her", "dense": "ddpg", "sparse": "ddpg"}[entry.family]
        config = resolve_config(agent, "none" if agent == "ddpg" else "param", env_id, {}, 0)
        env = make_env(config)
        try:
            shape = FAMILY_SHAPES[entry.family]
            space = env.observation_space
            if isinstance(space, gym.spaces.Dict):
                assert space["observation"].shape[0] <= shape.obs, env_id
                assert space["desired_goal"].shape[0] <= shape.goal, env_id
            else:
                assert math.prod(space.shape) <= shape.obs, env_id
            assert math.prod(env.action_space.shape) <= shape.action, env_id
        finally:
            env.close()
    assert max(n_actions for _, n_actions in THESIS_GAMES.values()) <= FAMILY_SHAPES["atari"].n_actions
    config = resolve_config("dqn", "none", "Pong", {}, 0, {"buffer_size": 1000, "learning_starts_steps": 10})
    env = make_env(config)
    try:
        assert math.prod(env.observation_space.shape) == FAMILY_SHAPES["atari"].obs
    finally:
        env.close()


def test_a_run_over_the_available_memory_is_refused_in_one_line() -> None:
    config = resolve_config("dqn", "param", "Chain-v0", {"n": MAX_LENGTH}, 0)
    run = check_memory(config, "chain", perturbs_policy=True, available=10**12)
    assert 800_000_000 < run.total < 900_000_000  # the replay: 100 000 rows x 8 kB
    with pytest.raises(UsageError) as refused:
        check_memory(config, "chain", perturbs_policy=True, available=500_000_000)
    message = str(refused.value)
    assert "\n" not in message
    assert message.startswith(
        f"this run needs about {format_bytes(run.total)} of memory but 500 MB is available here"
    )
    assert (
        "most of it is the replay memory (802 MB), sized by agent.buffer_size=100000 (and the chain's n)"
        in message
    )


@pytest.mark.parametrize(
    ("overrides", "named"),
    [
        ({"hidden_sizes": [100_000, 100_000, 100_000]}, "the networks"),
        ({"buffer_size": 10**11}, "the replay memory"),
        ({"batch_size": 10**9, "buffer_size": 10**9}, "the mini-batch"),
    ],
)
def test_size_settings_too_large_for_any_machine_are_refused(overrides: dict, named: str) -> None:
    with pytest.raises(UsageError, match=f"most of it is {named}"):
        resolve_config("dqn", "param", "Chain-v0", {"n": 10}, 0, overrides)


def test_many_envs_are_counted() -> None:
    with pytest.raises(UsageError, match=r"most of it is the envs .*sized by agent.num_envs"):
        resolve_config("her", "param", "FetchReach-v4", {}, 0, {"num_envs": 10**6})


def test_this_machine_says_how_much_memory_it_has() -> None:
    available = available_memory()
    assert available is not None and 0 < available < 10**15
