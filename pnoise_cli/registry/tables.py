"""The registry: agents, explorers and environments, which combinations work, and how to build
a run from its config. Every refusal says why and what would work instead."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cache
from typing import Any

import gymnasium as gym
import numpy as np
import torch

import envs  # noqa: F401  (registers the pnoise gymnasium ids)
from envs.atari import THESIS_GAMES, ale_game_of, fire_action, register_atari
from envs.chain import MIN_LENGTH, optimal_return
from envs.fetch import FETCH_TASKS, PICK_AND_PLACE
from envs.fetch import gym_id as fetch_gym_id
from pnoise_cli.agents.atari import DEVICES, AtariDQNAgent, PolicyHeadDQNAgent, resolve_device
from pnoise_cli.agents.base import Agent
from pnoise_cli.agents.bootstrapped_dqn import BootstrappedDQNAgent
from pnoise_cli.agents.ddpg import DDPGAgent
from pnoise_cli.agents.dqn import DQNAgent
from pnoise_cli.agents.her import GoalDDPGAgent
from pnoise_cli.config.run_config import (
    GOAL_REPLAY_STRATEGIES,
    VECTOR_ENV_MODES,
    AtariDQNConfig,
    BoltzmannConfig,
    DDPGConfig,
    DQNConfig,
    EnvConfig,
    EpsGaussianConfig,
    EpsGreedyConfig,
    GaussianConfig,
    GoalDDPGConfig,
    HERConfig,
    NoExplorerConfig,
    OrnsteinUhlenbeckConfig,
    ParamNoiseConfig,
    ProtocolConfig,
    RunConfig,
    apply_overrides,
)
from pnoise_cli.errors import UsageError
from pnoise_cli.evaluation.solve import GoalReachedRule, OptimalReturnRule, ReturnThresholdRule, SolveRule
from pnoise_cli.evaluation.success import FinalSuccessRule
from pnoise_cli.explorers.action_noise import (
    Boltzmann,
    EpsGreedy,
    GaussianActionNoise,
    NoExplorer,
    OrnsteinUhlenbeckNoise,
)
from pnoise_cli.explorers.base import Explorer
from pnoise_cli.explorers.eps_gaussian import EpsGaussianNoise
from pnoise_cli.explorers.param_noise import AdaptiveParamNoise
from pnoise_cli.explorers.warmup import RandomWarmup


@dataclass(frozen=True)
class KwargSpec:
    """One env keyword argument: its type, default and smallest allowed value."""

    type: type
    default: Any
    minimum: float | None = None
    help: str = ""
    maximum: float | None = None


@dataclass(frozen=True)
class EnvSpec:
    id: str
    family: str  # chain | dense | sparse | fetch | atari
    action_kind: str  # discrete | continuous
    summary: str
    kwargs: dict[str, KwargSpec] = field(default_factory=dict)
    renders: bool = True  # can render RGB frames for --record-frames
    solve_rule: Callable[[dict[str, Any], ProtocolConfig], SolveRule] | None = None
    gym_id: str | None = None  # the gymnasium id make_env builds, where it is not ``id`` (Atari)
    # A problem with a combination of resolved kwargs (one line), or None: checked at resolution.
    kwargs_problem: Callable[[dict[str, Any]], str | None] | None = None


@dataclass(frozen=True)
class AgentSpec:
    name: str
    summary: str
    action_kind: str
    config_type: type
    factory: Callable[..., Agent]
    #: env family -> (config type, factory) used instead on that family (Atari: the CNN agent)
    family_variants: dict[str, tuple[type, Callable[..., Agent]]] = field(default_factory=dict)
    #: the only env families the agent runs on; empty: every family of its action kind
    families: tuple[str, ...] = ()


@dataclass(frozen=True)
class ExplorerSpec:
    name: str
    summary: str
    action_kinds: tuple[str, ...]
    config_type: type
    #: agent name -> why this explorer does not combine with it
    refuses: dict[str, str] = field(default_factory=dict)


def chain_solve_rule(kwargs: dict[str, Any], protocol: ProtocolConfig) -> SolveRule:
    return OptimalReturnRule(optimal_return(int(kwargs["n"])), protocol.solve_window)


def goal_reached_rule(kwargs: dict[str, Any], protocol: ProtocolConfig) -> SolveRule:
    return GoalReachedRule()


def threshold_rule(env_id: str) -> Callable[[dict[str, Any], ProtocolConfig], SolveRule] | None:
    """gymnasium's reward threshold for ``env_id``, where it defines one."""
    threshold = gym.spec(env_id).reward_threshold
    if threshold is None:
        return None
    return lambda kwargs, protocol: ReturnThresholdRule(float(threshold))


