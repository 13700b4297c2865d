"""Run configuration: dataclasses holding every hyperparameter, with the thesis defaults.

A run's config has four sections (agent, explorer, protocol, env) plus the seed. Defaults depend
on the env family (thesis 5.1.1 for the chain); `--set section.key=value` (or a bare `key=value`
when the key names one field in one section) overrides any of them. The resolved config is
stored with the run, so a stored run says exactly what it ran with.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import types
import typing
from dataclasses import dataclass, field
from typing import Any

from pnoise_cli.errors import UsageError


@dataclass
class DQNConfig:
    """DQN (thesis 2.3.1) with the chain hyperparameters of thesis 5.1.1 as defaults."""

    hidden_sizes: list[int] = field(default_factory=lambda: [16, 16])
    layer_norm: bool = True  # before each non-linearity (eq. 4.5); on for every explorer, for fairness
    gamma: float = 0.999
    learning_rate: float = 1e-3  # Adam
    batch_size: int = 32
    buffer_size: int = 100_000
    target_update_interval: int = 100  # env steps between hard target-network copies
    learning_starts_episodes: int = 5  # "training starts after the first five episodes"
    learning_starts_steps: int = 0  # and/or after this many env steps (Atari: 50 000)
    train_frequency: int = 1  # env steps per gradient step
    loss: str = "mse"  # "mse": the squared TD error of eq. 2.10; "huber" as in baselines
    # The chain's horizon N + 9 is a time limit, and the state does not show the time left, so
    # the TD target bootstraps through it (the gymnasium reading of `truncated`; Pardo et al.
    # 2018). True cuts the target there as the reference code's `done` did: on the chain that
    # aliases states across time and keeps the greedy policy from staying optimal for 100
    # evaluations at large N (docs/results/chain.md).
    truncation_is_terminal: bool = False
    reward_clip: float | None = None  # Atari: rewards clipped to [-1, 1] for learning only
    # Atari: a lost life ends the TD target (info["life_lost"]); the episode, and the score
    # that is stored, go on until the game is over (Mnih et al. 2015).
    terminal_on_life_loss: bool = False
    # Bootstrapped DQN (Osband et al. 2016); ignored by plain DQN.
    heads: int = 20
    mask_probability: float = 0.5
    shared_layers: int = 1  # hidden blocks in the shared torso; the rest belong to each head


@dataclass
class EpsGreedyConfig:
    """eps-greedy (eq. 4.1) with eps annealed linearly from eps_start to eps_end."""

    eps_start: float = 1.0
    eps_end: float = 0.1
    anneal_length: int = 100  # in units of anneal_unit
    anneal_unit: str = "episodes"  # chain: over the first 100 episodes; Atari: 1M "steps"


@dataclass
class BoltzmannConfig:
    """Boltzmann / softmax exploration (eq. 4.2) with a temperature (eq. 4.2 is temperature 1)."""

    temperature: float = 1.0


@dataclass
class ParamNoiseConfig:
    """Adaptive parameter space noise (thesis ch. 4, Algorithm 5)."""

    sigma_init: float = 0.01  # initial perturbation scale (DQN reference); DDPG uses 0.1
    adapt_interval: int = 50  # T_adapt: env steps between distance measurements
    alpha: float = 1.01  # eq. 4.7 adaptation factor
    # delta: the distance threshold. None derives it: KL distances from eq. 4.11 with
    # eps = delta_eps, RMS distances take delta = action_sigma (thesis 4.3.2).
    delta: float | None = None
    delta_eps: float = 0.1  # eq. 4.11: |A| = 2 gives delta = 0.0513 (thesis 5.1.1: "delta ~ 0.05")
    action_sigma: float = 0.2  # the Gaussian action noise this is matched with (DDPG)
    distance_batch_size: int = 32  # replay states per distance estimate (eq. 4.8)
    eps: float = 0.0  # eps-greedy kept alongside the perturbed policy (Atari: 0.01)


@dataclass
class NoExplorerConfig:
    """No exploration noise: the agent acts with its own behaviour policy."""


@dataclass
class ProtocolConfig:
    """How training and evaluation alternate, and when a run counts as solved (thesis 5.1.1)."""

    episodes: int | None = 2000  # cap on training episodes (None: no cap)
    steps: int | None = None  # optional cap on training env steps
    eval_every_episodes: int = 1  # one noise-free evaluation rollout after each training episode
    eval_every_steps: int = 0  # or: an evaluation block every this many env steps (continuous control)
    eval_episodes: int = 1  # episodes per evaluation block
    solve_window: int = 100  # chain: solved = this many consecutive optimal evaluation returns
    stop_when_solved: bool = True
    checkpoint_every_episodes: int = 0  # 0: only the final checkpoint
    metrics_every_steps: int = 1000  # how often losses and steps/s are stored
    threads: int = 1  # torch CPU threads; 1 is fastest for small networks and keeps runs reproducible


@dataclass
class EnvConfig:
    id: str
    kwargs: dict[str, Any] = field(default_factory=dict)


@dataclass
class RunConfig:
    agent_name: str
    explorer_name: str
    env: EnvConfig
    seed: int
    agent: Any
    explorer: Any
    protocol: ProtocolConfig

    def to_dict(self) -> dict[str, Any]:
        return {
            "agent_name": self.agent_name,
            "explorer_name": self.explorer_name,
            "env": dataclasses.asdict(self.env),
            "seed": self.seed,
            "agent": dataclasses.asdict(self.agent),
            "explorer": dataclasses.asdict(self.explorer),
            "protocol": dataclasses.asdict(self.protocol),
        }

    def config_hash(self) -> str:
        """sha256 of the canonical JSON of the resolved config: equal configs, equal hashes."""
        canonical = json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(canonical.encode()).hexdigest()


SECTIONS = ("agent", "explorer", "protocol")

#: Other names ``--set`` accepts for a setting: the parallel-env settings of the goal-based agents
#: live in their agent section (they size the agent's rollout), but read naturally as ``envs.*``.
SETTING_ALIASES = {"envs.num": "agent.num_envs", "envs.mode": "agent.vector_env"}


def parse_literal(text: str) -> Any:
    """Parse a command-line value: JSON where it parses (numbers, true/false, null, lists),
    Python-style True/False/None, else the plain string."""
    lowered = text.strip().lower()
    if lowered in ("true", "false"):
        return lowered == "true"
    if lowered in ("none", "null"):
        return None
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def parse_assignments(items: list[str], what: str) -> dict[str, Any]:
    """Parse ``key=value`` strings; a malformed one is a UsageError naming the option."""
    parsed: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        key = key.strip()
        if not sep or not key or not value.strip():
            raise UsageError(f"malformed {what} {item!r}: expected key=value, e.g. {what} n=20")
        parsed[key] = parse_literal(value)
    return parsed


def _coerce(value: Any, annotation: Any, key: str) -> Any:
    """Convert a parsed value to the field's declared type, or raise a UsageError."""
    hint = typing.get_origin(annotation)
    args = typing.get_args(annotation)
    if hint in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        return _coerce(value, inner[0], key)
    if annotation is bool:
        if isinstance(value, bool):
            return value
        raise UsageError(f"--set {key}: expected true or false, got {value!r}")
    if annotation is int:
        if isinstance(value, bool) or not isinstance(value, int | float) or int(value) != value:
            raise UsageError(f"--set {key}: expected an integer, got {value!r}")
        return int(value)
    if annotation is float:
        if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
            raise UsageError(f"--set {key}: expected a number, got {value!r}")
        return float(value)
    if annotation is str:
        return str(value)
    if hint is list:
        items = value if isinstance(value, list) else [parse_literal(v) for v in str(value).split(",")]
        return [_coerce(v, args[0], key) for v in items]
    return value


