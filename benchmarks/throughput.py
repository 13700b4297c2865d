"""Throughput benchmark: env steps per second of pnoise's training loop against Stable-Baselines3.

    python benchmarks/throughput.py [--case dqn-chain] [--steps N] [--repeats R] [--n 50]

Each case trains pnoise (through the real ``Trainer`` code path, against a throwaway SQLite
database) and SB3 with matched hyperparameters for the same number of env steps, in one process,
repeats interleaved (pnoise, sb3, pnoise, sb3, ...) so that drifting machine load hits both
alike, and compares medians. Informational variants (not part of the ratio) run in the same
rounds. Every case ends with a line ``ratio_vs_sb3=X`` (pnoise median / SB3 median); the last
line of the output is the last case's. See benchmarks/README.md for settings and differences.

Adding a case: write ``def case_xxx(args) -> float`` that builds a list of ``Variant`` and calls
``run_case``, then register it in ``CASES``.
"""

from __future__ import annotations

import argparse
import gc
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

SEED = 0


# --- machinery ----------------------------------------------------------------------------------


@dataclass
class Variant:
    """One thing to time. ``run(steps, seed)`` returns (env steps actually taken, seconds)."""

    name: str
    run: Callable[[int, int], tuple[int, float]]
    role: str  # "pnoise" or "sb3" (the ratio), or "info"
    rates: list[float] = field(default_factory=list)
    max_repeats: int | None = None  # info variants may run in fewer rounds than the ratio pair

    @property
    def median(self) -> float:
        return statistics.median(self.rates)


def run_case(title: str, variants: list[Variant], steps: int, repeats: int, warmup: int = 0) -> float:
    """Interleave the variants ``repeats`` times, print a table, return pnoise/sb3 of medians.

    ``warmup`` env steps of each variant run first, untimed (first-call costs, lazy imports)."""
    if warmup:
        for v in variants:
            v.run(warmup, SEED)
    for r in range(repeats):
        for v in variants:
            if v.max_repeats is not None and r >= v.max_repeats:
                continue
            gc.collect()
            done, seconds = v.run(steps, SEED + r)
            v.rates.append(done / seconds)
            print(
                f"  [{title}] repeat {r + 1}/{repeats} {v.name}: {v.rates[-1]:,.0f} steps/s", file=sys.stderr
            )
    pnoise = next(v for v in variants if v.role == "pnoise")
    sb3 = next(v for v in variants if v.role == "sb3")
    ratio = pnoise.median / sb3.median
    print_table(title, variants, repeats, sb3.median)
    for v in variants:
        if v.role == "info":
            print(f"info: {v.name}: {v.median:,.0f} steps/s (median), {v.median / sb3.median:.2f}x sb3")
    print(f"ratio_vs_sb3={ratio:.2f}", flush=True)
    return ratio


def print_table(title: str, variants: list[Variant], repeats: int, sb3_median: float) -> None:
    headers = ["variant", *[f"rep {i + 1}" for i in range(repeats)], "median", "vs sb3"]
    rows = [
        [
            v.name,
            *[f"{x:,.0f}" for x in v.rates],
            *["-"] * (repeats - len(v.rates)),
            f"{v.median:,.0f}",
            f"{v.median / sb3_median:.2f}",
        ]
        for v in variants
    ]
    try:
        from rich.console import Console
        from rich.table import Table
    except ImportError:
        widths = [max(len(h), *(len(row[i]) for row in rows)) for i, h in enumerate(headers)]
        print(f"{title} (env steps/s)")
        for line in [headers, *rows]:
            print(
                "  ".join(
                    cell.rjust(w) if i else cell.ljust(w)
                    for i, (cell, w) in enumerate(zip(line, widths, strict=True))
                )
            )
        return
    table = Table(title=f"{title} (env steps/s)")
    for i, h in enumerate(headers):
        table.add_column(h, justify="left" if i == 0 else "right")
    for row in rows:
        table.add_row(*row)
    Console(width=120).print(table)


# --- case dqn-chain -----------------------------------------------------------------------------

# Thesis 5.1.1 chain hyperparameters, shared by both libraries.
BATCH_SIZE = 32
LEARNING_RATE = 1e-3
GAMMA = 0.999
BUFFER_SIZE = 100_000
TARGET_UPDATE = 100
LEARNING_STARTS = 1000  # env steps before the first gradient step, in both
HIDDEN = [16, 16]
EPS_START, EPS_END = 1.0, 0.1
EPS_ANNEAL_EPISODES = 100  # thesis: eps annealed over the first 100 episodes (of n + 9 steps)


def eps_anneal_steps(n: int, steps: int) -> int:
    return min(EPS_ANNEAL_EPISODES * (n + 9), steps)


