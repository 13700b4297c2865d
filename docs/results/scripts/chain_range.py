"""One row per chain length: solved seeds and median episodes to solve per method.

    python docs/results/scripts/chain_range.py SOURCE [SOURCE ...] [--tag TAG] [--cap EPISODES]
        [--seeds K] [--csv OUT.csv] [--figure OUT.png] [--same-as REFERENCE.csv]

A SOURCE is an SQLite database (its finished chain runs: ``runs.solved``,
``runs.episodes_to_solve``, ``runs.train_episodes``) or a CSV this script wrote with ``--csv``
(one row per run); ``--cap`` keeps a database's runs of that episode cap only (a bundle of
chain-5.2 holds scale 1's 2000 and scale 0.05's 100). Databases do not outlive the machine they
ran on; the CSV, committed, does, so a grid that takes more than one session is read from the
CSVs of all of them. A run that is in more than one source (same method, N and seed) is counted
once.

Prints a markdown table: for each N, each method's solved count and the median episodes to
solve, an unsolved run counting at the episodes it ran (its cap). With ``--seeds K`` only the
lengths where every method has K runs are listed (the table; the CSV and the figure take every
run). ``--figure`` draws the median episodes to solve per N, one line per method, the solved
runs' share as the markers' fill. ``--same-as`` checks instead that every run of the sources
has the same outcome (solved, episodes, env steps) as the run of its method, N and seed in
REFERENCE.csv (a rerun, e.g. as populations, of cells whose databases are gone), prints each
difference and a count, and exits 1 on any difference or a run the reference lacks.
"""

from __future__ import annotations

import argparse
import csv
import json
import sqlite3
import statistics
from collections import defaultdict
from dataclasses import asdict, dataclass, fields
from pathlib import Path

#: The cap of the thesis' protocol (5.1.1): an unsolved run stops after 2000 episodes.
CAP = 2000


@dataclass(frozen=True)
class ChainRun:
    """One finished chain run: the method is the explorer for DQN, else the agent."""

    n: int
    method: str
    seed: int
    solved: bool
    episodes: int  # to solve if solved, else the episodes it ran
    env_steps: int  # training env steps
    started: str
    ended: str


def from_database(path: str, tag: str | None, cap: int | None = None) -> list[ChainRun]:
    con = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
    query = (
        "SELECT agent, explorer, env_kwargs, seed, solved, episodes_to_solve, train_episodes,"
        " total_steps, started, ended, config FROM runs WHERE env_id = 'Chain-v0' AND status = 'finished'"
        + (" AND tag = ?" if tag else "")
    )
    runs = []
    for (
        agent,
        explorer,
        kwargs,
        seed,
        solved,
        to_solve,
        episodes,
        steps,
        started,
        ended,
        config,
    ) in con.execute(query, (tag,) if tag else ()):
        if cap is not None and json.loads(config)["protocol"]["episodes"] != cap:
            continue
        runs.append(
            ChainRun(
                n=int(json.loads(kwargs)["n"]),
                method=explorer if agent == "dqn" else agent,
                seed=int(seed),
                solved=bool(solved),
                episodes=int(to_solve if solved else episodes),
                env_steps=int(steps),
                started=str(started),
                ended=str(ended),
            )
        )
    con.close()
    return runs


def from_csv(path: str) -> list[ChainRun]:
    with open(path, newline="") as f:
        return [
            ChainRun(
                n=int(row["n"]),
                method=row["method"],
                seed=int(row["seed"]),
                solved=row["solved"] == "1",
                episodes=int(row["episodes"]),
                env_steps=int(row["env_steps"]),
                started=row["started"],
                ended=row["ended"],
            )
            for row in csv.DictReader(f)
        ]


def read(sources: list[str], tag: str | None, cap: int | None = None) -> list[ChainRun]:
    """Every source's runs, each (method, N, seed) once (the first source that has it)."""
    seen: dict[tuple[str, int, int], ChainRun] = {}
    for source in sources:
        for run in from_csv(source) if source.endswith(".csv") else from_database(source, tag, cap):
            seen.setdefault((run.method, run.n, run.seed), run)
    return sorted(seen.values(), key=lambda r: (r.n, r.method, r.seed))


