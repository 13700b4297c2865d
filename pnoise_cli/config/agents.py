"""The agents' configs: every hyperparameter with the thesis defaults, and ``check()``, which
refuses a value no run could use with one line naming the setting.

Field names and defaults are part of every stored run (the config hash is taken over them):
renaming a field or changing a default changes what a stored config means.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from contextlib import contextmanager
from contextvars import ContextVar
from dataclasses import dataclass, field

from pnoise_cli.config.checks import check_settings
from pnoise_cli.config.settings import setting

LOSSES = ("mse", "huber")
TARGET_UPDATES = ("update", "cycle")


@dataclass
class DQNConfig:
    """DQN (thesis 2.3.1) with the chain hyperparameters of thesis 5.1.1 as defaults."""

    hidden_sizes: list[int] = setting(
        [16, 16], "units of each hidden layer of the Q-network", low=1, each=True
    )
    # On for every explorer, for fairness.
    layer_norm: bool = setting(True, "LayerNorm before each non-linearity (eq. 4.5)")
    gamma: float = setting(0.999, "discount factor of the TD target", low=0, high=1)
    learning_rate: float = setting(1e-3, "Adam's learning rate", low=0, low_open=True)
    batch_size: int = setting(32, "transitions per gradient step", low=1, high="buffer_size")
    buffer_size: int = setting(100_000, "replay memory size, in transitions", low="batch_size")
    target_update_interval: int = setting(100, "env steps between hard target-network copies", low=1)
    # "training starts after the first five episodes" (thesis 5.1.1)
    learning_starts_episodes: int = setting(5, "training episodes before the first gradient step", low=0)
    learning_starts_steps: int = setting(0, "env steps before the first gradient step (Atari: 50000)", low=0)
    train_frequency: int = setting(1, "env steps per gradient step", low=1)
    # "mse": the squared TD error of eq. 2.10; "huber" as in baselines
    loss: str = setting("mse", "TD loss: squared error (eq. 2.10) or Huber", choices=LOSSES)
    # The chain's horizon N + 9 is a time limit, and the state does not show the time left, so
    # the TD target bootstraps through it (the gymnasium reading of `truncated`; Pardo et al.
    # 2018). True cuts the target there as the reference code's `done` did: on the chain that
    # aliases states across time and keeps the greedy policy from staying optimal for 100
    # evaluations at large N (docs/results/causes/chain-param-all.md).
    truncation_is_terminal: bool = setting(
        False, "cut the TD target at a time limit instead of bootstrapping"
    )
    reward_clip: float | None = setting(
        None, "clip rewards to [-c, c] for learning only (null: no clip)", low=0, low_open=True
    )
    # Only the settings this agent reads: `--set` of another agent's setting (Bootstrapped DQN's
    # heads, Atari's life loss, which no chain episode has) is refused instead of changing the
    # config hash and nothing else. Runs stored before they left this config keep their hashes
    # (run_config.REMOVED_LATER).

    def check(self) -> None:
        check_settings("agent", self, q_learning_rules(self))


@dataclass
class BootstrappedDQNConfig(DQNConfig):
    """Bootstrapped DQN (Osband et al. 2016; thesis 5.1.1): DQN's settings and its heads."""

    heads: int = setting(20, "Q-heads K; one acts per episode, majority vote at evaluation", low=1)
    mask_probability: float = setting(
        0.5, "probability that a transition trains a head (Bernoulli mask)", low=0, low_open=True, high=1
    )
    shared_layers: int = setting(
        1, "hidden layers in the shared torso; the rest belong to each head", low=0, high="len(hidden_sizes)"
    )

    def check(self) -> None:
        super().check()
        check_settings(
            "agent",
            self,
            {
                "heads": (self.heads >= 1, "Bootstrapped DQN needs >= 1 head"),
                "mask_probability": (0 < self.mask_probability <= 1, "must be in (0, 1]"),
                "shared_layers": (
                    0 <= self.shared_layers <= len(self.hidden_sizes),
                    f"must be in 0..{len(self.hidden_sizes)} (the hidden layers of agent.hidden_sizes)",
                ),
            },
        )


