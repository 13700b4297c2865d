"""How much memory a run will need, estimated from its resolved config before anything is
allocated, and the refusal (one line, exit 2) of a run that cannot fit in this machine.

A run's memory is dominated by what it preallocates: the replay memory (numpy arrays sized by
``agent.buffer_size`` at the agent's construction), the networks with their copies (target,
gradient, Adam's two moments, parameter noise's perturbed and measuring copies), the sampled
mini-batch with its activations, and the envs (the chain holds a table of its N thermometer
codes, N x N floats). ``np.zeros`` only reserves address space, so an oversized run would get far
(the chain at n = 10^9 took 11 GB) before dying with a traceback; this check refuses it first.

The estimate errs high: it counts every copy an agent or explorer keeps, and for the families
other than the chain it takes the largest observation and action of the family's listed envs
(``FAMILY_SHAPES``; ``tests/test_memory.py`` checks each listed env fits its family's bounds).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from itertools import pairwise
from pathlib import Path

from pnoise_cli.config.agents import (
    AtariDQNConfig,
    BootstrappedDQNConfig,
    DDPGConfig,
    DQNConfig,
    GoalDDPGConfig,
)
from pnoise_cli.config.run_config import RunConfig
from pnoise_cli.errors import UsageError

FLOAT = 4  # bytes of a float32, what replay memories and networks store
INT64 = 8
#: Copies of each network's parameters an agent holds: the weights, the target network, the
#: gradient and Adam's two moments.
AGENT_COPIES = 5
#: What one env instance holds, for the families without a size kwarg: measured 0.5 MB (Atari),
#: 0.6-1.2 MB (MuJoCo), 11 MB (Fetch); rounded up.
ENV_BYTES = 16_000_000
#: A worker process of an "async" vector env (one per env): Python, gymnasium, the simulator.
ASYNC_WORKER_BYTES = 100_000_000
#: The Atari preprocessing of thesis 5.2.1 (envs/atari.py): 4 stacked 84 x 84 uint8 frames.
ATARI_STACK, ATARI_SCREEN = 4, 84
#: The Nature CNN's convolutions (agents/cnn.py): (out channels, kernel, stride), and its output.
NATURE_CONVS = ((32, 8, 4), (64, 4, 2), (64, 3, 1))
NATURE_ACTIVATIONS = 32 * 20 * 20 + 64 * 9 * 9 + 64 * 7 * 7  # floats per frame stack
NATURE_OUTPUT = 64 * 7 * 7


@dataclass(frozen=True)
class EnvShape:
    """Upper bounds of what a family's envs give a run: floats per observation (without the
    goal), per goal, per action (1 for a discrete action: its index), and discrete actions."""

    obs: int
    action: int
    n_actions: int = 0
    goal: int = 0


#: The largest observation and action of each family's listed envs (the chain's depend on n).
FAMILY_SHAPES = {
    "dense": EnvShape(obs=17, action=6),  # HalfCheetah-v5, Walker2d-v5
    "sparse": EnvShape(obs=33, action=6),  # SparseSwimmerGather-v0; SparseHalfCheetah-v0
    "fetch": EnvShape(obs=25, action=4, goal=3),  # FetchPush/Slide/PickAndPlace-v4
    "atari": EnvShape(obs=ATARI_STACK * ATARI_SCREEN * ATARI_SCREEN, action=1, n_actions=18),
}


#: How the refusal names each part.
LABELS = {
    "replay": "the replay memory",
    "networks": "the networks",
    "batch": "the mini-batch",
    "envs": "the envs",
}


@dataclass(frozen=True)
class MemoryEstimate:
    """Bytes per part of a run, and for each the settings that size it."""

    parts: dict[str, int]
    settings: dict[str, str]

    @property
    def total(self) -> int:
        return sum(self.parts.values())

    @property
    def largest(self) -> str:
        return max(self.parts, key=lambda part: self.parts[part])


def env_shape(config: RunConfig, family: str) -> EnvShape:
    if family == "chain":
        # The thermometer code phi(s) of thesis 5.1.1: N floats; two actions.
        return EnvShape(obs=int(config.env.kwargs["n"]), action=1, n_actions=2)
    return FAMILY_SHAPES[family]


def hidden_params(widths: list[int], layer_norm: bool) -> int:
    """Parameters of the hidden blocks of eq. 4.5 between ``widths``: Linear, then a LayerNorm
    (gain and bias)."""
    return sum(a * b + b + (2 * b if layer_norm else 0) for a, b in pairwise(widths))


def mlp_params(widths: list[int], layer_norm: bool) -> int:
    """Parameters of an MLP: hidden blocks between ``widths[:-1]``, a linear output layer."""
    return hidden_params(widths[:-1], layer_norm) + widths[-2] * widths[-1] + widths[-1]


def format_bytes(count: int) -> str:
    for unit, size in (("TB", 10**12), ("GB", 10**9), ("MB", 10**6), ("kB", 10**3)):
        if count >= size:
            return f"{count / size:.3g} {unit}"
    return f"{count} B"


def _dqn(config: DQNConfig, shape: EnvShape, policy_copies: int) -> dict[str, int]:
    """DQN and Bootstrapped DQN: the flat ReplayBuffer (obs, next obs, an int64 action, reward,
    done; a mask per head for Bootstrapped DQN) and the MLP Q-network (K heads)."""
    heads = config.heads if isinstance(config, BootstrappedDQNConfig) else 1
    row = 2 * shape.obs * FLOAT + INT64 + 2 * FLOAT
    widths = [shape.obs, *config.hidden_sizes, shape.n_actions]
    if isinstance(config, BootstrappedDQNConfig):
        row += heads * FLOAT
        shared = min(config.shared_layers, len(config.hidden_sizes))
        # agents/networks.py MultiHeadMLP: a shared torso of hidden blocks, then K heads.
        params = hidden_params(widths[: shared + 1], config.layer_norm) + heads * mlp_params(
            widths[shared:], config.layer_norm
        )
    else:
        params = mlp_params(widths, config.layer_norm)
    activations = sum(widths) * heads
    return {
        "replay": config.buffer_size * row,
        "networks": params * FLOAT * (AGENT_COPIES + policy_copies),
        "batch": config.batch_size * (2 * row + 4 * activations * FLOAT),
    }


def _atari(config: AtariDQNConfig, shape: EnvShape, policy_copies: int) -> dict[str, int]:
    """The Atari DQN: the frame replay stores each 84 x 84 frame once, with its action, reward,
    done flag and valid flag (agents/frame_replay.py: 7.07 GB at 1M slots, docs/results/atari.md),
    and the Nature CNN."""
    frame = ATARI_SCREEN * ATARI_SCREEN
    channels, conv = ATARI_STACK, 0
    for out, kernel, _stride in NATURE_CONVS:
        conv += channels * out * kernel * kernel + out
        channels = out
    fc = mlp_params([NATURE_OUTPUT, *config.hidden_sizes, shape.n_actions], config.layer_norm)
    # A sampled batch: obs and next obs stacks as uint8, then as float32 on the device, and the
    # activations of the online and target networks forward and backward.
    per_sample = 2 * shape.obs * (1 + FLOAT) + 4 * (NATURE_ACTIVATIONS + sum(config.hidden_sizes)) * FLOAT
    return {
        "replay": config.buffer_size * (frame + INT64 + 2 * FLOAT + 1),
        "networks": (conv + fc) * FLOAT * (AGENT_COPIES + policy_copies),
        "batch": config.batch_size * per_sample,
    }


def _ddpg(config: DDPGConfig, shape: EnvShape, policy_copies: int) -> dict[str, int]:
    """DDPG (and the goal-based DDPG of the Fetch tasks): actor and critic, and the replay.

    The goal-based agents first build DDPG's flat ReplayBuffer (never written, but allocated),
    then the episode replay of agents/goal_replay.py: per transition obs, achieved goal, desired
    goal, action, reward, done, success, penalty. Both are counted: an allocation the machine cannot back
    fails outright even untouched."""
    obs = shape.obs + shape.goal  # the networks see observation || desired goal
    flat_row = 2 * obs * FLOAT + shape.action * FLOAT + 2 * FLOAT
    replay = config.buffer_size * flat_row
    if isinstance(config, GoalDDPGConfig):
        # buffer_size // T episode slots of T + 1 observations and achieved goals, T desired
        # goals, actions, rewards, dones, successes and penalties, and a length.
        t = config.horizon
        slot = ((t + 1) * (shape.obs + shape.goal) + t * (shape.goal + shape.action + 4)) * FLOAT + INT64
        replay += config.buffer_size // t * slot
    actor = mlp_params([obs, *config.actor_hidden_sizes, shape.action], config.layer_norm)
    critic_widths = [obs, *config.critic_hidden_sizes, 1]
    joins = min(max(config.critic_action_layer, 1), len(config.critic_hidden_sizes))
    critic = mlp_params(critic_widths, config.layer_norm) + shape.action * critic_widths[joins]
    activations = sum(critic_widths) + sum(config.actor_hidden_sizes) + shape.action
    return {
        "replay": replay,
        "networks": (actor * (AGENT_COPIES + policy_copies) + critic * AGENT_COPIES) * FLOAT,
        "batch": config.batch_size * (2 * flat_row + 4 * activations * FLOAT),
    }


def _envs(config: RunConfig, family: str) -> int:
    """K training envs, the evaluation env and one more the chain's solve rule builds."""
    k = int(getattr(config.agent, "num_envs", 1))
    if family == "chain":
        n = int(config.env.kwargs["n"])
        per_env = n * n * FLOAT  # envs/chain.py: the N x N table of thermometer codes
    else:
        per_env = ENV_BYTES
    workers = k * ASYNC_WORKER_BYTES if getattr(config.agent, "vector_env", "sync") == "async" else 0
    return (k + 2) * per_env + workers


