"""What one resume checkpoint costs (issue #12): its size and seconds with the replay buffer
full (or filled to FILL), and its share of training time at a few checkpoint_every_steps,
measured on the same trainer (training steps/s with learning on).

    python benchmarks/checkpoint_cost.py CASE [FILL]
    python benchmarks/checkpoint_cost.py atari-pong 1000000   # 7 GB in memory and on disk

The replay is marked filled without training to fill it (its arrays are allocated and zero;
size and write time do not depend on the values), so a 1M-frame case takes a minute, not days.
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

from pnoise_cli.registry import resolve_config
from pnoise_cli.training.loop import Trainer
from storage.db import open_database

CASES = {
    "dqn-chain": ("dqn", "param", "Chain-v0", {"n": 10}, {}),
    "ddpg-halfcheetah": ("ddpg", "param", "HalfCheetah-v5", {}, {}),
    "her-fetchreach": ("her", "param", "FetchReach-v4", {}, {}),
    "atari-pong": ("dqn", "param", "Pong", {}, {"agent.learning_starts_steps": 0}),
}
#: Training steps timed after the checkpoints, per case.
TIMED_STEPS = {"dqn-chain": 5000, "ddpg-halfcheetah": 2000, "her-fetchreach": 3200, "atari-pong": 1000}


def mark_filled(replay: object, fill: int | None) -> None:
    """Make the replay report ``fill`` (default: its capacity) stored transitions."""
    r: object = replay
    if hasattr(r, "written"):  # Atari's frame replay
        n = fill or r.capacity  # type: ignore[attr-defined]
        r.written, r.size = n, n - 4  # type: ignore[attr-defined]
        r.valid[: n - 4] = True  # type: ignore[attr-defined]
    elif hasattr(r, "stored_episodes"):  # HER's episode replay
        r.stored_episodes = r.max_episodes  # type: ignore[attr-defined]
        r.lengths[:] = r.horizon  # type: ignore[attr-defined]
    else:
        r.size = fill or r.capacity  # type: ignore[attr-defined]


def main() -> None:
    name = sys.argv[1]
    fill = int(sys.argv[2]) if len(sys.argv) > 2 else None
    agent, explorer, env, kwargs, sets = CASES[name]
    if name == "atari-pong" and fill is not None:
        sets = {**sets, "agent.buffer_size": max(fill, 100_000)}
    overrides = {**sets, "protocol.checkpoint_every_steps": 0}
    config = resolve_config(agent, explorer, env, kwargs, 0, overrides, None, 10**9)
    folder = Path(tempfile.mkdtemp(prefix="pnoise-checkpoint-cost-"))
    db = open_database(str(folder / "cost.db"))
    trainer = Trainer(config, db, show_progress=False)
    obs, _ = trainer.envs.reset(seed=trainer.seeds.env)
    for k in range(trainer.num_envs):
        trainer.start_episode(k)
    mark_filled(trainer.agent.replay, fill)  # type: ignore[attr-defined]
    seconds = []
    for _ in range(3):
        trainer.global_step += 1
        started = time.perf_counter()
        trainer.save_resume_point(obs)
        seconds.append(time.perf_counter() - started)
    (newest,) = sorted((folder / "cost-data" / "runs" / "1").glob("resume-*"))
    size = newest.stat().st_size
    trainer._resumed_obs = obs  # run() continues from these observations without a reset
    steps = TIMED_STEPS[name]
    trainer.config.protocol.steps = trainer.global_step + steps
    started = time.perf_counter()
    trainer.run()
    steps_per_second = steps / (time.perf_counter() - started)
    best = min(seconds)
    for every in (100_000, 250_000, 1_000_000):
        share = best / (best + every / steps_per_second)
        print(f"{name}: every {every} steps: {100 * share:.2f} % of training time")
    print(
        f"{name}: size {size / 1e6:.1f} MB, seconds {', '.join(f'{s:.2f}' for s in seconds)},"
        f" training {steps_per_second:.0f} steps/s"
    )


if __name__ == "__main__":
    main()