DENSE_ENVS = {
    "HalfCheetah-v5": "6-DoF planar cheetah, run forward",
    "Hopper-v5": "3-DoF one-legged hopper",
    "InvertedDoublePendulum-v5": "cart with a double pendulum to balance",
    "InvertedPendulum-v5": "cart with a pendulum to balance",
    "Reacher-v5": "2-DoF arm reaching a target",
    "Swimmer-v5": "3-link swimmer in a viscous fluid",
    "Walker2d-v5": "6-DoF planar biped",
}
SPARSE_ENVS = {
    "SparseMountainCar-v0": "mountain car, reward 1 only at the goal (rllab/VIME), T = 500",
    "SparseCartpoleSwingup-v0": "cart-pole swing-up, reward 1 while cos(angle) > 0.8, T = 500",
    "SparseDoublePendulum-v0": "double pendulum, base joint actuated, reward 1 near upright, T = 500",
    "SparseHalfCheetah-v0": "half-cheetah, reward 1 once the torso is beyond x = 5 m, T = 500",
    "SparseSwimmerGather-v0": "swimmer gathering apples (+1) and avoiding bombs (-1), T = 500",
}


#: Atari env kwargs; the rest of the DQN preprocessing (thesis 5.2.1) is fixed.
ATARI_KWARGS = {
    "sticky": KwargSpec(
        float, 0.0, 0.0, "sticky-action probability (ALE repeat_action_probability; Machado: 0.25)", 1.0
    ),
    "fire": KwargSpec(
        int, 0, 0, "1: press FIRE at the start of every life (baselines' FireResetEnv; Breakout)", 1
    ),
}


def atari_kwargs_problem(rom: str) -> Callable[[dict[str, Any]], str | None]:
    def problem(kwargs: dict[str, Any]) -> str | None:
        if kwargs.get("fire") and fire_action(rom) is None:
            return f"fire=1 needs a FIRE action, and {rom} has none in its minimal action set"
        return None

    return problem


def atari_spec(env_id: str, game: str, rom: str, summary: str) -> EnvSpec:
    return EnvSpec(
        env_id,
        "atari",
        "discrete",
        summary,
        kwargs=ATARI_KWARGS,
        gym_id=register_atari(game, rom),
        kwargs_problem=atari_kwargs_problem(rom),
    )


@cache
def ale_env_spec(env_id: str) -> EnvSpec | None:
    """The spec of any ale-py game named by its ALE id ('ALE/Asteroids-v5'): the same DQN
    preprocessing and kwargs as the short names (so no sticky actions unless asked), or None."""
    rom = ale_game_of(env_id)
    if rom is None:
        return None
    game = env_id.removeprefix("ALE/").rsplit("-v", 1)[0]
    return atari_spec(env_id, game, rom, f"Atari 2600 {game} by its ALE id, with the DQN preprocessing")


class EnvTable(dict[str, EnvSpec]):
    """The env registry: the listed envs, plus any ale-py game named by its ALE id, whose spec
    is made on first use and not listed."""

    def __missing__(self, env_id: str) -> EnvSpec:
        spec = ale_env_spec(env_id)
        if spec is None:
            raise KeyError(env_id)
        return spec

    def get(self, env_id: str, default: EnvSpec | None = None) -> EnvSpec | None:  # type: ignore[override]
        return dict.get(self, env_id) or ale_env_spec(env_id) or default

    def __contains__(self, env_id: object) -> bool:
        return dict.__contains__(self, env_id) or (
            isinstance(env_id, str) and ale_env_spec(env_id) is not None
        )


