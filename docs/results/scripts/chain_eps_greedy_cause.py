"""Why DQN with eps-greedy solves chains with N > 20 here (issue 29): network initialization,
observation encoding and the reference DQN's other defaults, measured.

The thesis (5.1.2) has eps-greedy solve no chain with N > 20; our full-range run solved 37 of
240. The notes of that run (docs/results/chain.md, since removed) suspected the thermometer code
phi(s_n) = 1{x <= n}: a Q-network that prefers "right" in the states it has seen also prefers it
in the longer codes it has not, and the untrained greedy policy is sometimes optimal. The
thesis' code (openai/baselines' deepq, ``models._mlp``) builds the MLP with
tf.contrib.layers.fully_connected and layer_norm, whose defaults are Glorot-uniform weights,
zero biases, LayerNorm gain 1 and shift 0; ours is PyTorch's default (kaiming-uniform a =
sqrt(5) weights, uniform +-1/sqrt(fan_in) biases).
Variants of a ``dqn`` chain run (``VARIANTS``), everything else the registry's chain defaults
(thesis 5.1.1):

- ``torch``: the run as ``pnoise train`` makes it (PyTorch init, thermometer code);
- ``tf``: the same run, its Q-network re-initialized TensorFlow's way before training, from a
  generator seeded with the run's own torch-init seed (target network copied from it);
- ``onehot``: PyTorch init, the observation one-hot (1{x = n}) instead of the thermometer;
- the defaults of baselines' deepq (commit 8822518) that ours lacks, one at a time:
  ``huber`` (``--set agent.loss=huber``), ``double`` (double Q-learning's target), ``clip``
  (each gradient tensor clipped to norm 10), ``timeterm`` (``--set
  agent.truncation_is_terminal=true``: the time limit cuts the TD target, as deepq's ``done``),
  ``stepeps`` (eps annealed per step over 100 (N + 9) steps, deepq's LinearSchedule over
  timesteps, instead of per episode); and ``reference``: tf init, huber, double, clip and
  timeterm together;
- deepq.learn's schedule defaults, where the thesis states other values: ``eps002`` (final eps
  0.02 instead of 0.1) and ``deepqsched`` (final eps 0.02, the first gradient step after 1000
  env steps instead of 5 episodes, the target copied every 500 steps instead of 100);
  ``deepqhyper`` (gamma 1.0, a buffer of 50 000 and learning rate 5e-4, deepq.learn's defaults,
  instead of the thesis' 0.999, 100 000 and 1e-3); and ``deepq``: every one of these at once
  (reference, deepqsched and deepqhyper).

``train --explorer param`` runs a variant with parameter noise instead (tag cause-VARIANT-param),
to check that the thesis' other rows still behave under it.

Nothing in the package changes. The one-hot code goes in through ``Trainer``'s ``env_factory``
(the loop's hook for its envs); the training env is also wrapped to record the furthest state
training has reached. The loop has no hook for the agent: the TF init is applied in place to
the agent ``Trainer`` built, before ``run()``, when no gradient step has been taken and the
optimizer has no state yet (the parameters are views into the agent's flat buffer, so that
buffer is what changes). Double Q replaces the target network's forward on that agent (see
``use_double_q``), the clip wraps its optimizer's step (``clip_gradients``). A ``Trainer``
subclass adds, after each training episode's evaluation, the greedy action in every state of
the chain, stored as metrics ``cause.*``; it changes nothing the run does (forward passes only,
no random draws).

Commands (each prints its numbers; train skips runs the database already has):

    python docs/results/scripts/chain_eps_greedy_cause.py init
        [--lengths 21-100] [--seeds 30]
    nice -n 10 python docs/results/scripts/chain_eps_greedy_cause.py train --db /tmp/cause.db
        [--variants torch,tf,onehot] [--explorer eps-greedy|param] [--lengths 30,50] [--seeds 5]
        [--cpu-budget SECONDS]
    python docs/results/scripts/chain_eps_greedy_cause.py summary --db /tmp/cause.db [--db ...]
        [--baseline SOLVED/RUNS]

``init`` builds, for every N and seed, the initial Q-network exactly as a run of ``dqn`` +
``eps-greedy`` seed s builds it (``registry.build_agent``: torch seeded with the run's torch-init
seed), applies the variant's init, and rolls out its greedy policy on the chain in each
encoding: the share of networks whose greedy policy is optimal, and, for the thermometer and
one-hot codes, how often a network that prefers right in states 2..k prefers it in every
longer state k+1..N (pooled over N and seeds).

``summary`` prints, per variant and N, ``pnoise compare --format json``'s solved k/n and
solved_from_start; each variant's solved runs pooled over N with a Clopper-Pearson 95 %
interval and Fisher's exact test against the torch eps-greedy runs at the same N (those in the
databases, else ``--baseline``); then per run: solved, episodes to solve, solved from the start (its first
100 evaluations optimal), the first training episode (0-based) that reached s_N and its eps,
and what the greedy policy was at the evaluation just before it: the furthest state reached
so far (k) and whether it preferred right in every state 2..k and in every unseen state
k+1..N, the furthest state reached after 100 episodes (eps = 0.1), and the gradients clipped;
and, pooled over every evaluation while s_N was unreached, how often "right in 2..k" came with
"right in k+1..N". The numbers and what they say: docs/results/chain_eps_greedy_cause.md.
"""

