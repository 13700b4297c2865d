"""Training throughput of two checkouts of pnoise, side by side: did a change make training slower?

    python benchmarks/compare_trees.py OLD_TREE NEW_TREE [--case chain|ddpg|fetch] [--repeats R]

``git worktree add /tmp/old <commit>`` makes OLD_TREE. Each round trains the same run once with
each tree (alternating which goes first), each in a fresh process with that tree first on
``sys.path``, and times ``train(config, db)`` (imports excluded; the run's setup, a fraction of
a percent of it, included). The last
line is ``ratio_new_vs_old=X``: the median steps/s of NEW_TREE over OLD_TREE's (above 1: faster).
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
from pathlib import Path

CASES = {
    # DQN + parameter noise on the chain (thesis 5.1): a tiny network, so the loop's own cost shows.
    "chain": ("dqn", "param", "Chain-v0", {"n": 50}, 20_000, {}),
    # DDPG + Gaussian noise on HalfCheetah (thesis 5.3), evaluation off.
    "ddpg": ("ddpg", "gaussian", "HalfCheetah-v5", {}, 4_000, {"protocol.eval_every_steps": 0}),
    # HER + parameter noise on FetchReach with 16 envs (thesis 5.4), evaluation off.
    "fetch": ("her", "param", "FetchReach-v4", {}, 4_000, {"protocol.eval_every_steps": 0}),
}

CHILD = """
import json, sys, tempfile, time
sys.path.insert(0, sys.argv[1])
from pnoise_cli.registry import resolve_config
try:
    from pnoise_cli.training.loop import train
except ImportError:  # a checkout from before the one training loop
    from pnoise_cli.training import train
from storage.db import open_database
agent, explorer, env, kwargs, steps, overrides = json.loads(sys.argv[2])
config = resolve_config(agent, explorer, env, kwargs, 0, overrides, steps=steps)
config.protocol.episodes = None
with tempfile.TemporaryDirectory() as folder:
    db = open_database(folder + "/bench.db")
    start = time.perf_counter()
    result = train(config, db, show_progress=False)
    seconds = time.perf_counter() - start
    db.close()
print(json.dumps({"steps": result.total_steps, "seconds": seconds}))
"""


def steps_per_second(tree: Path, case: tuple) -> float:
    out = subprocess.run(
        [sys.executable, "-c", CHILD, str(tree), json.dumps(case)],
        capture_output=True,
        text=True,
        check=True,
        cwd=tree,
    ).stdout
    result = json.loads(out.strip().splitlines()[-1])
    return float(result["steps"] / result["seconds"])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("old", type=Path)
    parser.add_argument("new", type=Path)
    parser.add_argument("--case", choices=list(CASES), default="chain")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    case = CASES[args.case]
    rates: dict[str, list[float]] = {"old": [], "new": []}
    for round_ in range(args.repeats):
        order = [("old", args.old), ("new", args.new)]
        for name, tree in order if round_ % 2 == 0 else order[::-1]:
            rates[name].append(steps_per_second(tree.resolve(), case))
        print(f"round {round_ + 1}: old {rates['old'][-1]:.0f} steps/s, new {rates['new'][-1]:.0f} steps/s")
    old, new = statistics.median(rates["old"]), statistics.median(rates["new"])
    print(f"case {args.case}: median old {old:.0f}, new {new:.0f} steps/s")
    print(f"ratio_new_vs_old={new / old:.3f}")


if __name__ == "__main__":
    main()