ENVS: dict[str, EnvSpec] = {
    "Chain-v0": EnvSpec(
        id="Chain-v0",
        family="chain",
        action_kind="discrete",
        summary="Chain of thesis 5.1: start in s2, 0.001 at s1, 1 at sN, horizon N+9",
        kwargs={"n": KwargSpec(int, 10, MIN_LENGTH, "chain length N")},
        renders=False,
        solve_rule=chain_solve_rule,
    ),
    **{
        env_id: EnvSpec(
            env_id,
            "dense",
            "continuous",
            f"MuJoCo (gymnasium v5): {summary}",
            solve_rule=threshold_rule(env_id),
        )
        for env_id, summary in DENSE_ENVS.items()
    },
    **{
        env_id: EnvSpec(
            env_id, "sparse", "continuous", f"sparse reward: {summary}", solve_rule=goal_reached_rule
        )
        for env_id, summary in SPARSE_ENVS.items()
    },
}
# Atari (thesis 5.2.1): the 21 games by short name; any other ale-py game by its ALE id.
ENVS = EnvTable(ENVS)
ENVS.update(
    {
        game: atari_spec(
            game,
            game,
            rom,
            f"Atari 2600, {n_actions} actions (thesis 5.2.1): 4x84x84 frames, skip 4, <= 30 no-ops",
        )
        for game, (rom, n_actions) in THESIS_GAMES.items()
    }
)

AGENTS: dict[str, AgentSpec] = {
    "dqn": AgentSpec(
        "dqn",
        "DQN with an MLP Q-network and LayerNorm (thesis 2.3.1, 5.1.1); on Atari the Nature CNN (5.2.2)",
        "discrete",
        DQNConfig,
        DQNAgent,
        # On Atari: the Nature CNN with LayerNorm in its FC part (thesis 5.2.2, Table 5.1).
        family_variants={"atari": (AtariDQNConfig, AtariDQNAgent)},
    ),
    "bootstrapped-dqn": AgentSpec(
        "bootstrapped-dqn",
        "Bootstrapped DQN: K heads, Bernoulli masks, one head per episode, majority vote at eval",
        "discrete",
        DQNConfig,
        BootstrappedDQNAgent,
    ),
    "ddpg": AgentSpec(
        "ddpg",
        "DDPG, 2x64 actor and critic with LayerNorm, observation normalization (thesis 5.3.2)",
        "continuous",
        DDPGConfig,
        DDPGAgent,
    ),
    "dqn-policy-head": AgentSpec(
        "dqn-policy-head",
        "Atari DQN with a separate softmax policy head on the conv torso; rollouts use it (thesis 5.2.2)",
        "discrete",
        AtariDQNConfig,
        PolicyHeadDQNAgent,
        families=("atari",),
    ),
}

_ONE_POLICY_ONLY = (
    "parameter noise perturbs one policy network, while Bootstrapped DQN acts with one of K heads "
    "that already explore; use --agent bootstrapped-dqn --explore none, or --agent dqn --explore param"
)

EXPLORERS: dict[str, ExplorerSpec] = {
    "none": ExplorerSpec(
        "none", "no noise: the agent's own behaviour policy", ("discrete", "continuous"), NoExplorerConfig
    ),
    "eps-greedy": ExplorerSpec(
        "eps-greedy", "eps-greedy, eps annealed linearly (eq. 4.1)", ("discrete",), EpsGreedyConfig
    ),
    "boltzmann": ExplorerSpec("boltzmann", "softmax over Q-values (eq. 4.2)", ("discrete",), BoltzmannConfig),
    "gaussian": ExplorerSpec(
        "gaussian", "additive Gaussian action noise (eq. 4.3)", ("continuous",), GaussianConfig
    ),
    "ou": ExplorerSpec(
        "ou",
        "Ornstein-Uhlenbeck correlated action noise, reset each episode",
        ("continuous",),
        OrnsteinUhlenbeckConfig,
    ),
    "param": ExplorerSpec(
        "param",
        "adaptive parameter space noise (thesis ch. 4, Algorithm 5)",
        ("discrete", "continuous"),
        ParamNoiseConfig,
        refuses={"bootstrapped-dqn": _ONE_POLICY_ONLY},
    ),
    "param-eps": ExplorerSpec(
        "param-eps",
        "adaptive parameter noise plus a small eps-greedy (eps = 0.01)",
        ("discrete",),
        ParamNoiseConfig,
        refuses={"bootstrapped-dqn": _ONE_POLICY_ONLY},
    ),
}