def estimate(config: RunConfig, family: str, *, perturbs_policy: bool) -> MemoryEstimate:
    """The memory the run of ``config`` (on an env of ``family``) preallocates, by part.
    ``perturbs_policy``: the explorer keeps copies of the policy (parameter noise: a perturbed
    one per env and a measuring one)."""
    shape = env_shape(config, family)
    agent = config.agent
    k = int(getattr(agent, "num_envs", 1))
    policy_copies = k + 1 if perturbs_policy else 0
    buffer = f"agent.buffer_size={agent.buffer_size}"
    if isinstance(agent, AtariDQNConfig):
        parts = _atari(agent, shape, policy_copies)
        nets = "agent.hidden_sizes"
    elif isinstance(agent, DDPGConfig):
        parts = _ddpg(agent, shape, policy_copies)
        nets = "agent.actor_hidden_sizes, agent.critic_hidden_sizes"
    else:
        assert isinstance(agent, DQNConfig), type(agent)
        parts = _dqn(agent, shape, policy_copies)
        nets = "agent.hidden_sizes"
        if isinstance(agent, BootstrappedDQNConfig):  # each replay row keeps a mask entry per head
            nets += ", agent.heads"
            buffer += f" and agent.heads={agent.heads}"
    # Parameter noise measures its distance (eq. 4.8) on a batch of replay states of its own.
    distance_batch = int(getattr(config.explorer, "distance_batch_size", 0))
    batch = f"agent.batch_size={agent.batch_size}"
    if distance_batch:
        parts["batch"] += distance_batch * (parts["batch"] // max(agent.batch_size, 1))
        batch += f" and explorer.distance_batch_size={distance_batch}"
    parts["envs"] = _envs(config, family)
    sizes = "--env-kwarg n" if family == "chain" else ""
    envs = ", ".join(filter(None, [sizes, "agent.num_envs" if hasattr(agent, "num_envs") else ""]))
    settings = {
        "replay": buffer + (" (and the chain's n)" if family == "chain" else ""),
        "networks": nets,
        "batch": batch,
        "envs": envs or "the env",
    }
    return MemoryEstimate(parts, settings)


# -- what this machine has -----------------------------------------------------------------------


def _meminfo_available() -> int | None:
    """MemAvailable of /proc/meminfo (Linux): free memory plus what the kernel can reclaim."""
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:  # other POSIX systems: free physical pages
        return int(os.sysconf("SC_AVPHYS_PAGES")) * int(os.sysconf("SC_PAGE_SIZE"))
    except (OSError, ValueError, AttributeError):
        return None


def _cgroup_available() -> int | None:
    """What a container's memory limit (cgroup v2, else v1) leaves, or None without a limit."""
    for limit_file, usage_file in (
        ("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory.current"),
        ("/sys/fs/cgroup/memory/memory.limit_in_bytes", "/sys/fs/cgroup/memory/memory.usage_in_bytes"),
    ):
        try:
            limit_text = Path(limit_file).read_text().strip()
            if limit_text == "max":
                return None
            limit, usage = int(limit_text), int(Path(usage_file).read_text().strip())
        except (OSError, ValueError):
            continue
        # cgroup v1 reports "no limit" as a huge number (close to 2^63).
        return None if limit >= 1 << 60 else max(limit - usage, 0)
    return None


def available_memory() -> int | None:
    """Bytes this process can still use: the machine's available memory, or less where a
    container's limit says so; None where neither can be read (then nothing is refused)."""
    known = [value for value in (_meminfo_available(), _cgroup_available()) if value is not None]
    return min(known) if known else None


def check_memory(
    config: RunConfig, family: str, *, perturbs_policy: bool, available: int | None = None
) -> MemoryEstimate:
    """Refuse (UsageError, one line) a run whose estimate exceeds ``available`` (default: what
    this machine has now); return the estimate."""
    run = estimate(config, family, perturbs_policy=perturbs_policy)
    if available is None:
        available = available_memory()
    if available is None or run.total <= available:
        return run
    shown = ", ".join(f"{part} {format_bytes(size)}" for part, size in run.parts.items() if size)
    largest = run.largest
    raise UsageError(
        f"this run needs about {format_bytes(run.total)} of memory but {format_bytes(available)} is "
        f"available here; most of it is {LABELS[largest]} ({format_bytes(run.parts[largest])}), sized "
        f"by {run.settings[largest]}: lower that (all parts: {shown})"
    )