from __future__ import annotations

import argparse
import json
import math
import sqlite3
import subprocess
import sys
import time
from collections import defaultdict
from collections.abc import Generator
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from torch import nn

ROOT = Path(__file__).resolve().parents[3]
sys.path.insert(0, str(ROOT))

from envs.chain import RIGHT, optimal_return  # noqa: E402
from pnoise_cli.agents.base import Agent  # noqa: E402
from pnoise_cli.agents.dqn import DQNAgent  # noqa: E402
from pnoise_cli.agents.networks import MLP  # noqa: E402
from pnoise_cli.config.run_config import RunConfig  # noqa: E402
from pnoise_cli.registry import build_agent, make_env, resolve_config  # noqa: E402
from pnoise_cli.seeding import Seeds  # noqa: E402
from pnoise_cli.training.loop import Trainer  # noqa: E402
from pnoise_cli.training.vector_env import num_envs_of  # noqa: E402


@dataclass(frozen=True)
class Variant:
    """One way to run the chain DQN: the initialization, the encoding, ``--set`` overrides of
    settings the package has, and the reference code's pieces it has not (injected here)."""

    init: str = "torch"
    encoding: str = "thermometer"
    #: ``--set`` overrides of agent settings.
    agent_overrides: tuple[tuple[str, Any], ...] = ()
    #: eps annealed per env step over 100 (N + 9) steps (baselines' LinearSchedule over
    #: timesteps) instead of once per episode over 100 episodes; eps-greedy only.
    step_eps: bool = False
    #: Double Q-learning's target (baselines build_train's default double_q=True).
    double_q: bool = False
    #: Clip each parameter's gradient to this L2 norm before Adam (baselines simple.learn's
    #: grad_norm_clipping=10 through tf_util.minimize_and_clip: one clip_by_norm per variable).
    clip_norm: float | None = None


HUBER = ("agent.loss", "huber")
TIME_LIMIT_TERMINAL = ("agent.truncation_is_terminal", True)
# deepq.learn's schedule defaults at 8822518 where the thesis (5.1.1) states its own: the final
# eps (exploration_final_eps=0.02; thesis 0.1), the first gradient step (learning_starts=1000
# steps; thesis: after 5 episodes) and the target copy (target_network_update_freq=500; thesis
# 100). Whether the unreleased chain script kept them is not known.
FINAL_EPS = ("explorer.eps_end", 0.02)
DEEPQ_SCHEDULE = (
    FINAL_EPS,
    ("agent.learning_starts_episodes", 0),
    ("agent.learning_starts_steps", 1000),
    ("agent.target_update_interval", 500),
)
# deepq.learn's remaining defaults at 8822518 where the thesis (5.1.1) states other values:
# gamma=1.0 (thesis 0.999), buffer_size=50000 (thesis 100 000), lr=5e-4 (thesis 1e-3).
DEEPQ_HYPER = (
    ("agent.gamma", 1.0),
    ("agent.buffer_size", 50_000),
    ("agent.learning_rate", 5e-4),
)
VARIANTS = {
    "torch": Variant(),
    "tf": Variant(init="tf"),
    "onehot": Variant(encoding="onehot"),
    "huber": Variant(agent_overrides=(HUBER,)),
    "double": Variant(double_q=True),
    "clip": Variant(clip_norm=10.0),
    "timeterm": Variant(agent_overrides=(TIME_LIMIT_TERMINAL,)),
    "stepeps": Variant(step_eps=True),
    "eps002": Variant(agent_overrides=(FINAL_EPS,)),
    "deepqsched": Variant(agent_overrides=DEEPQ_SCHEDULE),
    # Everything of baselines' deepq at 8822518 that differs from our chain DQN, at once.
    "reference": Variant(
        init="tf", agent_overrides=(HUBER, TIME_LIMIT_TERMINAL), double_q=True, clip_norm=10.0
    ),
    "deepqhyper": Variant(agent_overrides=DEEPQ_HYPER),
    # A run with every default of deepq.learn and build_train at 8822518: reference, deepqsched
    # and deepqhyper together (eps still annealed per episode; stepeps is the per-step one).
    "deepq": Variant(
        init="tf",
        agent_overrides=(HUBER, TIME_LIMIT_TERMINAL, *DEEPQ_SCHEDULE, *DEEPQ_HYPER),
        double_q=True,
        clip_norm=10.0,
    ),
}
EXPLORERS = ("eps-greedy", "param")
TAG = "cause-{}"