def combination_problem(agent: str, explorer: str, env_id: str) -> str | None:
    """Why (agent, explorer, env) cannot work, or None when it can. Names must be known."""
    agent_spec, explorer_spec, env_spec = AGENTS[agent], EXPLORERS[explorer], ENVS[env_id]
    if agent_spec.action_kind != env_spec.action_kind:
        return (
            f"{agent} needs a {agent_spec.action_kind} action space but {env_id} has "
            f"{env_spec.action_kind} actions"
        )
    if env_spec.action_kind not in explorer_spec.action_kinds:
        kinds = " or ".join(explorer_spec.action_kinds)
        return f"{explorer} works on {kinds} actions, {env_id} has {env_spec.action_kind} actions"
    if agent_spec.families and env_spec.family not in agent_spec.families:
        return f"{agent} runs on {' and '.join(agent_spec.families)} envs only; {env_id} is {env_spec.family}"
    if env_spec.family == "atari" and not agent_spec.families and "atari" not in agent_spec.family_variants:
        return f"{agent} has no pixel (CNN) version; on Atari use dqn or dqn-policy-head"
    return explorer_spec.refuses.get(agent)


def _lookup(table: dict[str, Any], name: str, what: str) -> Any:
    if name not in table:
        raise UsageError(f"unknown {what} {name!r}; choose one of: {', '.join(table)}")
    return table[name]


def env_key(env_id: str, kwargs: dict[str, Any]) -> str:
    """Canonical name of an env with its kwargs, e.g. 'Chain-v0(n=20)'."""
    if not kwargs:
        return env_id
    return f"{env_id}({','.join(f'{k}={kwargs[k]}' for k in sorted(kwargs))})"


def resolve_env_kwargs(spec: EnvSpec, given: dict[str, Any]) -> dict[str, Any]:
    """Fill defaults, check names, types and ranges."""
    unknown = sorted(set(given) - set(spec.kwargs))
    if unknown:
        known = ", ".join(spec.kwargs) or "none"
        raise UsageError(f"{spec.id} has no env kwarg {unknown[0]!r}; its kwargs are: {known}")
    resolved: dict[str, Any] = {}
    for name, kwarg in spec.kwargs.items():
        value = given.get(name, kwarg.default)
        if kwarg.type is int and (isinstance(value, bool) or not isinstance(value, int)):
            raise UsageError(f"--env-kwarg {name}: expected an integer, got {value!r}")
        if kwarg.type is float and (isinstance(value, bool) or not isinstance(value, int | float)):
            raise UsageError(f"--env-kwarg {name}: expected a number, got {value!r}")
        if kwarg.minimum is not None and value < kwarg.minimum:
            raise UsageError(
                f"--env-kwarg {name}={value} is out of range: {spec.id} needs {name} >= {kwarg.minimum:g}"
            )
        if kwarg.maximum is not None and value > kwarg.maximum:
            raise UsageError(
                f"--env-kwarg {name}={value} is out of range: {spec.id} needs {name} <= {kwarg.maximum:g}"
            )
        resolved[name] = value
    problem = spec.kwargs_problem(resolved) if spec.kwargs_problem else None
    if problem:
        raise UsageError(f"--env-kwarg: {problem}")
    return resolved


#: The action-noise scale of thesis 5.3.2 that every continuous explorer is matched to.
ACTION_SIGMA = {"dense": 0.2, "sparse": 0.6}


def explorer_config(explorer: str, family: str) -> Any:
    """The explorer's defaults for an env family."""
    config = EXPLORERS[explorer].config_type()
    if explorer == "param-eps":
        config.eps = 0.01  # thesis 5.2.2: "to avoid getting stuck"
    if family in ACTION_SIGMA:
        if isinstance(config, GaussianConfig | OrnsteinUhlenbeckConfig):
            config.sigma = ACTION_SIGMA[family]
        if isinstance(config, ParamNoiseConfig):
            config.sigma_init = 0.1  # the DDPG reference's initial scale
            config.action_sigma = ACTION_SIGMA[family]  # delta := sigma (thesis 4.3.2)
            config.distance_batch_size = DDPGConfig().batch_size
    if family == "atari":
        if isinstance(config, EpsGreedyConfig):
            # Table 5.1: eps from 1 to 0.1, linearly over the first 10^6 steps.
            config.eps_start, config.eps_end = 1.0, 0.1
            config.anneal_length, config.anneal_unit = 1_000_000, "steps"
        if isinstance(config, ParamNoiseConfig):
            # Thesis 5.2.2: sigma adapted every 50 steps against the KL of eps = 0.1 (eq. 4.11, with
            # the game's |A|). `param-eps` adds the eps = 0.01 the thesis keeps; `param` stays pure.
            config.sigma_init, config.adapt_interval, config.delta_eps = 0.01, 50, 0.1
    return config


