"""Every evaluation block of stored FetchPush runs as CSV rows (the columns of
``docs/results/data/push_eval_blocks_*.csv``), so that the curves outlive the databases.

    python docs/results/scripts/push_blocks.py NAME=DB[:NOTE] ... > blocks.csv

Each DB holds one run (its first); agent, explorer, seed and the explorer settings that differ
from the defaults come from the run's stored config, NOTE (e.g. "stopped at 800k") is appended.
"""

from __future__ import annotations

import argparse
import csv
import json
import sqlite3
import sys

#: The explorer settings the Push runs set (the rest are the defaults).
SETTINGS = ("eps", "delta", "sigma", "sigma_init", "calibrate")


def rows(name: str, db: str, note: str) -> list[list[object]]:
    con = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
    try:
        run_id, config_text = con.execute("SELECT id, config FROM runs ORDER BY id LIMIT 1").fetchone()
        config = json.loads(config_text)
        explorer = config["explorer"]
        settings = " ".join(f"{k}={explorer[k]}" for k in SETTINGS if k in explorer)
        settings += f" ({note})" if note else ""
        blocks = con.execute(
            "SELECT step, value FROM metrics WHERE run_id = ? AND key = 'eval_success_rate' ORDER BY step",
            (run_id,),
        ).fetchall()
    finally:
        con.close()
    return [
        [name, config["agent_name"], config["explorer_name"], config["seed"], settings, step, value]
        for step, value in blocks
    ]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", nargs="+", metavar="NAME=DB[:NOTE]")
    args = parser.parse_args()
    out = csv.writer(sys.stdout)
    out.writerow(["run", "agent", "explorer", "seed", "settings", "step", "eval_success_rate"])
    for spec in args.runs:
        name, _, source = spec.partition("=")
        db, _, note = source.partition(":")
        out.writerows(rows(name, db, note))


if __name__ == "__main__":
    main()