def _field_types(obj: Any) -> dict[str, Any]:
    hints = typing.get_type_hints(type(obj))
    return {f.name: hints[f.name] for f in dataclasses.fields(obj)}


def settings_of(config: RunConfig) -> list[str]:
    """Every ``section.key`` this run's config has, sorted: what ``--set`` may name."""
    return sorted(f"{name}.{f}" for name in SECTIONS for f in _field_types(getattr(config, name)))


def setting_section(config: RunConfig, key: str) -> str | None:
    """The section of this run's config that ``--set key`` names, or None when it has no such
    setting. ``section.key`` names its section; a bare key must be in exactly one. An unknown
    section or an ambiguous bare key is a UsageError: no other config would make them right."""
    key = SETTING_ALIASES.get(key, key)
    if "." in key:
        section_name, _, field_name = key.partition(".")
        if section_name not in SECTIONS:
            raise UsageError(
                f"--set {key}: unknown section {section_name!r}; use one of {', '.join(SECTIONS)}"
            )
        return section_name if field_name in _field_types(getattr(config, section_name)) else None
    owners = [name for name in SECTIONS if key in _field_types(getattr(config, name))]
    if len(owners) > 1:
        raise UsageError(f"--set {key} is ambiguous: write one of {', '.join(f'{o}.{key}' for o in owners)}")
    return owners[0] if owners else None