def tag_of(variant: str, explorer: str) -> str:
    """eps-greedy runs keep the tag they had before ``param`` runs came in."""
    return TAG.format(variant) + ("" if explorer == "eps-greedy" else f"-{explorer}")


def parse_tag(tag: str) -> tuple[str, str]:
    """(variant, explorer) of a run's tag."""
    name = tag.removeprefix("cause-")
    for explorer in EXPLORERS[1:]:
        if name.endswith(f"-{explorer}"):
            return name.removesuffix(f"-{explorer}"), explorer
    return name, "eps-greedy"


#: The prefixes ("right in states 2..k") the init table conditions on.
PREFIXES = (2, 3, 5, 10, 20)
#: The ranges of N the init table is broken down by.
RANGES = ((21, 30), (31, 50), (51, 100))
#: The summary's generalization table: evaluations with at least this many unseen states.
UNSEEN = (1, 2, 5)


# -- the variants' pieces ----------------------------------------------------------------------


class OneHot(gym.ObservationWrapper):
    """The chain's observation as a one-hot code 1{x = n} (the thermometer's sum is n)."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        n = int(env.observation_space.shape[0])
        self.observation_space = gym.spaces.Box(0.0, 1.0, shape=(n,), dtype=np.float32)
        self._eye = np.eye(n, dtype=np.float32)

    def observation(self, observation: np.ndarray) -> np.ndarray:
        return self._eye[round(float(observation.sum())) - 1].copy()


class FurthestState(gym.Wrapper):
    """Records the furthest state any episode of this env has reached (the start is s_2)."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.furthest = 2

    def step(self, action: Any) -> Any:
        out = self.env.step(action)
        self.furthest = max(self.furthest, int(out[4]["state"]))
        return out


def codes(n: int, encoding: str) -> torch.Tensor:
    """Row k - 1: the observation of s_k."""
    table = np.tril(np.ones((n, n), np.float32)) if encoding == "thermometer" else np.eye(n, dtype=np.float32)
    return torch.as_tensor(table)


@torch.no_grad()
def tf_init(agent: Agent, seed: int) -> None:
    """TensorFlow's defaults for baselines' deepq MLP (fully_connected: Glorot-uniform weights,
    zero biases; layer_norm: gain 1, shift 0), in place; the target network copies it."""
    generator = torch.Generator().manual_seed(seed)
    for module in agent.q_net.modules():
        if isinstance(module, nn.Linear):
            nn.init.xavier_uniform_(module.weight, generator=generator)
            module.bias.zero_()
        elif isinstance(module, nn.LayerNorm):
            module.weight.fill_(1.0)
            module.bias.zero_()
    agent.target_net.load_state_dict(agent.q_net.state_dict())


def apply_init(agent: Agent, init: str, seeds: Seeds) -> None:
    if init == "tf":
        tf_init(agent, seeds.torch_init)


def chain_config(n: int, seed: int, variant: str = "torch", explorer: str = "eps-greedy") -> RunConfig:
    # Resume checkpoints off: result-neutral (not in the config hash), and none is needed here.
    overrides: dict[str, Any] = {
        "protocol.checkpoint_every_steps": 0,
        **dict(VARIANTS[variant].agent_overrides),
    }
    if VARIANTS[variant].step_eps:
        # Every chain episode lasts the horizon N + 9, so 100 episodes are 100 (N + 9) steps.
        overrides |= {"explorer.anneal_unit": "steps", "explorer.anneal_length": 100 * (n + 9)}
    return resolve_config("dqn", explorer, "Chain-v0", {"n": n}, seed, overrides)