def write_csv(runs: list[ChainRun], path: str) -> None:
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, [field.name for field in fields(ChainRun)])
        writer.writeheader()
        for run in runs:
            writer.writerow(asdict(run) | {"solved": int(run.solved)})


def by_cell(runs: list[ChainRun]) -> dict[tuple[int, str], list[ChainRun]]:
    cells: dict[tuple[int, str], list[ChainRun]] = defaultdict(list)
    for run in runs:
        cells[run.n, run.method].append(run)
    return cells


def print_table(runs: list[ChainRun], seeds: int | None) -> None:
    cells = by_cell(runs)
    names = sorted({name for _, name in cells})
    print("| N | " + " | ".join(f"{name}: solved | {name}: episodes (median)" for name in names) + " |")
    print("|---:|" + "---:|---:|" * len(names))
    for n in sorted({n for n, _ in cells}):
        if seeds is not None and any(len(cells.get((n, name), [])) < seeds for name in names):
            continue
        parts = []
        for name in names:
            cell = cells.get((n, name), [])
            if not cell:
                parts += ["-", "-"]
                continue
            solved = sum(r.solved for r in cell)
            median = statistics.median(r.episodes for r in cell)
            parts += [f"{solved}/{len(cell)}", f"{median:g}" + ("" if solved * 2 > len(cell) else " (cap)")]
        print(f"| {n} | " + " | ".join(parts) + " |")


def same_outcomes(runs: list[ChainRun], reference: list[ChainRun]) -> int:
    """Print each run whose outcome differs from the reference's run of its cell; the count."""
    known = {(r.method, r.n, r.seed): r for r in reference}
    bad = 0
    for run in runs:
        ref = known.get((run.method, run.n, run.seed))
        outcome = (run.solved, run.episodes, run.env_steps)
        if ref is None or outcome != (ref.solved, ref.episodes, ref.env_steps):
            bad += 1
            was = "missing" if ref is None else f"{(ref.solved, ref.episodes, ref.env_steps)}"
            print(f"{run.method} N={run.n} seed {run.seed}: {outcome} against {was}")
    print(f"same outcome (solved, episodes, env steps) for {len(runs) - bad} of {len(runs)} runs")
    return bad


def draw(runs: list[ChainRun], path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cells = by_cell(runs)
    fig, ax = plt.subplots(figsize=(9, 4.5))
    for name in sorted({name for _, name in cells}):
        lengths = sorted(n for n, m in cells if m == name)
        medians = [statistics.median(r.episodes for r in cells[n, name]) for n in lengths]
        shares = [sum(r.solved for r in cells[n, name]) / len(cells[n, name]) for n in lengths]
        (line,) = ax.plot(lengths, medians, label=name, linewidth=1)
        # Filled: every run of the length solved; hollow: none; grey levels between.
        ax.scatter(
            lengths, medians, s=16, c=shares, cmap="Greys", vmin=0, vmax=1, edgecolors=line.get_color()
        )
    ax.axhline(CAP, color="0.6", linestyle=":", linewidth=1)
    ax.set_xlabel("chain length N")
    ax.set_ylabel("episodes to solve (median; unsolved at the cap)")
    ax.set_yscale("log")
    ax.legend(title="marker fill: share of seeds solved")
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("sources", nargs="+", help="SQLite databases and CSVs of this script")
    parser.add_argument("--tag", default=None, help="databases: only runs with this tag")
    parser.add_argument("--cap", type=int, default=None, help="databases: only runs of this episode cap")
    parser.add_argument("--seeds", type=int, default=None, help="list only lengths with K runs per method")
    parser.add_argument("--csv", default=None, help="write the merged runs, one row each")
    parser.add_argument("--figure", default=None, help="draw the median episodes to solve per N")
    parser.add_argument("--same-as", default=None, help="check every run's outcome against this CSV")
    args = parser.parse_args()
    runs = read(args.sources, args.tag, args.cap)
    if args.same_as:
        raise SystemExit(1 if same_outcomes(runs, from_csv(args.same_as)) else 0)
    if args.csv:
        write_csv(runs, args.csv)
    if args.figure:
        draw(runs, args.figure)
    print_table(runs, args.seeds)


if __name__ == "__main__":
    main()
