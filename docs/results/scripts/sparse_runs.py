"""Per run of a sparse task (reward 1 at the goal, else 0), what the continuous.md tables of
issue #11 item 7 compare: the successful noise-free evaluation episodes, the training episodes
until the solve rule held, the rewarded training episodes (noise on),
and the env step of the first reward; then the totals over the runs.

    python docs/results/scripts/sparse_runs.py DB [--tag TAG]
"""

from __future__ import annotations

import argparse

from sqlalchemy import select

from storage.db import open_database
from storage.models import Episode, Run


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("db")
    parser.add_argument("--tag")
    args = parser.parse_args()
    columns = ("run", "seed", "explorer", "eval successes", "solved at train episode")
    print("\t".join((*columns, "rewarded train episodes", "first reward (env step)")))
    totals = [0, 0, 0, 0, 0, 0]  # eval successes, eval episodes, solved runs, rewarded, train episodes, runs
    with open_database(args.db, create=False, read_only=True) as db, db.session() as session:
        runs = select(Run).order_by(Run.id)
        if args.tag:
            runs = runs.where(Run.tag == args.tag)
        for run in session.scalars(runs):
            rows = session.execute(
                select(Episode.phase, Episode.return_, Episode.global_step)
                .where(Episode.run_id == run.id)
                .order_by(Episode.phase, Episode.index)
            ).all()
            evals = [r for phase, r, _ in rows if phase == "eval"]
            train = [(r, step) for phase, r, step in rows if phase == "train"]
            successes = sum(r > 0 for r in evals)
            rewarded = [step for r, step in train if r > 0]
            first = str(min(rewarded)) if rewarded else "never"
            solved = str(run.episodes_to_solve) if run.solved else "-"
            print(
                f"{run.id}\t{run.seed}\t{run.explorer}\t{successes}/{len(evals)}\t{solved}\t"
                f"{len(rewarded)}/{len(train)}\t{first}"
            )
            counts = (successes, len(evals), bool(run.solved), len(rewarded), len(train), 1)
            totals = [t + c for t, c in zip(totals, counts, strict=True)]
    s, e, solved_runs, rw, tr, n = totals
    print(f"total\t{n} runs\teval {s}/{e}\tsolved {solved_runs}/{n}\trewarded train episodes {rw}/{tr}")


if __name__ == "__main__":
    main()