def use_double_q(agent: Agent) -> None:
    """Double Q-learning's TD target, r + gamma Q_target(s', argmax_a Q(s', a)) (van Hasselt et
    al. 2016; baselines build_train with double_q=True). The flat update takes its target as
    ``target_net.fast_forward(s').max(dim=1)``: the target network's forward is replaced, on
    this agent only, by one whose every column is the target's value of the online network's
    greedy action, so that max is the double-Q value."""
    assert isinstance(agent, DQNAgent) and agent.flat_update, "the chain DQN has the flat update"
    online, target = agent.flat_q_net, agent.target_net
    assert isinstance(target, MLP)
    plain = target.fast_forward

    def double_q_values(x: torch.Tensor) -> torch.Tensor:
        values = plain(x)
        chosen = values.gather(1, online.fast_forward(x).argmax(dim=1, keepdim=True))
        return chosen.expand_as(values)

    target.fast_forward = double_q_values  # type: ignore[method-assign]


def clip_gradients(agent: Agent, clip_norm: float, clipped: list[int]) -> None:
    """Before each Adam step, scale every parameter's gradient to L2 norm <= ``clip_norm``
    (tf.clip_by_norm per variable, as baselines' minimize_and_clip); ``clipped[0]`` counts the
    clipped tensors. The gradients are views into the flat buffer FlatAdam reads (asserted)."""
    assert isinstance(agent, DQNAgent) and agent.flat_update, "the chain DQN has the flat update"
    params = list(agent.q_net.parameters())
    buffer = agent._grad.untyped_storage().data_ptr()
    assert all(p.grad is not None and p.grad.untyped_storage().data_ptr() == buffer for p in params)
    step = agent.optimizer.step

    @torch.no_grad()
    def clipped_step() -> None:
        for p in params:
            assert p.grad is not None
            norm = float(p.grad.norm())
            if norm > clip_norm:
                p.grad.mul_(clip_norm / norm)
                clipped[0] += 1
        step()

    agent.optimizer.step = clipped_step  # type: ignore[method-assign]


@torch.no_grad()
def prefers_right(agent: Agent, table: torch.Tensor) -> np.ndarray:
    """Element k - 1: whether the greedy action in s_k is right (argmax, ties to left as
    ``act_with``'s argmax has them)."""
    return (agent.q_net(table).argmax(dim=1) == RIGHT).numpy()


def greedy_return(agent: Agent, env: gym.Env) -> float:
    """One noise-free rollout as the loop's evaluation does it (``agent.eval_action``)."""
    obs, _ = env.reset()
    total, done = 0.0, False
    while not done:
        obs, reward, terminated, truncated, _ = env.step(agent.eval_action(obs))
        total += float(reward)
        done = terminated or truncated
    return total


# -- init: the initial networks -----------------------------------------------------------------


def initial_networks(lengths: list[int], seeds: int) -> None:
    torch.set_num_threads(1)
    optimal: dict[tuple[str, str], list[bool]] = defaultdict(list)
    # (init, encoding, k) -> [networks right in 2..k, of those right in k+1..N]
    prefix: dict[tuple[str, str, int], list[int]] = defaultdict(lambda: [0, 0])
    # (init, encoding) -> P(right) per state 2..N, pooled
    right_share: dict[tuple[str, str], list[float]] = defaultdict(list)
    by_length: dict[tuple[str, str, int], list[bool]] = defaultdict(list)
    for n in lengths:
        best = optimal_return(n)
        for seed in range(seeds):
            config = chain_config(n, seed)
            for init in ("torch", "tf"):
                run_seeds = Seeds.from_seed(seed)
                # As Trainer: the agent is built from the evaluation env (index K).
                env = make_env(config, evaluation=True)
                agent = build_agent(config, env, run_seeds)
                apply_init(agent, init, run_seeds)
                for encoding in ("thermometer", "onehot"):
                    right = prefers_right(agent, codes(n, encoding))[1:]  # states 2..N
                    rollout_env = OneHot(make_env(config, evaluation=True)) if encoding == "onehot" else env
                    is_optimal = math.isclose(greedy_return(agent, rollout_env), best)
                    assert is_optimal == bool(right.all()), (n, seed, init, encoding)
                    optimal[init, encoding].append(is_optimal)
                    by_length[init, encoding, n].append(is_optimal)
                    right_share[init, encoding].append(float(right.mean()))
                    for k in PREFIXES:
                        if k < n and right[: k - 1].all():
                            prefix[init, encoding, k][0] += 1
                            prefix[init, encoding, k][1] += int(right[k - 1 :].all())
    print(f"Initial Q-networks of dqn + eps-greedy, N = {lengths[0]}..{lengths[-1]}, seeds 0..{seeds - 1}")
    print("(greedy policy optimal = prefers right in every state 2..N)\n")
    print("| init | encoding | greedy optimal | share | mean share of states 2..N preferring right |")
    print("|---|---|---:|---:|---:|")
    for (init, encoding), flags in optimal.items():
        share = np.mean(right_share[init, encoding])
        print(f"| {init} | {encoding} | {sum(flags)}/{len(flags)} | {np.mean(flags):.3f} | {share:.3f} |")
    print("\nGreedy optimal by chain length:\n")
    print("| N | " + " | ".join(f"{i} {e}" for i, e in optimal) + " |")
    print("|---|" + "---:|" * len(optimal))
    for low, high in RANGES:
        cells = []
        for init, encoding in optimal:
            flags = [f for n in lengths if low <= n <= high for f in by_length[init, encoding, n]]
            cells.append(f"{sum(flags)}/{len(flags)}" if flags else "-")
        if any(cell != "-" for cell in cells):
            print(f"| {low}..{high} | " + " | ".join(cells) + " |")
    print("\nOf the networks preferring right in every state 2..k, how many prefer it in every")
    print("state k+1..N too (pooled over N and seeds):\n")
    print("| k | " + " | ".join(f"{i} {e}" for i, e in optimal) + " |")
    print("|---:|" + "---:|" * len(optimal))
    for k in PREFIXES:
        cells = []
        for init, encoding in optimal:
            given, also = prefix[init, encoding, k]
            cells.append(f"{also}/{given}" + (f" ({also / given:.2f})" if given else ""))
        print(f"| {k} | " + " | ".join(cells) + " |")