@dataclass
class DDPGConfig:
    """DDPG (Lillicrap et al. 2015) as thesis 5.3.2 / Table 5.3 sets it up."""

    actor_hidden_sizes: list[int] = setting(
        [64, 64], "units of each hidden layer of the actor", low=1, each=True
    )
    critic_hidden_sizes: list[int] = setting(
        [64, 64], "units of each hidden layer of the critic", low=1, each=True
    )
    # For every explorer (thesis 5.3.2).
    layer_norm: bool = setting(True, "LayerNorm between all layers of actor and critic")
    # 2 = "not until the second layer" (thesis 5.3.2, Lillicrap et al.); 1 = at the critic's
    # input (the Fetch setup, 5.4).
    critic_action_layer: int = setting(
        2, "critic hidden layer (1-based) whose input gets the action", low=1, high="len(critic_hidden_sizes)"
    )
    gamma: float = setting(0.99, "discount factor of the TD target", low=0, high=1)
    # The baselines default is 0.01.
    tau: float = setting(0.001, "soft target-update rate", low=0, low_open=True, high=1)
    actor_learning_rate: float = setting(1e-4, "Adam's learning rate for the actor", low=0, low_open=True)
    critic_learning_rate: float = setting(1e-3, "Adam's learning rate for the critic", low=0, low_open=True)
    critic_l2: float = setting(1e-2, "L2 penalty on the critic's hidden-layer weights", low=0)
    batch_size: int = setting(128, "transitions per update", low=1, high="buffer_size")
    buffer_size: int = setting(100_000, "replay memory size, in transitions", low="batch_size")
    # The reference trains as soon as a batch is in the buffer.
    learning_starts_steps: int = setting(0, "env steps before the first update", low=0)
    train_frequency: int = setting(1, "env steps between two trainings", low=1)
    gradient_steps_per_train: int = setting(1, "updates each time it trains", low=1)
    # "update": the targets move by tau after every update (Lillicrap et al., the thesis);
    # "cycle": once by tau after each training's updates (the HER reference's polyak step).
    target_update: str = setting(
        "update", "when targets move by tau: after each update, or once per training", choices=TARGET_UPDATES
    )
    normalize_observations: bool = setting(True, "normalize observations by running mean/std (eq. 5.1)")
    observation_clip: float = setting(
        5.0, "normalized observations are clipped to [-c, c]", low=0, low_open=True
    )
    # Time limits are not terminal states: bootstrap through them.
    truncation_is_terminal: bool = setting(
        False, "cut the TD target at a time limit instead of bootstrapping"
    )
    # The actor's action penalty: actor loss -mean(Q(s, pi(s))) + action_l2 * mean(pi(s)^2). The
    # thesis' DDPG (5.3.2) has none; the HER reference sets 1.0 (GoalDDPGConfig), which keeps the
    # tanh away from its bounds where no reward says where to go.
    action_l2: float = setting(0.0, "actor penalty: loss + action_l2 * mean(pi(s)^2)", low=0)
    # The output layers of actor and critic from U(-output_init, output_init): 3e-3 as Lillicrap
    # et al. and baselines' DDPG (the thesis' reference code); None: torch's default. With the
    # default, the actor's first pre-tanh outputs are ~10x larger and it saturates far sooner.
    output_init: float | None = setting(
        3e-3, "output layers drawn from U(-x, x) (null: torch's default init)", low=0, low_open=True
    )
    # True: the actor (and its Adam moments) takes no step until the replay holds a non-zero
    # reward; the critic trains from the start. On a sparse task every TD target is 0 until the
    # first reward, so the critic's dQ/da is a small slope of its random start, and Adam, which
    # divides a gradient by its own size, turns that slope into actor steps of about the learning
    # rate in one direction: the actor pins itself at a tanh bound before there is anything to
    # learn (issue #11 item 7). False: the thesis' DDPG, which updates the actor from the start.
    # Off by default, measured (docs/results/continuous.md, "The emptied critic"): on
    # SparseMountainCar it helps parameter noise (404 of 1000 evaluation episodes at the goal
    # over 10 seeds, against 225) but leaves Gaussian noise and no noise without a single reward
    # (their actors' drift is what found the goal), so it changes what DDPG + action noise is.
    actor_waits_for_reward: bool = setting(
        False, "the actor takes no step until the replay holds a non-zero reward"
    )

    def target_range(self) -> tuple[float, float] | None:
        """The interval TD targets are clipped to, or None (no clip: the thesis' DDPG)."""
        return None

    def check(self) -> None:
        layers = len(self.critic_hidden_sizes)
        check_settings(
            "agent",
            self,
            {
                "gamma": (0 <= self.gamma <= 1, "the discount must be in [0, 1]"),
                "tau": (0 < self.tau <= 1, "the soft target update rate must be in (0, 1]"),
                "actor_learning_rate": (self.actor_learning_rate > 0, "must be > 0"),
                "critic_learning_rate": (self.critic_learning_rate > 0, "must be > 0"),
                "critic_l2": (self.critic_l2 >= 0, "must be >= 0"),
                "action_l2": (self.action_l2 >= 0, "must be >= 0"),
                "output_init": (self.output_init is None or self.output_init > 0, "must be > 0 or null"),
                "batch_size": (
                    1 <= self.batch_size <= self.buffer_size,
                    f"must be >= 1 and <= agent.buffer_size ({self.buffer_size})",
                ),
                "buffer_size": (
                    self.buffer_size >= self.batch_size,
                    f"must be >= agent.batch_size ({self.batch_size})",
                ),
                "learning_starts_steps": (self.learning_starts_steps >= 0, "must be >= 0"),
                "train_frequency": (self.train_frequency >= 1, "must be >= 1"),
                "gradient_steps_per_train": (self.gradient_steps_per_train >= 1, "must be >= 1"),
                "actor_hidden_sizes": (
                    all(size >= 1 for size in self.actor_hidden_sizes),
                    "every layer needs >= 1 unit",
                ),
                "critic_hidden_sizes": (
                    all(size >= 1 for size in self.critic_hidden_sizes),
                    "every layer needs >= 1 unit",
                ),
                "target_update": (
                    self.target_update in TARGET_UPDATES,
                    f"use one of {', '.join(TARGET_UPDATES)}",
                ),
                "critic_action_layer": (
                    1 <= self.critic_action_layer <= layers,
                    f"must name one of the critic's {layers} hidden layers (1..{layers})",
                ),
                "observation_clip": (self.observation_clip > 0, "must be > 0"),
                "actor_waits_for_reward": (
                    not (self.actor_waits_for_reward and isinstance(self, GoalDDPGConfig)),
                    "is for the sparse tasks' 0/1 rewards, not the goal tasks' -1/0",
                ),
            },
        )