def agent_variant(agent: str, family: str) -> tuple[type, Callable[..., Agent]]:
    """The (config type, factory) ``agent`` uses on ``family``."""
    spec = AGENTS[agent]
    return spec.family_variants.get(family, (spec.config_type, spec.factory))


def agent_config(agent: str, family: str) -> Any:
    """The agent's defaults for an env family: Atari gets AtariDQNConfig (Table 5.1)."""
    return agent_variant(agent, family)[0]()


def protocol_config(family: str) -> ProtocolConfig:
    """How a family trains and evaluates: the chain protocol of thesis 5.1.1, or 1M steps with a
    block of 10 noise-free evaluation episodes every 10 000 steps for continuous control."""
    if family in ("dense", "sparse"):
        return ProtocolConfig(
            episodes=None,
            steps=1_000_000,
            eval_every_episodes=0,
            eval_every_steps=10_000,
            eval_episodes=10,
            stop_when_solved=False,
        )
    if family == "atari":
        # Thesis 5.2: 40M frames = 10M agent steps; Table 5.2 scores the final policy, noise off,
        # over 10 episodes: the last of the blocks every 1M steps.
        return ProtocolConfig(
            episodes=None,
            steps=10_000_000,
            eval_every_episodes=0,
            eval_every_steps=1_000_000,
            eval_episodes=10,
            stop_when_solved=False,
            metrics_every_steps=10_000,
        )
    if family == "fetch":
        return fetch_protocol()
    return ProtocolConfig()


def validate_protocol(protocol: ProtocolConfig) -> None:
    if protocol.episodes is not None and protocol.episodes < 1:
        raise UsageError(f"--episodes must be >= 1, got {protocol.episodes}")
    if protocol.steps is not None and protocol.steps < 1:
        raise UsageError(f"--steps must be >= 1, got {protocol.steps}")
    if protocol.episodes is None and protocol.steps is None:
        raise UsageError("a run needs a budget: --episodes or --steps")
    evals = (protocol.eval_episodes, protocol.eval_every_episodes, protocol.eval_every_steps)
    if protocol.solve_window < 1 or min(evals) < 0:
        raise UsageError("protocol.solve_window must be >= 1 and eval settings >= 0")
    if protocol.threads < 1:
        raise UsageError(f"protocol.threads must be >= 1, got {protocol.threads}")