# -- train: the runs ----------------------------------------------------------------------------


def chain_env(
    config: RunConfig, encoding: str, furthest: list[FurthestState], index: int, render: bool
) -> gym.Env:
    """``Trainer``'s env factory: env ``index`` (training 0..K-1, evaluation K) in the encoding;
    the training env records the furthest state reached."""
    env = make_env(config, render=render, evaluation=index >= num_envs_of(config))
    if encoding == "onehot":
        env = OneHot(env)
    if index < num_envs_of(config):
        tracked = FurthestState(env)
        furthest.append(tracked)
        return tracked
    return env


class CauseTrainer(Trainer):
    """A chain run of one variant; after each training episode's evaluation it stores, as
    metrics at that step, the furthest state training has reached (``cause.k``), whether the
    greedy policy prefers right in every state 2..k (``cause.right_seen``) and in every state
    k+1..N (``cause.right_unseen``, only while k < N), and the training episodes so far."""

    def __init__(self, config: RunConfig, db: Any, variant: str) -> None:
        v = VARIANTS[variant]
        self._furthest: list[FurthestState] = []
        factory = partial(chain_env, config, v.encoding, self._furthest)
        tag = tag_of(variant, config.explorer_name)
        super().__init__(config, db, tag=tag, show_progress=False, env_factory=factory)
        apply_init(self.agent, v.init, self.seeds)
        if v.double_q:
            use_double_q(self.agent)
        self.clipped = [0]
        self._clips = v.clip_norm is not None
        if v.clip_norm is not None:
            clip_gradients(self.agent, v.clip_norm, self.clipped)
        self._codes = codes(int(config.env.kwargs["n"]), v.encoding)

    def evaluate_after_episode(self) -> Generator[Any, Any, list[bool]]:
        flags = yield from super().evaluate_after_episode()
        right = prefers_right(self.agent, self._codes)
        k = max(tracked.furthest for tracked in self._furthest)
        step = self.global_step
        self.run_record.add_metric(step, "cause.episodes", self.train_episodes)
        self.run_record.add_metric(step, "cause.k", k)
        self.run_record.add_metric(step, "cause.right_seen", float(right[1:k].all()))
        if k < len(right):
            self.run_record.add_metric(step, "cause.right_unseen", float(right[k:].all()))
        if self._clips:
            self.run_record.add_metric(step, "cause.clipped", self.clipped[0])
        return flags


def stored(db_path: str) -> set[tuple[str, int, int]]:
    if not Path(db_path).exists():
        return set()
    con = sqlite3.connect(f"file:{db_path}?mode=ro", uri=True)
    rows = con.execute("SELECT tag, env_kwargs, seed FROM runs WHERE status = 'finished'").fetchall()
    con.close()
    return {(tag, int(json.loads(kwargs)["n"]), int(seed)) for tag, kwargs, seed in rows}


