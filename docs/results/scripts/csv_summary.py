"""The numbers docs/results/continuous.md and fetch.md quote from the committed CSVs in
docs/results/data/, recomputed (their databases are gone; these files are what is left).

    python docs/results/scripts/csv_summary.py runs CSV --value COLUMN [--by env,explorer]
    python docs/results/scripts/csv_summary.py gaits CSV
    python docs/results/scripts/csv_summary.py blocks CSV [--window 50000] [--span 160000-300000]
    python docs/results/scripts/csv_summary.py chain docs/results/data/chain_full_range.csv

``runs``: one row per run (dense_100k_*.csv, halfcheetah_1m_*.csv): per group, the seeds' values
of COLUMN and their median [q25, q75] (numpy's linear percentiles, as `pnoise compare` prints
them). ``gaits``: halfcheetah_gaits_*.csv, per database and explorer, the seeds' share of steps
upside down, return and forward speed. ``blocks``: one row per noise-free evaluation block
(push_eval_blocks_*.csv, pickandplace_eval_blocks_*.csv): per run, the mean block success per
window of env steps, the first step of a block >= 0.7, >= 0.8 and = 1.0, and with ``--span`` the
mean [min, max] of the blocks in that step range. ``chain``: chain_full_range.csv (one row per
run of the chain's full grid, as ``chain_range.py`` writes it) read as the chain-5.2 claims read
a grid: solved runs per method, eps-greedy's at N > 20 and per range of N, the lengths N > 20
whose median over the seeds is solved (the points of Fig. 5.2), Bootstrapped DQN's at
N >= 63 and the Spearman correlation of its episodes (unsolved at the cap) with N, and at how
many lengths each of parameter noise and Bootstrapped DQN has the lower median episodes.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pandas as pd


def spread(values: pd.Series) -> str:
    q25, q50, q75 = np.percentile(values.to_numpy(dtype=float), [25, 50, 75])
    return f"{q50:.4g} [{q25:.4g}, {q75:.4g}]"


def runs(path: Path, value: str, by: list[str]) -> None:
    frame = pd.read_csv(path)
    for key, group in frame.sort_values("seed").groupby(by, sort=True):
        seeds = ", ".join(f"{v:.4g}" for v in group[value])
        label = " ".join(str(k) for k in (key if isinstance(key, tuple) else (key,)))
        print(f"{label}: median [q25, q75] {spread(group[value])}; per seed {seeds}")


def gaits(path: Path) -> None:
    frame = pd.read_csv(path)
    for (db, explorer), group in frame.sort_values("seed").groupby(["db", "explorer"]):
        cells = "; ".join(
            f"seed {r.seed}: {r.upside_down_share:.1%} upside down, return {r.eval_return:.0f},"
            f" {r.forward_m_per_s:.2f} m/s"
            for r in group.itertuples()
        )
        print(f"{db} {explorer}: {cells}")


def first_step(blocks: pd.DataFrame, at_least: float) -> str:
    hits = blocks[blocks.eval_success_rate >= at_least - 1e-9]
    return str(int(hits.step.iloc[0])) if len(hits) else "never"


def blocks(path: Path, window: int, span: tuple[int, int] | None) -> None:
    frame = pd.read_csv(path)
    for run, group in frame.groupby("run", sort=False):
        group = group.sort_values("step")
        # A block at step s covers the training before it: (s - window, s] is its window.
        windows = group.groupby((group.step - 1) // window).eval_success_rate.mean()
        means = ", ".join(f"{(w + 1) * window // 1000}k {m:.2f}" for w, m in windows.items())
        line = (
            f"{run} ({group.agent.iloc[0]} {group.explorer.iloc[0]} seed {group.seed.iloc[0]};"
            f" {group.settings.iloc[0]}): last step {int(group.step.iloc[-1])};"
            f" per {window // 1000}k: {means};"
            f" first >= 0.7 {first_step(group, 0.7)}, >= 0.8 {first_step(group, 0.8)},"
            f" 1.0 {first_step(group, 1.0)}"
        )
        if span is not None:
            inside = group[(group.step >= span[0]) & (group.step <= span[1])].eval_success_rate
            if len(inside):
                low, high = inside.min(), inside.max()
                line += f"; {span[0]}-{span[1]}: mean {inside.mean():.2f} [{low:.1f}, {high:.1f}]"
        print(line)


#: The chain's episode cap (thesis 5.1.1): an unsolved run's episodes in chain_full_range.csv.
CAP = 2000


def chain(path: Path) -> None:
    from scipy.stats import spearmanr

    frame = pd.read_csv(path)
    for method, group in frame.groupby("method"):
        print(f"{method}: solved {int(group.solved.sum())}/{len(group)}")
    eps = frame[frame.method == "eps-greedy"]
    above = eps[eps.n > 20]
    last = above[above.solved == 1].n.max()
    print(f"eps-greedy at N > 20: solved {int(above.solved.sum())}/{len(above)}, the last at N = {last}")
    for low, high in [(4, 12), (13, 20), (21, 30), (31, 73), (74, 100)]:
        part = eps[(eps.n >= low) & (eps.n <= high)]
        print(f"eps-greedy at N = {low}-{high}: solved {int(part.solved.sum())}/{len(part)}")
    boot = frame[frame.method == "bootstrapped-dqn"]
    late = boot[boot.n >= 63]
    print(f"bootstrapped-dqn at N >= 63: solved {int(late.solved.sum())}/{len(late)}")
    print(f"bootstrapped-dqn unsolved at N = {sorted(boot[boot.solved == 0].n.tolist())}")
    rho = spearmanr(boot.n, boot.episodes).statistic
    print(f"bootstrapped-dqn: Spearman correlation of episodes (unsolved at the cap) with N = {rho:.2f}")
    medians = frame.groupby(["n", "method"]).episodes.median().unstack()
    # Fig. 5.2 plots the median of the 3 seeds (an unsolved run at the 2000-episode cap): a length
    # has a point only where that median is below the cap, i.e. 2 or 3 of its seeds solved.
    for method in medians.columns:
        plotted = medians.index[(medians.index > 20) & (medians[method] < CAP)].tolist()
        print(f"{method} at N > 20: the median over seeds solved at {len(plotted)}/80 lengths: N = {plotted}")
    boot_lower = int((medians["bootstrapped-dqn"] < medians["param"]).sum())
    param_lower = int((medians["param"] < medians["bootstrapped-dqn"]).sum())
    print(
        f"median episodes lower: bootstrapped-dqn at {boot_lower}, param at {param_lower},"
        f" equal at {len(medians) - boot_lower - param_lower} of {len(medians)} lengths"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("mode", choices=["runs", "gaits", "blocks", "chain"])
    parser.add_argument("csv", type=Path)
    parser.add_argument("--value", default="train_return_last100_median")
    parser.add_argument("--by", default="env,explorer")
    parser.add_argument("--window", type=int, default=50_000)
    parser.add_argument("--span", default=None, help="FROM-TO env steps (blocks)")
    args = parser.parse_args()
    if args.mode == "runs":
        runs(args.csv, args.value, args.by.split(","))
    elif args.mode == "chain":
        chain(args.csv)
    elif args.mode == "gaits":
        gaits(args.csv)
    else:
        span = tuple(int(x) for x in args.span.split("-")) if args.span else None
        blocks(args.csv, args.window, span)  # type: ignore[arg-type]


if __name__ == "__main__":
    main()