def pnoise_dqn_chain(
    n: int,
    explorer: str,
    eval_rollouts: bool,
    db_dir: Path,
    patch: Callable[[Any], None] | None = None,
) -> Callable[[int, int], tuple[int, float]]:
    """pnoise's own path: resolve_config -> Trainer(...).run() against a throwaway SQLite file.

    ``patch(trainer)``, if given, runs after construction and before timing (used by
    benchmarks/dqn_speedups.py to try speedups without touching pnoise_cli)."""
    from pnoise_cli.registry import resolve_config
    from pnoise_cli.training import Trainer
    from storage.db import open_database

    def run(steps: int, seed: int) -> tuple[int, float]:
        overrides: dict[str, Any] = {
            "agent.hidden_sizes": HIDDEN,
            "agent.layer_norm": True,
            "agent.batch_size": BATCH_SIZE,
            "agent.learning_rate": LEARNING_RATE,
            "agent.gamma": GAMMA,
            "agent.buffer_size": BUFFER_SIZE,
            "agent.target_update_interval": TARGET_UPDATE,
            "agent.train_frequency": 1,
            "agent.learning_starts_episodes": 0,
            "agent.learning_starts_steps": LEARNING_STARTS,
            "agent.loss": "huber",  # SB3's DQN loss (the thesis default is "mse"; same cost)
            "protocol.steps": steps,
            "protocol.episodes": 10**9,
            "protocol.eval_every_episodes": 1 if eval_rollouts else 0,
            "protocol.stop_when_solved": False,
            "protocol.threads": 1,
        }
        if explorer == "eps-greedy":
            overrides |= {
                "explorer.eps_start": EPS_START,
                "explorer.eps_end": EPS_END,
                "explorer.anneal_unit": "steps",
                "explorer.anneal_length": eps_anneal_steps(n, steps),
            }
        config = resolve_config("dqn", explorer, "Chain-v0", {"n": n}, seed, overrides)
        db = open_database(str(db_dir / "bench.db"))
        try:
            trainer = Trainer(config, db, show_progress=False)
            if patch is not None:
                patch(trainer)
            start = time.perf_counter()
            trainer.run()  # includes the final checkpoint and the last database writes
            seconds = time.perf_counter() - start
            return trainer.global_step, seconds  # the steps actually taken
        finally:
            db.close()

    return run


def sb3_dqn_chain(n: int) -> Callable[[int, int], tuple[int, float]]:
    """Stock SB3 DQN with the same network (a LayerNorm MLP torso as its features extractor)."""
    import gymnasium as gym
    from stable_baselines3 import DQN
    from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
    from torch import nn

    import envs  # noqa: F401  (registers Chain-v0)

    class LayerNormMLP(BaseFeaturesExtractor):
        """Linear -> LayerNorm -> ReLU per hidden layer, pnoise's hidden blocks; with
        ``net_arch=[]`` SB3 adds only the output Linear, so the Q-network equals pnoise's MLP."""

        def __init__(self, observation_space: gym.Space, hidden: list[int]) -> None:
            super().__init__(observation_space, features_dim=hidden[-1])
            layers: list[nn.Module] = []
            width = int(observation_space.shape[0])
            for size in hidden:
                layers += [nn.Linear(width, size), nn.LayerNorm(size), nn.ReLU()]
                width = size
            self.net = nn.Sequential(*layers)

        def forward(self, obs: torch.Tensor) -> torch.Tensor:
            return self.net(obs)

    def run(steps: int, seed: int) -> tuple[int, float]:
        torch.set_num_threads(1)
        env = gym.make("Chain-v0", n=n)
        model = DQN(
            "MlpPolicy",
            env,
            learning_rate=LEARNING_RATE,
            buffer_size=BUFFER_SIZE,
            learning_starts=LEARNING_STARTS,
            batch_size=BATCH_SIZE,
            gamma=GAMMA,
            train_freq=1,
            gradient_steps=1,
            target_update_interval=TARGET_UPDATE,
            exploration_fraction=eps_anneal_steps(n, steps) / steps,
            exploration_initial_eps=EPS_START,
            exploration_final_eps=EPS_END,
            policy_kwargs=dict(
                net_arch=[],
                features_extractor_class=LayerNormMLP,
                features_extractor_kwargs=dict(hidden=HIDDEN),
            ),
            seed=seed,
            device="cpu",
            verbose=0,
        )
        start = time.perf_counter()
        model.learn(total_timesteps=steps)
        seconds = time.perf_counter() - start
        env.close()
        return model.num_timesteps, seconds

    return run


def case_dqn_chain(args: argparse.Namespace) -> float:
    torch.set_num_threads(1)
    n = args.n
    with tempfile.TemporaryDirectory(prefix="pnoise-bench-") as tmp:
        info = args.info_repeats
        variants = [
            Variant("pnoise dqn eps-greedy", pnoise_dqn_chain(n, "eps-greedy", False, Path(tmp)), "pnoise"),
            Variant("sb3 dqn eps-greedy", sb3_dqn_chain(n), "sb3"),
            Variant(
                "pnoise dqn eps-greedy +eval rollouts",
                pnoise_dqn_chain(n, "eps-greedy", True, Path(tmp)),
                "info",
                max_repeats=info,
            ),
            Variant(
                "pnoise dqn parameter noise",
                pnoise_dqn_chain(n, "param", False, Path(tmp)),
                "info",
                max_repeats=info,
            ),
        ]
        title = f"dqn-chain n={n}, {args.steps} steps"
        return run_case(title, variants, args.steps, args.repeats, args.warmup)


CASES: dict[str, Callable[[argparse.Namespace], float]] = {
    "dqn-chain": case_dqn_chain,
}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--case", choices=[*CASES, "all"], default="dqn-chain")
    parser.add_argument("--steps", type=int, default=20_000, help="env steps per measurement")
    parser.add_argument("--repeats", type=int, default=3, help="interleaved repeats; medians are compared")
    parser.add_argument("--n", type=int, default=50, help="chain length")
    parser.add_argument("--warmup", type=int, default=1500, help="untimed env steps per variant first")
    parser.add_argument(
        "--info-repeats",
        type=int,
        default=1,
        help="rounds the informational variants run in (default 1, to keep the run short)",
    )
    args = parser.parse_args(argv)
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # envs/, storage/ from a checkout
    for name in CASES if args.case == "all" else [args.case]:
        CASES[name](args)


if __name__ == "__main__":
    main()
