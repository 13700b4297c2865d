"""One row per chain length: solved seeds and median episodes to solve per explorer.

    python docs/results/scripts/chain_range.py DB [--tag TAG] [--seeds K]

Reads the finished chain runs of an SQLite database (``runs.solved``, ``runs.episodes_to_solve``,
``runs.train_episodes``) and prints a markdown table: for each N, each explorer's solved count
and the median episodes to solve, an unsolved run counting at the episodes it ran (its cap).
With ``--seeds K`` only the lengths where every explorer has K finished runs are listed.
"""

from __future__ import annotations

import argparse
import json
import sqlite3
import statistics
from collections import defaultdict


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("db")
    parser.add_argument("--tag", default=None)
    parser.add_argument("--seeds", type=int, default=None, help="list only lengths with K runs per explorer")
    args = parser.parse_args()
    con = sqlite3.connect(f"file:{args.db}?mode=ro", uri=True)
    query = (
        "SELECT agent, explorer, env_kwargs, solved, episodes_to_solve, train_episodes FROM runs"
        " WHERE env_id = 'Chain-v0' AND status = 'finished'" + (" AND tag = ?" if args.tag else "")
    )
    cells: dict[tuple[int, str], list[tuple[bool, int]]] = defaultdict(list)
    for agent, explorer, kwargs, solved, to_solve, episodes in con.execute(
        query, (args.tag,) if args.tag else ()
    ):
        name = explorer if agent == "dqn" else agent
        cells[json.loads(kwargs)["n"], name].append((bool(solved), int(to_solve if solved else episodes)))
    con.close()
    names = sorted({name for _, name in cells})
    print("| N | " + " | ".join(f"{name}: solved | {name}: episodes (median)" for name in names) + " |")
    print("|---:|" + "---:|---:|" * len(names))
    for n in sorted({n for n, _ in cells}):
        if args.seeds is not None and any(len(cells.get((n, name), [])) < args.seeds for name in names):
            continue
        parts = []
        for name in names:
            runs = cells.get((n, name), [])
            if not runs:
                parts += ["-", "-"]
                continue
            solved = sum(s for s, _ in runs)
            median = statistics.median(e for _, e in runs)
            parts += [f"{solved}/{len(runs)}", f"{median:g}" + ("" if solved * 2 > len(runs) else " (cap)")]
        print(f"| {n} | " + " | ".join(parts) + " |")


if __name__ == "__main__":
    main()