def train(
    db_path: str, variants: list[str], explorer: str, lengths: list[int], seeds: int, cpu_budget: float
) -> None:
    from storage.db import open_database

    done = stored(db_path)
    spent = 0.0
    for n in lengths:
        for variant in variants:
            for seed in range(seeds):
                if (tag_of(variant, explorer), n, seed) in done:
                    continue
                if spent >= cpu_budget:
                    print(
                        f"CPU budget of {cpu_budget:.0f} s spent; stopping before {variant} N={n} seed {seed}"
                    )
                    return
                started = time.process_time()
                with open_database(db_path) as db:
                    trainer = CauseTrainer(chain_config(n, seed, variant, explorer), db, variant)
                    result = trainer.run()
                used = time.process_time() - started
                spent += used
                outcome = f"solved in {result.episodes_to_solve}" if result.solved else "not solved"
                clipped = f", {trainer.clipped[0]} gradients clipped" if VARIANTS[variant].clip_norm else ""
                print(
                    f"{tag_of(variant, explorer)} N={n} seed {seed}: {outcome} ({result.train_episodes}"
                    f" episodes, {result.total_steps} steps{clipped}, {used:.0f} s CPU;"
                    f" {spent:.0f} s so far)",
                    flush=True,
                )


# -- summary ------------------------------------------------------------------------------------


def compare_json(db_path: str, tag: str, n: int) -> dict[str, Any] | None:
    command = [
        sys.executable,
        "-m",
        "pnoise_cli",
        "compare",
        "--db",
        db_path,
        "--tag",
        tag,
        "--env",
        f"Chain-v0(n={n})",
        "--format",
        "json",
    ]
    out = subprocess.run(command, capture_output=True, text=True, check=True, cwd=ROOT).stdout
    rows = json.loads(out)
    assert len(rows) <= 1, rows  # one setting per variant and N
    return rows[0] if rows else None


def label(variant: str, explorer: str) -> str:
    return variant if explorer == "eps-greedy" else f"{variant} ({explorer})"


def order(variant: str, explorer: str) -> tuple[int, int]:
    return EXPLORERS.index(explorer), list(VARIANTS).index(variant)


def parse_count(text: str) -> tuple[int, int]:
    solved, _, runs = text.partition("/")
    return int(solved), int(runs)


#: (variant, explorer) -> N -> [solved, runs].
Counts = dict[tuple[str, str], dict[int, list[int]]]


def solved_test(counts: Counts, baseline: tuple[int, int] | None) -> None:
    """Each variant's solved runs, pooled over its N, with a Clopper-Pearson 95 % interval and
    Fisher's exact test (two-sided) against the eps-greedy torch runs at the same N (pooled over
    the variant's N; ``baseline`` where the databases have no torch run at one of them)."""
    from scipy.stats import binomtest, fisher_exact  # type: ignore[import-untyped]

    torch_at = counts.get(("torch", "eps-greedy"), {})
    print("\nSolved, pooled over N, against the torch eps-greedy runs at the same N:\n")
    print(
        "| variant | N | solved | 95 % CI (Clopper-Pearson) | torch at the same N"
        " | Fisher exact p (two-sided) |"
    )
    print("|---|---|---:|---|---:|---:|")
    for (variant, explorer), per_n in sorted(counts.items(), key=lambda c: order(*c[0])):
        solved, runs = (sum(c[i] for c in per_n.values()) for i in (0, 1))
        low, high = binomtest(solved, runs).proportion_ci(0.95, method="exact")
        if all(n in torch_at for n in per_n):
            base: tuple[int, int] | None = (
                sum(torch_at[n][0] for n in per_n),
                sum(torch_at[n][1] for n in per_n),
            )
        else:
            base = baseline
        p = float("nan")
        if base is not None and explorer == "eps-greedy":
            p = fisher_exact([[solved, runs - solved], [base[0], base[1] - base[0]]]).pvalue
        shown = "-" if math.isnan(p) else f"{p:.2f}"
        lengths = ", ".join(str(n) for n in sorted(per_n))
        base_text = "-" if base is None else f"{base[0]}/{base[1]}"
        print(
            f"| {label(variant, explorer)} | {lengths} | {solved}/{runs} | [{low:.2f}, {high:.2f}] |"
            f" {base_text} | {shown} |"
        )


#: A finished run of the cause databases: (database, (id, tag, env_kwargs, seed, solved,
#: episodes_to_solve, train_episodes)).
Run = tuple[str, tuple[Any, ...]]