def validate_agent(agent: Any) -> None:
    if isinstance(agent, DQNConfig):
        checks = {
            "gamma": 0 <= agent.gamma <= 1,
            "learning_rate": agent.learning_rate > 0,
            "batch_size": agent.batch_size >= 1,
            "buffer_size": agent.buffer_size >= agent.batch_size,
            "target_update_interval": agent.target_update_interval >= 1,
            "train_frequency": agent.train_frequency >= 1,
            "heads": agent.heads >= 1,
            "mask_probability": 0 < agent.mask_probability <= 1,
            "hidden_sizes": all(size >= 1 for size in agent.hidden_sizes),
            "loss": agent.loss in ("mse", "huber"),
        }
        bad = [name for name, ok in checks.items() if not ok]
        if bad:
            raise UsageError(f"--set agent.{bad[0]}={getattr(agent, bad[0])!r} is out of range")
    if isinstance(agent, AtariDQNConfig):
        checks = {
            "gamma": 0 <= agent.gamma <= 1,
            "learning_rate": agent.learning_rate > 0,
            "batch_size": agent.batch_size >= 1,
            "buffer_size": agent.buffer_size >= max(agent.batch_size, 8),
            "target_update_interval": agent.target_update_interval >= 1,
            "train_frequency": agent.train_frequency >= 1,
            "learning_starts_steps": agent.learning_starts_steps >= 0,
            "hidden_sizes": all(size >= 1 for size in agent.hidden_sizes),
            "loss": agent.loss in ("mse", "huber"),
            "reward_clip": agent.reward_clip is None or agent.reward_clip > 0,
        }
        bad = [name for name, ok in checks.items() if not ok]
        if bad:
            raise UsageError(f"--set agent.{bad[0]}={getattr(agent, bad[0])!r} is out of range")
        resolve_device(agent.device)  # a UsageError for an unknown or absent device
    if isinstance(agent, DDPGConfig):
        checks = {
            "gamma": 0 <= agent.gamma <= 1,
            "tau": 0 < agent.tau <= 1,
            "actor_learning_rate": agent.actor_learning_rate > 0,
            "critic_learning_rate": agent.critic_learning_rate > 0,
            "critic_l2": agent.critic_l2 >= 0,
            "batch_size": agent.batch_size >= 1,
            "buffer_size": agent.buffer_size >= agent.batch_size,
            "train_frequency": agent.train_frequency >= 1,
            "critic_action_layer": 1 <= agent.critic_action_layer <= len(agent.critic_hidden_sizes),
            "observation_clip": agent.observation_clip > 0,
        }
        bad = [name for name, ok in checks.items() if not ok]
        if bad:
            raise UsageError(f"--set agent.{bad[0]}={getattr(agent, bad[0])!r} is out of range")
    if isinstance(agent, GoalDDPGConfig):
        validate_goal_agent(agent)


def resolve_config(
    agent: str,
    explorer: str,
    env_id: str,
    env_kwargs: dict[str, Any],
    seed: int,
    overrides: dict[str, Any] | None = None,
    episodes: int | None = None,
    steps: int | None = None,
    device: str | None = None,
) -> RunConfig:
    """Names, combination, env kwargs, family defaults, then ``--set`` overrides and ``--device``,
    all checked."""
    config = default_config(agent, explorer, env_id, env_kwargs, seed, episodes, steps)
    return finish_config(config, overrides or {}, device)


def default_config(
    agent: str,
    explorer: str,
    env_id: str,
    env_kwargs: dict[str, Any],
    seed: int,
    episodes: int | None = None,
    steps: int | None = None,
) -> RunConfig:
    """The first half of ``resolve_config``: names, combination, env kwargs, family defaults and
    the budget, before any ``--set``. A sweep looks at it to see which settings a cell has."""
    _lookup(AGENTS, agent, "agent")
    _lookup(EXPLORERS, explorer, "explorer")
    env_spec: EnvSpec = _lookup(ENVS, env_id, "env")
    problem = combination_problem(agent, explorer, env_id)
    if problem:
        raise UsageError(f"{agent} + {explorer} on {env_id} cannot work: {problem}")
    if seed < 0:
        raise UsageError(f"--seed must be >= 0, got {seed}")
    config = RunConfig(
        agent_name=agent,
        explorer_name=explorer,
        env=EnvConfig(env_id, resolve_env_kwargs(env_spec, env_kwargs)),
        seed=seed,
        agent=agent_config(agent, env_spec.family),
        explorer=explorer_config(explorer, env_spec.family),
        protocol=protocol_config(env_spec.family),
    )
    if episodes is not None:
        config.protocol.episodes = episodes
    if steps is not None:
        config.protocol.steps = steps
    return config


def finish_config(config: RunConfig, overrides: dict[str, Any], device: str | None = None) -> RunConfig:
    """The second half of ``resolve_config``: apply ``overrides`` (every key must exist in this
    config) and ``--device`` to ``config`` in place, check the result and return it."""
    apply_overrides(config, overrides)
    if device is not None:
        apply_device(config, device)
    validate_protocol(config.protocol)
    validate_agent(config.agent)
    return config


def apply_device(config: RunConfig, device: str) -> None:
    """``--device auto|cpu|cuda``: where the Atari agents' networks and replay batches live. The
    other agents run on the CPU; for them cpu and auto change nothing, cuda is refused."""
    if device not in DEVICES and not device.startswith("cuda:"):
        raise UsageError(f"--device {device!r}: use one of {', '.join(DEVICES)}")
    if hasattr(config.agent, "device"):
        config.agent.device = device
    elif device.startswith("cuda"):
        raise UsageError(
            f"--device {device}: {config.agent_name} on {config.env.id} runs on the CPU; "
            "only the Atari agents (dqn, dqn-policy-head on Atari envs) use a GPU"
        )


