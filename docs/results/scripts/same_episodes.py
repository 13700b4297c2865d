"""Compare the stored episodes of two databases run by run: same config hash, same episodes.

    python docs/results/scripts/same_episodes.py BEFORE.db AFTER.db [--finished]

Runs are matched by config hash (with ``--finished``, only the runs finished in AFTER.db, as
when AFTER.db's sweep is still running or was stopped). For each pair it compares every
training and evaluation episode (phase, index, global step, return, length, solved, epsilon,
sigma, distance) and prints the first difference, or "same". Exit 1 when any run differs or
is missing on one side.
"""

from __future__ import annotations

import math
import sys

from sqlalchemy import create_engine, text

FIELDS = ("phase", "index", "global_step", "return", "length", "solved", "epsilon", "sigma", "distance")


def episodes(url: str, finished: bool = False) -> dict[str, tuple[str, list[tuple]]]:
    engine = create_engine(url if "://" in url else f"sqlite:///{url}")
    runs: dict[str, tuple[str, list[tuple]]] = {}
    where = " WHERE status = 'finished'" if finished else ""
    with engine.connect() as conn:
        for run_id, config_hash, label in conn.execute(
            text("SELECT id, config_hash, agent || ' ' || explorer || ' ' || env_key FROM runs" + where)
        ):
            rows = conn.execute(
                text(
                    'SELECT phase, "index" AS idx, global_step, "return", length, solved, '
                    "epsilon, sigma, distance "
                    "FROM episodes WHERE run_id = :r AND evaluation_id IS NULL "
                    'ORDER BY phase, "index"'
                ),
                {"r": run_id},
            ).all()
            runs[config_hash] = (label, [tuple(row) for row in rows])
    return runs


def equal(a: object, b: object) -> bool:
    if isinstance(a, float) and isinstance(b, float):
        return a == b or (math.isnan(a) and math.isnan(b))
    return a == b


def main() -> int:
    finished = "--finished" in sys.argv[3:]
    before, after = episodes(sys.argv[1]), episodes(sys.argv[2], finished)
    bad = 0
    keys = set(after) if finished else set(before) | set(after)
    for key in sorted(keys, key=lambda k: (before.get(k) or after[k])[0]):
        if key not in before or key not in after:
            label = (before.get(key) or after[key])[0]
            print(f"{label}: only in {'the first' if key in before else 'the second'} database")
            bad += 1
            continue
        label, rows_a = before[key]
        rows_b = after[key][1]
        diff = next(
            (
                (i, f, ra[j], rb[j])
                for i, (ra, rb) in enumerate(zip(rows_a, rows_b, strict=False))
                for j, f in enumerate(FIELDS)
                if not equal(ra[j], rb[j])
            ),
            None,
        )
        if diff is None and len(rows_a) == len(rows_b):
            print(f"{label}: same ({len(rows_a)} episodes)")
        elif diff is None:
            print(f"{label}: {len(rows_a)} vs {len(rows_b)} episodes, the common ones equal")
            bad += 1
        else:
            i, f, va, vb = diff
            print(f"{label}: row {i} ({rows_a[i][0]} {rows_a[i][1]}) differs in {f}: {va!r} vs {vb!r}")
            bad += 1
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