def apply_overrides(config: RunConfig, overrides: dict[str, Any]) -> None:
    """Apply ``--set`` overrides in place. ``section.key`` or a bare key that is unambiguous; a key
    this config does not have is a UsageError listing the ones it has."""
    for given, value in overrides.items():
        key = SETTING_ALIASES.get(given, given)
        section_name = setting_section(config, key)
        if section_name is None:
            raise UsageError(
                f"--set {given}: no such setting for this run; settings are: {', '.join(settings_of(config))}"
            )
        target = getattr(config, section_name)
        field_name = key.partition(".")[2] if "." in key else key
        setattr(target, field_name, _coerce(value, _field_types(target)[field_name], given))


@dataclass
class DDPGConfig:
    """DDPG (Lillicrap et al. 2015) as thesis 5.3.2 / Table 5.3 sets it up."""

    actor_hidden_sizes: list[int] = field(default_factory=lambda: [64, 64])
    critic_hidden_sizes: list[int] = field(default_factory=lambda: [64, 64])
    layer_norm: bool = True  # between all layers, for every explorer (thesis 5.3.2)
    # 1-based hidden layer whose input gets the action concatenated: 2 = "not until the second
    # layer" (thesis 5.3.2, Lillicrap et al.); 1 = at the critic's input (the Fetch setup, 5.4).
    critic_action_layer: int = 2
    gamma: float = 0.99
    tau: float = 0.001  # soft target updates; the baselines default is 0.01
    actor_learning_rate: float = 1e-4
    critic_learning_rate: float = 1e-3
    critic_l2: float = 1e-2  # L2 on the critic's hidden-layer weights (not biases, not the output layer)
    batch_size: int = 128
    buffer_size: int = 100_000
    learning_starts_steps: int = 0  # the reference trains as soon as a batch is in the buffer
    train_frequency: int = 1  # env steps per gradient step
    normalize_observations: bool = True  # running mean/std, eq. 5.1
    observation_clip: float = 5.0  # normalized observations are clipped to [-5, 5]
    truncation_is_terminal: bool = False  # time limits are not terminal states: bootstrap through them


@dataclass
class GaussianConfig:
    """Uncorrelated additive Gaussian action noise (eq. 4.3), in the normalized [-1, 1] action space."""

    sigma: float = 0.2  # 0.2 dense, 0.6 sparse (thesis 5.3.2)


@dataclass
class OrnsteinUhlenbeckConfig:
    """Correlated action noise: dx = theta (mu - x) dt + sigma sqrt(dt) N(0, 1), reset every episode."""

    sigma: float = 0.2  # 0.2 dense, 0.6 sparse (thesis 5.3.2)
    theta: float = 0.15
    dt: float = 1e-2  # the reference implementation's step