def config_from_dict(data: dict[str, Any]) -> RunConfig:
    """Rebuild a stored config (``RunConfig.to_dict``) for eval."""
    agent_type = agent_variant(data["agent_name"], ENVS[data["env"]["id"]].family)[0]
    explorer_spec = EXPLORERS[data["explorer_name"]]

    def build(cls: type, values: dict[str, Any]) -> Any:
        names = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in values.items() if k in names})

    return RunConfig(
        agent_name=data["agent_name"],
        explorer_name=data["explorer_name"],
        env=EnvConfig(**data["env"]),
        seed=int(data["seed"]),
        agent=build(agent_type, data["agent"]),
        explorer=build(explorer_spec.config_type, data["explorer"]),
        protocol=build(ProtocolConfig, data["protocol"]),
    )


@dataclass
class Seeds:
    """Independent streams from one run seed (numpy SeedSequence), so adding randomness in one
    place never shifts another."""

    env: int
    torch_init: int
    agent: np.random.Generator
    explorer: np.random.Generator
    noise: torch.Generator

    @classmethod
    def from_seed(cls, seed: int) -> Seeds:
        env_seq, torch_seq, agent_seq, explorer_seq, noise_seq = np.random.SeedSequence(seed).spawn(5)
        noise = torch.Generator().manual_seed(int(noise_seq.generate_state(1)[0]))
        return cls(
            env=int(env_seq.generate_state(1)[0]),
            torch_init=int(torch_seq.generate_state(1)[0]),
            agent=np.random.default_rng(agent_seq),
            explorer=np.random.default_rng(explorer_seq),
            noise=noise,
        )


def records_frames(env_id: str, asked: bool) -> bool:
    """Whether recorded episodes carry rendered frames: on Atari always, since the game screen is
    what a user watches in Foxglove (and the emulator renders it for free); elsewhere only with
    --record-frames (MuJoCo rendering costs time and needs a GL backend)."""
    return asked or ENVS[env_id].family == "atari"


def make_env(config: RunConfig, render: bool = False) -> gym.Env:
    """The run's env; ``render`` makes it render RGB frames (MuJoCo: MUJOCO_GL=egl or osmesa)."""
    spec = ENVS[config.env.id]
    gym_id = spec.gym_id or config.env.id
    if render:
        if not spec.renders:
            raise UsageError(f"{config.env.id} renders no frames; --record-frames needs a MuJoCo env")
        return gym.make(gym_id, render_mode="rgb_array", **config.env.kwargs)
    return gym.make(gym_id, **config.env.kwargs)


def build_agent(config: RunConfig, env: gym.Env, seeds: Seeds) -> Agent:
    torch.manual_seed(seeds.torch_init)
    factory = agent_variant(config.agent_name, ENVS[config.env.id].family)[1]
    return factory(env.observation_space, env.action_space, config.agent, seeds.agent)


def build_explorer(config: RunConfig, agent: Agent, seeds: Seeds) -> Explorer:
    """The run's explorer; agents with ``random_warmup`` (Atari) act uniformly at random until
    learning starts (thesis 5.2.2), whichever explorer follows."""
    explorer = _build_explorer(config, agent, seeds)
    if getattr(config.agent, "random_warmup", False):
        return RandomWarmup(explorer, agent, seeds.explorer)
    return explorer


def _build_explorer(config: RunConfig, agent: Agent, seeds: Seeds) -> Explorer:
    name = config.explorer_name
    if name == "none":
        return NoExplorer(agent, seeds.explorer)
    if name == "eps-greedy":
        return EpsGreedy(agent, seeds.explorer, config.explorer)
    if name == "boltzmann":
        return Boltzmann(agent, seeds.explorer, config.explorer)
    if name == "gaussian":
        return GaussianActionNoise(agent, seeds.explorer, config.explorer)
    if name == "ou":
        return OrnsteinUhlenbeckNoise(agent, seeds.explorer, config.explorer)
    if name in ("param", "param-eps"):
        return AdaptiveParamNoise(agent, seeds.explorer, config.explorer, seeds.noise)
    if name == "eps-gaussian":
        return EpsGaussianNoise(agent, seeds.explorer, config.explorer)
    raise UsageError(f"unknown explorer {name!r}")


