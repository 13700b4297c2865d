"""What a FetchPush run's training episodes did to the block, read from its replay.

    python docs/results/scripts/push_replay_moves.py NAME=DB:RESUME_FILE [NAME=DB:RESUME_FILE ...]
        [--window 10000] [--run-id 1]

HER learns Push from the transitions in which the block moves (thesis 5.4.2). ``push_exploration.py``
asks how often a behaviour *would* move the block from one fixed policy; this asks how often the
run's own training episodes *did*, over the whole run so far, from the episodes its replay holds
(a resume checkpoint keeps the replay whole: ``runs/<id>/resume-<step>.pt``; the run keeps only its
newest one, so copy one aside). The replay's ring fills from slot 0, so while it has not wrapped
the slots are the episodes in the order they ended (16 envs end together, every 50 steps).

Per window of env steps, per run: the share of episodes in which the block moved more than 1 cm
from where it started (at any step), the share of transitions that moved it more than 1 mm, the
share of episodes that ended at the goal (training success), and how far the gripper travelled
per episode (the path length of the observation's first three entries, the gripper's position)
and how far from its start it got (the largest distance: per-step jitter adds path, not reach).
Nothing is written anywhere.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[3]))

from push_exploration import MOVED, from_resume_file, stored_run

from pnoise_cli.registry import make_env

STEP_MOVED = 0.001  # metres per step: a transition that pushed the block


def episode_table(db: str, run_id: int, resume_file: Path) -> dict[str, np.ndarray]:
    """The table of ``replay_table`` for the replay of run ``run_id``'s resume checkpoint."""
    _run, config = stored_run(db, run_id)
    env = make_env(config)
    agent, _sigma, _step = from_resume_file(config, env, resume_file)
    env.close()
    return replay_table(agent.replay)


def replay_table(replay: Any) -> dict[str, np.ndarray]:
    """Per stored episode of a FetchPush goal replay that has not wrapped, in slot order: its
    length, whether and how far the block moved, how many of its transitions moved it, whether it
    ended at the goal, the gripper's path and reach."""
    n = replay.stored_episodes
    if n >= replay.max_episodes:
        sys.exit("the replay has wrapped: its slots are no longer in episode order")
    achieved = replay.achieved[:n]  # (E, T + 1, goal_dim): the block's position (Push's achieved goal)
    lengths = replay.lengths[:n]
    steps = np.arange(achieved.shape[1])[None, :]
    valid = steps <= lengths[:, None]  # ag_0 .. ag_L
    from_start = np.linalg.norm(achieved - achieved[:, :1], axis=2) * valid
    per_step = np.linalg.norm(np.diff(achieved, axis=1), axis=2) * valid[:, 1:]
    gripper = replay.obs[:n, :, :3]  # FetchPush's observation starts with grip_pos
    travel = (np.linalg.norm(np.diff(gripper, axis=1), axis=2) * valid[:, 1:]).sum(axis=1)
    reach = (np.linalg.norm(gripper - gripper[:, :1], axis=2) * valid).max(axis=1)
    return {
        "length": lengths,
        "moved": from_start.max(axis=1) > MOVED,
        "max_distance": from_start.max(axis=1),
        "moving_steps": (per_step > STEP_MOVED).sum(axis=1),
        "gripper_travel": travel,
        "gripper_reach": reach,
        "success": replay.successes[np.arange(n), np.maximum(lengths - 1, 0)] > 0,
    }


def print_windows(tables: dict[str, dict[str, np.ndarray]], window: int, start_at: int = 0) -> None:
    """The markdown table per window of env steps (from ``start_at``), then one line per run."""
    names = list(tables)
    header = " | ".join(f"{n}: moved / moving steps / success / gripper path / reach (m)" for n in names)
    print(f"| env steps | {header} |")
    print("|---|" + "---:|" * len(names))
    ends = {n: np.cumsum(t["length"]) for n, t in tables.items()}
    last = max(int(e[-1]) for e in ends.values())
    for start in range(start_at, last, window):
        cells = []
        for n in names:
            t, end = tables[n], ends[n]
            rows = (end > start) & (end <= start + window)
            if not rows.any():
                cells.append("-")
                continue
            moved = t["moved"][rows].mean()
            moving = t["moving_steps"][rows].sum() / t["length"][rows].sum()
            travel, reach = t["gripper_travel"][rows].mean(), t["gripper_reach"][rows].mean()
            success = t["success"][rows].mean()
            cells.append(f"{moved:.3f} / {moving:.4f} / {success:.3f} / {travel:.2f} / {reach:.2f}")
        print(f"| {start // 1000}-{(start + window) // 1000}k | " + " | ".join(cells) + " |")
    for n in names:
        t = tables[n]
        print(
            f"{n}: {len(t['length'])} episodes, {t['length'].sum()} steps; block moved in "
            f"{t['moved'].mean():.3f} of them, {t['moving_steps'].sum()} moving transitions"
        )


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("runs", nargs="+", help="NAME=DB:RESUME_FILE")
    parser.add_argument("--window", type=int, default=10_000, help="env steps per row")
    parser.add_argument("--run-id", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(1)
    tables = {}
    for spec in args.runs:
        name, _, rest = spec.partition("=")
        db, _, resume = rest.partition(":")
        if not (name and db and resume):
            sys.exit(f"expected NAME=DB:RESUME_FILE, got {spec!r}")
        tables[name] = episode_table(db, args.run_id, Path(resume))
    print_windows(tables, args.window)


if __name__ == "__main__":
    main()
