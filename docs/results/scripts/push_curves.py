"""Success per 50 000 env steps of FetchPush runs, from their databases and SB3's printed blocks.

    python docs/results/scripts/push_curves.py NAME=DB[:RUN_ID] ... [NAME=LOG.sb3] [--window 50000]

Each NAME=DB reads the ``eval_success_rate`` metric (one value per evaluation block) of run RUN_ID
(default: the only run) of a pnoise database; NAME=FILE.log reads the lines ``sb3 seed S step N:
success X`` that ``benchmarks/crosscheck.py --keep`` prints. Prints a markdown table of the mean
block success per window and every block's value per run.
"""

from __future__ import annotations

import argparse
import re
import sqlite3
import statistics


def database_curve(path: str, run_id: int | None) -> list[tuple[int, float]]:
    con = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
    try:
        where = "key = 'eval_success_rate'" + ("" if run_id is None else f" AND run_id = {int(run_id)}")
        return [
            (int(s), float(v))
            for s, v in con.execute(f"SELECT step, value FROM metrics WHERE {where} ORDER BY step")
        ]
    finally:
        con.close()


def log_curve(path: str) -> list[tuple[int, float]]:
    with open(path) as f:
        text = f.read()
    return [(int(m[1]), float(m[2])) for m in re.finditer(r"sb3 seed \d+ step (\d+): success ([\d.]+)", text)]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", nargs="+", metavar="NAME=SOURCE")
    parser.add_argument("--window", type=int, default=50_000)
    parser.add_argument("--until", type=int, default=400_000)
    args = parser.parse_args()
    curves = {}
    for item in args.runs:
        name, _, source = item.partition("=")
        if source.endswith(".log"):
            curves[name] = log_curve(source)
        else:
            path, _, run = source.partition(":")
            curves[name] = database_curve(path, int(run) if run else None)
    windows = [(a, a + args.window) for a in range(0, args.until, args.window)]
    print("| run | " + " | ".join(f"{a // 1000}-{b // 1000}k" for a, b in windows) + " |")
    print("|---|" + "---:|" * len(windows))
    for name, curve in curves.items():
        cells = []
        for a, b in windows:
            values = [v for s, v in curve if a < s <= b]
            cells.append(f"{statistics.fmean(values):.2f}" if values else "-")
        print(f"| {name} | " + " | ".join(cells) + " |")
    for name, curve in curves.items():
        print(
            f"{name}: "
            + " ".join(f"{v:.1f}" for _, v in curve)
            + (f" (last block at {curve[-1][0]})" if curve else "")
        )


if __name__ == "__main__":
    main()
