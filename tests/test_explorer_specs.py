"""Explorer specs: each explorer's config checks itself (a bad ``--set`` is one line and exit
code 2), and ``build_explorer`` gives the training loop a vector explorer that draws exactly
what the single-env explorer draws with one env, and what one explorer per env draws with K."""

from __future__ import annotations

import itertools
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from pnoise_cli.cli.app import app
from pnoise_cli.config.run_config import RunConfig
from pnoise_cli.errors import UsageError
from pnoise_cli.explorers.param_noise import VectorParamNoise
from pnoise_cli.explorers.vector import PerEnvExplorers, VectorExplorer
from pnoise_cli.explorers.warmup import VectorRandomWarmup
from pnoise_cli.registry import (
    AGENTS,
    ENVS,
    EXPLORERS,
    FAMILIES,
    Seeds,
    build_agent,
    build_explorer,
    build_single_explorer,
    combination_problem,
    make_env,
    parameter_noise_explorers,
    register_explorer,
    resolve_config,
)

#: One env per family (Atari: a game without FIRE; Fetch: the light task).
FAMILY_ENVS = {"chain": "Chain-v0", "dense": "InvertedPendulum-v5", "sparse": "SparseMountainCar-v0"}
FAMILY_ENVS |= {"atari": "Pong", "fetch": "FetchReach-v4"}


def test_every_family_has_an_env_here() -> None:
    assert set(FAMILY_ENVS) == set(FAMILIES)
    assert all(ENVS[env_id].family == family for family, env_id in FAMILY_ENVS.items())


def valid_cells() -> list[tuple[str, str, str]]:
    return [
        (agent, explorer, env_id)
        for agent, explorer, env_id in itertools.product(AGENTS, EXPLORERS, FAMILY_ENVS.values())
        if combination_problem(agent, explorer, env_id) is None
    ]


def test_defaults_pass_their_own_checks() -> None:
    for agent, explorer, env_id in valid_cells():
        config = resolve_config(agent, explorer, env_id, {}, 0)  # finish_config calls every check()
        assert isinstance(config.explorer, EXPLORERS[explorer].config_type)


def test_only_parameter_noise_perturbs_the_policy() -> None:
    assert parameter_noise_explorers() == {"param", "param-eps"}


def test_a_name_is_registered_once() -> None:
    with pytest.raises(ValueError, match="registered already"):
        register_explorer(EXPLORERS["param"])


@pytest.mark.parametrize(
    ("explorer", "setting", "message"),
    [
        (
            "boltzmann",
            "temperature=0",
            "--set explorer.temperature=0.0 is out of range: the Boltzmann temperature must be > 0",
        ),
        (
            "eps-greedy",
            "anneal_unit=weeks",
            "--set explorer.anneal_unit='weeks' is out of range: use one of episodes, steps",
        ),
        (
            "param",
            "sigma_init=-1",
            "--set explorer.sigma_init=-1.0 is out of range: the initial perturbation scale must be > 0",
        ),
        (
            "param",
            "alpha=0.99",  # eq. 4.7 turned around: sigma would move away from delta
            "--set explorer.alpha=0.99 is out of range: the adaptation factor alpha (eq. 4.7) must be "
            ">= 1 (1: sigma stays fixed)",
        ),
        (
            "param-eps",
            "explorer.eps=1.5",
            "--set explorer.eps=1.5 is out of range: eps is a probability, in [0, 1]",
        ),
    ],
)
def test_a_bad_explorer_setting_is_one_line_and_exit_2(
    tmp_path: Any, explorer: str, setting: str, message: str
) -> None:
    """Before: ``--explore boltzmann --set temperature=0`` ended in a ValueError traceback, exit 1."""
    db = tmp_path / "pnoise.db"
    result = CliRunner().invoke(app, ["train", "--explore", explorer, "--set", setting, "--db", str(db)])
    assert result.exit_code == 2, result.output
    assert result.output.strip().splitlines() == [f"error: {message}"]
    assert not db.exists()  # nothing was created


@pytest.mark.parametrize(
    ("agent", "setting"),
    [
        ("dqn", {"gamma": 2}),
        ("bootstrapped-dqn", {"heads": 0}),
        ("ddpg", {"tau": 0}),
        ("her", {"replay_k": -1}),
    ],
)
def test_agent_checks_name_the_setting(agent: str, setting: dict[str, Any]) -> None:
    if agent.startswith("her"):
        env = "FetchReach-v4"
    else:
        env = "Chain-v0" if "dqn" in agent else "InvertedPendulum-v5"
    explorer = "none"
    (key,) = setting
    with pytest.raises(UsageError, match=rf"^--set agent\.{key}=\S+ is out of range"):
        resolve_config(agent, explorer, env, {}, 0, setting)


# -- the same draws ------------------------------------------------------------------------------


def batch_of(obs: Any, k: int) -> Any:
    if isinstance(obs, dict):
        return {key: np.stack([value] * k) for key, value in obs.items()}
    return np.stack([obs] * k)