DEVICES = ("auto", "cpu", "cuda")

#: Set while configs are checked for a Ray cluster (``trained_elsewhere``): its GPUs, not this
#: machine's, decide whether cuda is there (the sweep asks the cluster once it is connected).
_TRAINED_ELSEWHERE: ContextVar[bool] = ContextVar("trained_elsewhere", default=False)


@contextmanager
def trained_elsewhere() -> Iterator[None]:
    """While entered, ``device_problem`` checks a device's name only, not this machine's CUDA:
    the runs train on other machines (a Ray sweep's workers)."""
    token = _TRAINED_ELSEWHERE.set(True)
    try:
        yield
    finally:
        _TRAINED_ELSEWHERE.reset(token)


def is_trained_elsewhere() -> bool:
    """Whether configs are checked for other machines now (``trained_elsewhere``)."""
    return _TRAINED_ELSEWHERE.get()


def device_problem(name: str) -> str | None:
    """Why ``name`` is no device this machine can train on, or None. The same rule as
    ``agents.atari.resolve_device``, which turns the name into a torch device."""
    if name != "auto" and name != "cpu" and name != "cuda" and not name.startswith("cuda:"):
        return f"use one of {', '.join(DEVICES)} (or cuda:N)"
    if name.startswith("cuda") and not _TRAINED_ELSEWHERE.get():
        import torch  # only here: configs are read (and checked) without loading torch otherwise

        if not torch.cuda.is_available():
            return "torch.cuda.is_available() is False here; use auto or cpu"
    return None