def solve_rule(config: RunConfig) -> SolveRule | None:
    spec = ENVS[config.env.id]
    return spec.solve_rule(config.env.kwargs, config.protocol) if spec.solve_rule else None


# -- Fetch robotics (thesis 5.4) -----------------------------------------------------------------
# The four gymnasium-robotics tasks, goal-conditioned DDPG (`--agent ddpg`) and DDPG + HER
# (`--agent her`), the eps-uniform + Gaussian action noise of Andrychowicz et al. (2017), and the
# Table 5.4 defaults. The four configurations of thesis 5.4.1.1 are
#   --agent ddpg --explore eps-gaussian | --agent ddpg --explore param
#   --agent her  --explore eps-gaussian | --agent her  --explore param
# Fetch runs train with K parallel envs (pnoise_cli/vector_training.py; `--set num_envs=K`).

FETCH_KWARGS = {
    "grasp_start": KwargSpec(
        float,
        0.0,
        0.0,
        "probability that an episode starts with the block grasped (thesis 5.4.1's single "
        "demonstration frame; envs/fetch.py); 0 = off",
        1.0,
    )
}


def final_success_rule(kwargs: dict[str, Any], protocol: ProtocolConfig) -> SolveRule:
    return FinalSuccessRule()


ENVS.update(
    {
        task: EnvSpec(
            task,
            "fetch",
            "continuous",
            f"Fetch robotics (gymnasium-robotics), T = 50, sparse reward: {summary}",
            kwargs=FETCH_KWARGS if task == PICK_AND_PLACE else {},
            solve_rule=final_success_rule,
            gym_id=fetch_gym_id(task),
        )
        for task, summary in FETCH_TASKS.items()
    }
)
AGENTS["her"] = AgentSpec(
    "her",
    "DDPG + Hindsight Experience Replay ('future', 4:1), goal-conditioned, 3x64 LayerNorm (thesis 5.4)",
    "continuous",
    HERConfig,
    GoalDDPGAgent,
    families=("fetch",),
)
# On Fetch, `ddpg` is the same goal-conditioned agent without relabelling (thesis 5.4's "DDPG").
AGENTS["ddpg"] = dataclasses.replace(
    AGENTS["ddpg"],
    family_variants={**AGENTS["ddpg"].family_variants, "fetch": (GoalDDPGConfig, GoalDDPGAgent)},
)
EXPLORERS["eps-gaussian"] = ExplorerSpec(
    "eps-gaussian",
    "uniform random action with prob. eps = 0.2, else Gaussian action noise sigma = 0.1 (thesis 5.4)",
    ("continuous",),
    EpsGaussianConfig,
)
ACTION_SIGMA["fetch"] = 0.1  # Table 5.4's sigma; parameter noise is adapted to delta = 0.1


def fetch_protocol() -> ProtocolConfig:
    """Table 5.4: 500 000 env steps (over all parallel envs), an epoch of 2500 steps ending in a
    block of 10 noise-free evaluation episodes (the HER reference's test rollouts per epoch)."""
    return ProtocolConfig(
        episodes=None,
        steps=500_000,
        eval_every_episodes=0,
        eval_every_steps=2500,
        eval_episodes=10,
        stop_when_solved=False,
        metrics_every_steps=2500,
    )


def validate_goal_agent(agent: GoalDDPGConfig) -> None:
    checks = {
        "replay_strategy": agent.replay_strategy in GOAL_REPLAY_STRATEGIES,
        "replay_k": agent.replay_k >= 0,
        "horizon": agent.horizon >= 1,
        "buffer_size": agent.buffer_size >= max(agent.batch_size, agent.horizon),
        "num_envs": agent.num_envs >= 1,
        "vector_env": agent.vector_env in VECTOR_ENV_MODES,
    }
    bad = [name for name, ok in checks.items() if not ok]
    if bad:
        raise UsageError(f"--set agent.{bad[0]}={getattr(agent, bad[0])!r} is out of range")