@dataclass
class AtariDQNConfig:
    """DQN on Atari pixels (thesis 5.2.2, Table 5.1; Mnih et al. 2015): the Nature CNN, the fully
    connected part with LayerNorm, a replay memory storing each frame once. The defaults are
    Table 5.1's; what the table leaves open follows Mnih et al. and the baselines deepq reference.
    """

    hidden_sizes: list[int] = field(default_factory=lambda: [512])  # the FC part after the convs
    layer_norm: bool = True  # in the FC part, "since we wish to perturb the Q-network" (5.2.2)
    gamma: float = 0.99
    learning_rate: float = 1e-4  # Adam
    batch_size: int = 32
    buffer_size: int = 1_000_000  # frame slots: ~1M transitions (4 slots per episode go to its edges)
    target_update_interval: int = 10_000  # env (agent) steps between hard target-network copies
    learning_starts_episodes: int = 0
    learning_starts_steps: int = 50_000  # "we perform 50 000 random actions ... before training starts"
    random_warmup: bool = True  # act uniformly at random until learning starts (explorer bypassed)
    # Table 5.1 does not say; Mnih et al. (2015) and baselines' deepq update every 4 agent steps.
    train_frequency: int = 4
    loss: str = "huber"  # = the output layer's gradient clipped to [-1, 1] (Table 5.1)
    # The 108 000-frame limit is a time limit, not a terminal state: bootstrap through it.
    truncation_is_terminal: bool = False
    reward_clip: float | None = 1.0  # r in [-1, 1] for learning; the env returns the true score
    terminal_on_life_loss: bool = True  # for learning only, via info["life_lost"]
    # auto: cuda when torch.cuda.is_available(), else cpu. The device changes where the tensors
    # live, not the code path: runs agree across devices up to floating-point differences.
    device: str = "auto"


# -- Fetch robotics (thesis 5.4) -----------------------------------------------------------------

#: Replay strategies of the goal replay: HER's "future" (eq. 2.13) and "final" (Andrychowicz et
#: al. 2017), or "none" (the stored goals only: plain DDPG).
GOAL_REPLAY_STRATEGIES = ("future", "final", "none")
VECTOR_ENV_MODES = ("sync", "async")


@dataclass
class GoalDDPGConfig(DDPGConfig):
    """DDPG on the goal-based Fetch tasks with the setup of thesis 5.4.1.1 / Table 5.4: 3 x 64
    ReLU layers with LayerNorm, the action at the critic's first layer (as Andrychowicz et al.
    2017), tau 1e-3, batch 128, lr 1e-3 for both networks, gamma 0.98, 10^5 transitions, T = 50,
    16 parallel envs. The policy and critic see observation || desired goal, both normalized by
    running mean/std and clipped to [-5, 5] (separate statistics for observation and goal, as
    the HER reference code). Table 5.4 lists no critic L2, and the HER reference has none: 0."""

    actor_hidden_sizes: list[int] = field(default_factory=lambda: [64, 64, 64])
    critic_hidden_sizes: list[int] = field(default_factory=lambda: [64, 64, 64])
    critic_action_layer: int = 1
    gamma: float = 0.98
    actor_learning_rate: float = 1e-3
    critic_l2: float = 0.0
    # Goal replay (pnoise_cli/agents/goal_replay.py): "none" for DDPG; the "her" agent uses
    # "future" with replay_k = 4, i.e. a sampled transition is relabelled with probability
    # k / (k + 1) = 0.8 (the 4:1 ratio of Table 5.4).
    replay_strategy: str = "none"
    replay_k: float = 4.0
    horizon: int = 50  # T: the episode length the replay's episode slots hold
    # Rollouts (pnoise_cli/vector_training.py): parallel envs through gymnasium's vector envs.
    num_envs: int = 16
    vector_env: str = "sync"  # sync: in this process; async: one process per env


@dataclass
class HERConfig(GoalDDPGConfig):
    """DDPG + Hindsight Experience Replay (Andrychowicz et al. 2017; thesis 2.3.4, 5.4): the
    "future" strategy with ratio 4:1, rewards recomputed with the env's ``compute_reward``."""

    replay_strategy: str = "future"


@dataclass
class EpsGaussianConfig:
    """The action noise of Andrychowicz et al. (2017) used in thesis 5.4: with probability eps a
    uniformly random action, else pi(s) + N(0, sigma^2 I), in the normalized [-1, 1] space."""

    eps: float = 0.2  # random action probability (Table 5.4)
    sigma: float = 0.1  # additive Gaussian noise scale (Table 5.4)