@dataclass
class AtariDQNConfig:
    """DQN on Atari pixels (thesis 5.2.2, Table 5.1; Mnih et al. 2015): the Nature CNN, the fully
    connected part with LayerNorm, a replay memory storing each frame once. The defaults are
    Table 5.1's; what the table leaves open follows Mnih et al. and the baselines deepq reference.
    """

    hidden_sizes: list[int] = setting(
        [512], "units of each fully connected layer after the convolutions", low=1, each=True
    )
    # "since we wish to perturb the Q-network" (5.2.2)
    layer_norm: bool = setting(True, "LayerNorm in the fully connected part")
    gamma: float = setting(0.99, "discount factor of the TD target", low=0, high=1)
    learning_rate: float = setting(1e-4, "Adam's learning rate", low=0, low_open=True)
    batch_size: int = setting(32, "transitions per gradient step", low=1, high="buffer_size")
    # ~1M transitions: 4 slots per episode go to its edges. The frame replay needs room for a
    # frame stack of 4 on each side of a transition.
    buffer_size: int = setting(1_000_000, "replay memory size, in frame slots", low=("batch_size", 8))
    target_update_interval: int = setting(10_000, "agent steps between hard target-network copies", low=1)
    learning_starts_episodes: int = setting(0, "training episodes before the first gradient step", low=0)
    # "we perform 50 000 random actions ... before training starts"
    learning_starts_steps: int = setting(50_000, "agent steps before the first gradient step", low=0)
    random_warmup: bool = setting(True, "act uniformly at random until learning starts (explorer bypassed)")
    # Table 5.1 does not say; Mnih et al. (2015) and baselines' deepq update every 4 agent steps.
    train_frequency: int = setting(4, "agent steps per gradient step", low=1)
    # Huber = the output layer's gradient clipped to [-1, 1] (Table 5.1).
    loss: str = setting("huber", "TD loss: squared error (eq. 2.10) or Huber", choices=LOSSES)
    # The 108 000-frame limit is a time limit, not a terminal state: bootstrap through it.
    truncation_is_terminal: bool = setting(
        False, "cut the TD target at a time limit instead of bootstrapping"
    )
    # The env returns the true score.
    reward_clip: float | None = setting(
        1.0, "clip rewards to [-c, c] for learning only (null: no clip)", low=0, low_open=True
    )
    terminal_on_life_loss: bool = setting(True, "a lost life ends the TD target (learning only)")
    # The device changes where the tensors live, not the code path: runs agree across devices up
    # to floating-point differences.
    device: str = setting(
        "auto", "where networks and batches live; auto: cuda if available", choices=DEVICES, note="or cuda:N"
    )

    def check(self) -> None:
        # The frame replay needs room for a frame stack of 4 on each side of a transition.
        check_settings("agent", self, q_learning_rules(self, least_buffer_size=8))
        problem = device_problem(self.device)
        check_settings("agent", self, {"device": (problem is None, problem or "")})