def finished_runs(db_paths: list[str]) -> list[Run]:
    runs: list[Run] = []
    for db_path in db_paths:
        con = sqlite3.connect(f"file:{db_path}?mode=ro", uri=True)
        rows = con.execute(
            "SELECT id, tag, env_kwargs, seed, solved, episodes_to_solve, train_episodes FROM runs"
            " WHERE status = 'finished' AND tag LIKE 'cause-%' ORDER BY tag, id"
        ).fetchall()
        con.close()
        runs += [(db_path, row) for row in rows]
    return runs


def compare_table(runs: list[Run]) -> Counts:
    """Prints ``pnoise compare``'s solved counts per variant and N; returns them (Counts)."""
    cells = sorted({(db, tag, int(json.loads(kw)["n"])) for db, (_, tag, kw, *_) in runs})
    print("pnoise compare --db DB --tag TAG --env 'Chain-v0(n=N)' --format json")
    print("(TAG: cause-VARIANT for eps-greedy, cause-VARIANT-param for parameter noise):\n")
    print("| variant | N | solved | solved from start | median episodes to solve (unsolved at cap) |")
    print("|---|---:|---:|---:|---:|")
    counts: Counts = defaultdict(dict)
    for db_path, tag, n in sorted(cells, key=lambda c: (order(*parse_tag(c[1])), c[2])):
        row = compare_json(db_path, tag, n)
        if row is None:
            continue
        cell = counts[parse_tag(tag)].setdefault(n, [0, 0])
        cell[0] += row["solved_runs"]
        cell[1] += row["runs"]
        median = row["episodes_to_solve_median"]
        at_cap = f" ({row['unsolved_at_cap']} at cap)" if row["unsolved_at_cap"] else ""
        print(
            f"| {label(*parse_tag(tag))} | {n} | {row['solved_runs']}/{row['runs']} |"
            f" {row['solved_from_start']} | {median:g}{at_cap} |"
        )
    return counts


def run_table(runs: list[Run]) -> dict[tuple[str, int], list[int]]:
    """Prints one row per run; returns the pooled generalization counts of the eps-greedy runs:
    (variant, at least u unseen states) -> [evaluations right in 2..k, of those right in k+1..N]."""
    print("\nPer run (episodes 0-based; k: furthest state training had reached at the evaluation")
    print("before the first training episode that reached s_N; right 2..k / k+1..N: the greedy")
    print("policy there; k after 100 episodes: the furthest state when eps reached 0.1; clipped:")
    print("gradient tensors clipped, for the variants that clip):\n")
    print(
        "| variant | N | seed | solved | episodes to solve | from start | first train ep. at s_N | eps then"
        " | k | right 2..k | right k+1..N | k after 100 episodes | clipped |"
    )
    print("|---|---:|---:|---|---:|---|---:|---:|---:|---|---|---:|---:|")
    pooled: dict[tuple[str, int], list[int]] = defaultdict(lambda: [0, 0])
    connections: dict[str, sqlite3.Connection] = {}
    for db_path, (run_id, tag, kwargs, seed, solved, to_solve, _episodes) in sorted(
        runs, key=lambda r: (order(*parse_tag(r[1][1])), json.loads(r[1][2])["n"], r[1][3])
    ):
        if db_path not in connections:
            connections[db_path] = sqlite3.connect(f"file:{db_path}?mode=ro", uri=True)
        con = connections[db_path]
        variant, explorer = parse_tag(tag)
        n = int(json.loads(kwargs)["n"])
        failed = con.execute(
            "SELECT MIN(\"index\") FROM episodes WHERE run_id = ? AND phase = 'eval'"
            " AND evaluation_id IS NULL AND NOT solved",
            (run_id,),
        ).fetchone()[0]
        from_start = bool(solved) and (failed is None or failed >= to_solve)
        first = con.execute(
            'SELECT "index", epsilon FROM episodes WHERE run_id = ? AND phase = \'train\' AND "return" >= 1'
            ' ORDER BY "index" LIMIT 1',
            (run_id,),
        ).fetchone()
        metrics: dict[int, dict[str, float]] = defaultdict(dict)
        for step, key, value in con.execute(
            "SELECT step, key, value FROM metrics WHERE run_id = ? AND key LIKE 'cause.%'", (run_id,)
        ):
            metrics[step][key.removeprefix("cause.")] = value
        by_episode = {int(m["episodes"]): m for m in metrics.values()}
        if explorer == "eps-greedy":
            pool_generalization(pooled, variant, n, by_episode)
        k_100 = by_episode.get(100, {}).get("k")
        k = seen = unseen = "-"
        if first is not None and first[0] > 0 and first[0] in by_episode:
            before = by_episode[first[0]]  # the evaluation after episode first - 1 (counted: first)
            k = str(int(before["k"]))
            seen = "yes" if before["right_seen"] else "no"
            unseen = "yes" if before.get("right_unseen") else "no"
        eps_then = "-" if first is None or first[1] is None else f"{first[1]:.2f}"
        last = by_episode[max(by_episode)] if by_episode else {}
        clipped = str(int(last["clipped"])) if "clipped" in last else "-"
        print(
            f"| {label(variant, explorer)} | {n} | {seed} | {'yes' if solved else 'no'} |"
            f" {to_solve if solved else '-'} | {'yes' if from_start else ('no' if solved else '-')} | "
            f"{first[0] if first else '-'} | {eps_then} | "
            f"{k} | {seen} | {unseen} | {'-' if k_100 is None else int(k_100)} | {clipped} |"
        )
    for con in connections.values():
        con.close()
    return pooled


