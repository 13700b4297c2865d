"""HalfCheetah-v5 training returns of pnoise's DDPG (runs in a pnoise database) beside SB3's at
the same settings (the CSVs of ``sb3_halfcheetah.py``): per library and explorer, the median over
seeds of each seed's return smoothed over 10 episodes, and the seeds' range.

    python docs/results/scripts/halfcheetah_vs_sb3.py --db hc300k.db --sb3 none.csv gaussian.csv \
        --out docs/results/figures/halfcheetah_vs_sb3_300k.png [--db-label "pnoise, 1 update a step"]

Each ``--db`` may be given more than once (with as many ``--db-label``): the explorers of every
database are drawn, labelled by it.
"""

from __future__ import annotations

import argparse
import csv
import sqlite3
from collections import defaultdict
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

SMOOTH = 10  # episodes in the moving average of each seed's curve
COLORS = {"param": "tab:green", "gaussian": "tab:blue", "none": "tab:gray", "ou": "tab:orange"}


def pnoise_curves(path: Path) -> dict[str, list[np.ndarray]]:
    """Per explorer, each run's training returns in episode order (read only)."""
    db = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
    curves: dict[str, list[np.ndarray]] = defaultdict(list)
    for run_id, explorer in db.execute("SELECT id, explorer FROM runs ORDER BY explorer, seed"):
        returns = db.execute(
            'SELECT "return" FROM episodes WHERE run_id = ? AND phase = \'train\' ORDER BY "index"', (run_id,)
        )
        curves[explorer].append(np.array([r for (r,) in returns], dtype=float))
    db.close()
    return curves


def sb3_curves(files: list[Path]) -> dict[str, list[np.ndarray]]:
    """Per explorer, each seed's training returns (episodes > 0) from ``sb3_halfcheetah.py``'s CSVs."""
    by_run: dict[tuple[str, int], list[tuple[int, float]]] = defaultdict(list)
    for path in files:
        with path.open() as f:
            for row in csv.DictReader(f):
                if int(row["episode"]) > 0:
                    by_run[(row["explorer"], int(row["seed"]))].append(
                        (int(row["episode"]), float(row["return"]))
                    )
    curves: dict[str, list[np.ndarray]] = defaultdict(list)
    for (explorer, _), rows in sorted(by_run.items()):
        curves[explorer].append(np.array([r for _, r in sorted(rows)]))
    return curves


def draw(ax: plt.Axes, curves: dict[str, list[np.ndarray]], label: str, style: str) -> None:
    for explorer, runs in curves.items():
        length = min(len(r) for r in runs)
        kernel = np.ones(SMOOTH) / SMOOTH
        smooth = np.array([np.convolve(r[:length], kernel, mode="valid") for r in runs])
        x = np.arange(smooth.shape[1]) + SMOOTH  # episodes of 1000 steps: thousands of steps
        color = COLORS.get(explorer, "black")
        ax.plot(
            x, np.median(smooth, axis=0), style, color=color, label=f"{label}: {explorer} ({len(runs)} seeds)"
        )
        ax.fill_between(x, smooth.min(axis=0), smooth.max(axis=0), color=color, alpha=0.12)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--db", type=Path, action="append", required=True)
    parser.add_argument("--db-label", action="append", default=None)
    parser.add_argument("--sb3", type=Path, nargs="+", required=True)
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args()
    labels = args.db_label or ["pnoise"] * len(args.db)
    if len(labels) != len(args.db):
        parser.error("give one --db-label per --db")
    fig, ax = plt.subplots(figsize=(9, 5))
    for path, label, style in zip(args.db, labels, ["-", "-.", ":"], strict=False):
        draw(ax, pnoise_curves(path), label, style)
    draw(ax, sb3_curves(args.sb3), "SB3", "--")
    ax.set_xlabel("training episode (1000 env steps each)")
    ax.set_ylabel(f"training return, {SMOOTH}-episode mean")
    ax.set_title("DDPG on HalfCheetah-v5, Table 5.3: median of seeds (line), their range (band)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(args.out, dpi=110)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