def drive(config: RunConfig, make: Callable[[Any, Seeds], Any], steps: int, k: int) -> dict[str, Any]:
    """Act ``steps`` steps in the run's env with the explorer ``make(agent, seeds)`` builds (a
    single-env explorer when ``k`` is 0, else a vector explorer of ``k`` envs fed ``k`` copies of
    the one env's observation), learning as the loop does; return what it chose and reported."""
    torch.manual_seed(0)
    seeds = Seeds.from_seed(config.seed)
    env = make_env(config)
    agent = build_agent(config, env, seeds)
    explorer = make(agent, seeds)
    obs, _ = env.reset(seed=seeds.env)
    actions, states, episode = [], [], 0

    def start(index: int) -> None:
        agent.on_episode_start()
        if k == 0:
            explorer.on_episode_start(index)
        else:
            for j in range(k):
                explorer.on_env_episode_start(j, index * k + j)

    start(0)
    for step in range(1, steps + 1):
        action = explorer.select_action(obs) if k == 0 else explorer.select_actions(batch_of(obs, k))
        actions.append(np.asarray(action).tolist())
        first = action if k == 0 else action[0]
        next_obs, reward, terminated, truncated, _ = env.step(agent.env_action(first))
        agent.observe(obs, first, float(reward), next_obs, terminated, truncated)
        agent.learn(step, episode)
        explorer.after_step(step)
        obs = next_obs
        if terminated or truncated:
            episode += 1
            obs, _ = env.reset()
            states.append(explorer.state())
            start(episode)
    env.close()
    return {"actions": actions, "states": states, "after": float(seeds.explorer.random())}


SINGLE_ENV_CELLS = [
    ("dqn", explorer, "Chain-v0", 300)
    for explorer in ("none", "eps-greedy", "boltzmann", "param", "param-eps")
] + [
    ("ddpg", explorer, "InvertedPendulum-v5", 250) for explorer in ("gaussian", "ou", "param", "eps-gaussian")
]


@pytest.mark.parametrize(("agent", "explorer", "env_id", "steps"), SINGLE_ENV_CELLS)
def test_one_env_draws_what_the_single_env_explorer_draws(
    agent: str, explorer: str, env_id: str, steps: int
) -> None:
    overrides = {"n": 5} if env_id == "Chain-v0" else {}
    config = resolve_config(agent, explorer, env_id, overrides, 3, {"batch_size": 16})
    single = drive(config, lambda a, s: build_single_explorer(config, a, s), steps, 0)
    vector = drive(config, lambda a, s: build_explorer(config, a, s, 1), steps, 1)
    assert vector["actions"] == [[a] for a in single["actions"]]  # shape (1,) or (1, act_dim)
    assert vector["states"] == single["states"] and vector["after"] == single["after"]
    if EXPLORERS[explorer].perturbs_policy:
        assert any(s.get("distance") is not None for s in single["states"])  # sigma was adapted


def old_vector_explorer(config: RunConfig, agent: Any, seeds: Seeds, k: int) -> VectorExplorer:
    """What the vector loop built before explorers had specs (training/vector_loop.py)."""
    if config.explorer_name in ("param", "param-eps"):
        return VectorParamNoise(agent, seeds.explorer, config.explorer, seeds.noise, k)
    return PerEnvExplorers([build_single_explorer(config, agent, seeds) for _ in range(k)])


@pytest.mark.parametrize("explorer", ["eps-greedy", "boltzmann", "param", "param-eps"])
def test_k_envs_draw_what_one_explorer_per_env_drew(explorer: str) -> None:
    config = resolve_config("dqn", explorer, "Chain-v0", {"n": 5}, 1, {"batch_size": 16})
    built = drive(config, lambda a, s: build_explorer(config, a, s, 3), 200, 3)
    old = drive(config, lambda a, s: old_vector_explorer(config, a, s, 3), 200, 3)
    assert built == old


def test_vector_explorer_kinds() -> None:
    config = resolve_config("her", "param", "FetchReach-v4", {}, 0)
    env = make_env(config)
    seeds = Seeds.from_seed(0)
    agent = build_agent(config, env, seeds)
    assert isinstance(build_explorer(config, agent, seeds, 4), VectorParamNoise)
    noise = resolve_config("her", "eps-gaussian", "FetchReach-v4", {}, 0)
    per_env = build_explorer(noise, agent, seeds, 4)
    assert isinstance(per_env, PerEnvExplorers) and per_env.num_envs == 4
    env.close()


@pytest.mark.parametrize(("explorer", "k"), [("param-eps", 1), ("eps-greedy", 1), ("eps-greedy", 3)])
def test_random_warmup_wraps_the_vector_explorer(explorer: str, k: int) -> None:
    """Atari agents act uniformly at random until learning starts (thesis 5.2.2): the wrapper
    draws one action per env, in env order, from the run's explorer stream, then hands over."""
    config = resolve_config("dqn", explorer, "Pong", {}, 0, {"buffer_size": 64, "learning_starts_steps": 6})
    obs = np.zeros((4, 84, 84), np.uint8)
    torch.manual_seed(0)
    seeds = Seeds.from_seed(0)
    env = make_env(config)
    agent = build_agent(config, env, seeds)
    env.close()
    wrapped = build_explorer(config, agent, seeds, k)
    assert isinstance(wrapped, VectorRandomWarmup)
    expected_stream = Seeds.from_seed(0).explorer
    for step in range(12):
        warming_up = agent.warming_up
        actions = wrapped.select_actions(np.stack([obs] * k)).tolist()
        if warming_up:
            assert actions == [agent.random_action(expected_stream) for _ in range(k)]
        for _ in range(k):
            agent.observe(obs, int(actions[0]), 0.0, obs, False, False)
        assert agent.warming_up == (step + 1 < -(-6 // k))

    seeds = Seeds.from_seed(0)
    env = make_env(config)
    agent = build_agent(config, env, seeds)
    env.close()
    assert isinstance(build_explorer(config, agent, seeds, k), VectorRandomWarmup)
    assert not isinstance(build_single_explorer(config, agent, seeds), VectorRandomWarmup)