def pool_generalization(
    pooled: dict[tuple[str, int], list[int]], variant: str, n: int, by_episode: dict[int, dict[str, float]]
) -> None:
    for m in by_episode.values():
        if "right_unseen" in m and m["right_seen"]:
            for unseen_at_least in UNSEEN:
                if n - m["k"] >= unseen_at_least:
                    pooled[variant, unseen_at_least][0] += 1
                    pooled[variant, unseen_at_least][1] += int(m["right_unseen"])


def generalization_table(pooled: dict[tuple[str, int], list[int]]) -> None:
    print("\nEvaluations after a training episode while s_N was unreached (k < N), pooled over the")
    print("eps-greedy runs of each variant: greedy right in every seen state 2..k, and of those also")
    print("right in every unseen state k+1..N, by the number of unseen states N - k:\n")
    print("| variant | " + " | ".join(f"N - k >= {u}" for u in UNSEEN) + " |")
    print("|---|" + "---:|" * len(UNSEEN))
    for variant in VARIANTS:
        cells = []
        for unseen_at_least in UNSEEN:
            given, also = pooled[variant, unseen_at_least]
            cells.append(f"{also}/{given}" + (f" ({also / given:.2f})" if given else ""))
        if any(pooled[variant, u][0] for u in UNSEEN):
            print(f"| {variant} | " + " | ".join(cells) + " |")


def summary(db_paths: list[str], baseline_text: str | None) -> None:
    runs = finished_runs(db_paths)
    counts = compare_table(runs)
    if ("torch", "eps-greedy") in counts or baseline_text is not None:
        solved_test(counts, None if baseline_text is None else parse_count(baseline_text))
    generalization_table(run_table(runs))


def parse_lengths(text: str) -> list[int]:
    out: list[int] = []
    for part in text.split(","):
        low, _, high = part.partition("-")
        out += list(range(int(low), int(high or low) + 1))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    sub = parser.add_subparsers(dest="command", required=True)
    init = sub.add_parser("init")
    init.add_argument("--lengths", default="21-100")
    init.add_argument("--seeds", type=int, default=30)
    tr = sub.add_parser("train")
    tr.add_argument("--db", required=True)
    tr.add_argument("--variants", default="torch,tf,onehot")
    tr.add_argument("--explorer", default="eps-greedy", choices=EXPLORERS)
    tr.add_argument("--lengths", default="30,50")
    tr.add_argument("--seeds", type=int, default=5)
    tr.add_argument("--cpu-budget", type=float, default=3600.0, help="stop starting runs after this much CPU")
    sm = sub.add_parser("summary")
    sm.add_argument("--db", required=True, action="append", help="a database of train (repeatable)")
    sm.add_argument(
        "--baseline",
        help="torch eps-greedy solved/runs to test against where no database has torch runs (e.g. 2/10)",
    )
    args = parser.parse_args()
    if args.command == "init":
        initial_networks(parse_lengths(args.lengths), args.seeds)
    elif args.command == "train":
        variants = args.variants.split(",")
        unknown = set(variants) - set(VARIANTS)
        if unknown:
            parser.error(f"unknown variant {sorted(unknown)[0]}; use {', '.join(VARIANTS)}")
        if args.explorer != "eps-greedy" and any(VARIANTS[v].step_eps for v in variants):
            parser.error("the stepeps variant is for eps-greedy only")
        train(args.db, variants, args.explorer, parse_lengths(args.lengths), args.seeds, args.cpu_budget)
    else:
        summary(args.db, args.baseline)


if __name__ == "__main__":
    main()