def q_learning_rules(
    config: DQNConfig | AtariDQNConfig, least_buffer_size: int = 0
) -> dict[str, tuple[bool, str]]:
    """The rules DQN's settings share on the chain and on Atari (what ``check()`` enforces and
    ``pnoise config`` prints as ranges). The buffer holds at least a batch, and at least
    ``least_buffer_size`` slots (Atari: a frame stack on each side of a transition)."""
    least = f" and >= {least_buffer_size}" if least_buffer_size else ""
    return {
        "gamma": (0 <= config.gamma <= 1, "the discount must be in [0, 1]"),
        "learning_rate": (config.learning_rate > 0, "must be > 0"),
        "batch_size": (
            1 <= config.batch_size <= config.buffer_size,
            f"must be >= 1 and <= agent.buffer_size ({config.buffer_size})",
        ),
        "buffer_size": (
            config.buffer_size >= max(config.batch_size, least_buffer_size),
            f"must be >= agent.batch_size ({config.batch_size}){least}",
        ),
        "target_update_interval": (config.target_update_interval >= 1, "must be >= 1"),
        "learning_starts_episodes": (config.learning_starts_episodes >= 0, "must be >= 0"),
        "learning_starts_steps": (config.learning_starts_steps >= 0, "must be >= 0"),
        "train_frequency": (config.train_frequency >= 1, "must be >= 1"),
        "hidden_sizes": (all(size >= 1 for size in config.hidden_sizes), "every layer needs >= 1 unit"),
        "loss": (config.loss in LOSSES, f"use one of {', '.join(LOSSES)}"),
        "reward_clip": (config.reward_clip is None or config.reward_clip > 0, "must be > 0 or null"),
    }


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
    the HER reference code). Table 5.4 lists no critic L2, and the HER reference has none: 0.

    As the HER reference (openai/baselines ``her``, which the thesis' HER follows) and unlike the
    thesis' DDPG: the actor's action penalty with ``action_l2 = 1``, and TD targets clipped to
    [-1/(1 - gamma), 0] (``clip_return``): the rewards are -1 or 0, so no return leaves that range,
    and without the clip Q drifts above 0 where relabelled rewards are mostly 0."""

    actor_hidden_sizes: list[int] = field(default_factory=lambda: [64, 64, 64])
    critic_hidden_sizes: list[int] = field(default_factory=lambda: [64, 64, 64])
    critic_action_layer: int = 1
    gamma: float = 0.98
    actor_learning_rate: float = 1e-3
    critic_l2: float = 0.0
    action_l2: float = 1.0
    clip_return: bool = setting(True, "clip TD targets to [-1/(1 - gamma), 0], the returns' range")
    output_init: float | None = None  # the HER reference keeps its framework's default init
    # The relabelled replay needs a whole episode.
    buffer_size: int = setting(100_000, "replay memory size, in transitions", low=("batch_size", "horizon"))
    # Goal tasks reward -1/0, not the sparse tasks' 0/1 this waits for.
    actor_waits_for_reward: bool = setting(
        False, "the actor takes no step until the replay holds a non-zero reward", choices=(False,)
    )
    # The reference's clip_obs: Fetch's stay within a few units, so this guards, it does not
    # change a run.
    raw_observation_clip: float | None = setting(
        200.0, "raw observations and goals clipped to [-c, c] before normalizing", low=0, low_open=True
    )
    # Goal replay (pnoise_cli/agents/goal_replay.py): "none" for DDPG; the "her" agent uses
    # "future" with replay_k = 4, i.e. a sampled transition is relabelled with probability
    # k / (k + 1) = 0.8 (the 4:1 ratio of Table 5.4).
    replay_strategy: str = setting(
        "none", "goal relabelling: HER's future or final, or none", choices=GOAL_REPLAY_STRATEGIES
    )
    replay_k: float = setting(4.0, "relabelled : stored goals ratio k (relabel with p = k/(k+1))", low=0)
    horizon: int = setting(50, "episode length T the replay's episode slots hold", low=1)
    # Rollouts (pnoise_cli/training/loop.py): parallel envs through gymnasium's vector envs.
    num_envs: int = setting(16, "parallel envs of a rollout (also --set envs.num)", low=1)
    vector_env: str = setting(
        "sync",
        "sync: envs in this process; async: one process each (also envs.mode)",
        choices=VECTOR_ENV_MODES,
    )

    def target_range(self) -> tuple[float, float] | None:
        """[-1/(1 - gamma), 0] with ``clip_return`` (the reference's clip_return; gamma = 1: no
        lower bound), else None."""
        if not self.clip_return:
            return None
        return (-1.0 / (1.0 - self.gamma) if self.gamma < 1 else -math.inf, 0.0)

    def check(self) -> None:
        super().check()
        check_settings(
            "agent",
            self,
            {
                "replay_strategy": (
                    self.replay_strategy in GOAL_REPLAY_STRATEGIES,
                    f"use one of {', '.join(GOAL_REPLAY_STRATEGIES)}",
                ),
                "replay_k": (self.replay_k >= 0, "the relabelling ratio k must be >= 0"),
                "horizon": (self.horizon >= 1, "must be >= 1"),
                "raw_observation_clip": (
                    self.raw_observation_clip is None or self.raw_observation_clip > 0,
                    "must be > 0 or null",
                ),
                "buffer_size": (
                    self.buffer_size >= max(self.batch_size, self.horizon),
                    "must be >= agent.batch_size and >= agent.horizon (one whole episode)",
                ),
                "num_envs": (self.num_envs >= 1, "a run needs >= 1 env"),
                "vector_env": (
                    self.vector_env in VECTOR_ENV_MODES,
                    f"use one of {', '.join(VECTOR_ENV_MODES)}",
                ),
            },
        )


@dataclass
class SparseDDPGConfig(DDPGConfig):
    """``ddpg`` on the sparse tasks: Table 5.3 without the critic's L2 (``critic_l2 = 0``).

    Table 5.3's L2 is added to the critic's loss (as in Lillicrap et al. and baselines' DDPG), so
    Adam sees its gradient lambda * w. Where no reward has been seen every TD target is ~0 and
    that gradient is all there is; Adam divides it by its own size and moves every hidden weight
    towards 0 by about the learning rate per update, whatever lambda is. Measured on
    SparseMountainCar (docs/results/continuous.md, "The emptied critic"): the hidden weights fall
    from 0.1-0.7 to ~1e-4 within 2 500 env steps, Q(s, a) no longer depends on s or a, the actor's
    gradient dQ/da is ~1e-8 and then exactly 0, and the actor stops moving, bit for bit, from
    28 000 steps on; its perturbed copies still reach the goal (25 % of episodes) while it never
    does. Without the L2 the same runs' noise-free policy reaches the goal on 2 of 3 seeds by
    100 000 steps (115 of 300 evaluation episodes, against 2), and every explorer learns more."""

    critic_l2: float = 0.0


@dataclass
class FetchDDPGConfig(GoalDDPGConfig):
    """``ddpg`` on Fetch (thesis 5.4's DDPG: the goal agent without relabelling). As the thesis'
    DDPG (5.3.2) it has no action penalty (``action_l2 = 0``); the return clip stays, since the
    rewards are still -1 / 0. Measured on FetchReach, DDPG + parameter noise at 150 000 steps,
    seeds 0-2 (docs/results/fetch.md): final success 0.2, 1.0, 0.7 with the penalty, 0.9, 1.0,
    1.0 without (the cost is measured, its mechanism is not). With HER (``her``) the penalty
    stays on, as in the reference, where Reach and Push learn with it."""

    action_l2: float = 0.0


@dataclass
class HERConfig(GoalDDPGConfig):
    """DDPG + Hindsight Experience Replay (Andrychowicz et al. 2017; thesis 2.3.4, 5.4): the
    "future" strategy with ratio 4:1, rewards recomputed with the env's ``compute_reward``."""

    replay_strategy: str = "future"


@dataclass
class HERBaselinesConfig(HERConfig):
    """HER with the update schedule of the HER reference (openai/baselines ``her``,
    experiment/config.py): every 100 transitions (a cycle of 2 episodes of 50 steps) 40 updates
    of batch 256, then one polyak step with polyak = 0.95 (tau = 0.05); buffer 10^6. The thesis'
    HER (Table 5.4) keeps 1 update of batch 128 per transition with tau = 1e-3 soft updates."""

    batch_size: int = 256
    buffer_size: int = 1_000_000
    train_frequency: int = 100
    gradient_steps_per_train: int = 40
    target_update: str = "cycle"
    tau: float = 0.05


@dataclass
class HERReferenceConfig(HERBaselinesConfig):
    """``her-baselines`` with the HER reference's networks too: 3 x 256 ReLU layers for actor and
    critic (openai/baselines ``her``, experiment/config.py: hidden 256, layers 3); LayerNorm, the
    action penalty and the return clip stay as in ``her``. With these networks and the
    reference's exploration (``AgentSpec.explorer_defaults``) FetchPush learns here, where Table
    5.4's 3 x 64 and 20 % / N(0, 0.1^2) stayed at the base rate for 300 000 steps
    (docs/results/fetch.md)."""

    actor_hidden_sizes: list[int] = field(default_factory=lambda: [256, 256, 256])
    critic_hidden_sizes: list[int] = field(default_factory=lambda: [256, 256, 256])
