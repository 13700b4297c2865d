"""CPU time of the chain cells of one length as single runs and as one population.

    python docs/results/scripts/population_vs_single.py N [N ...]

For each N: the six cells of the chain figure (DQN + param and DQN + eps-greedy, seeds 0-2, the
chain protocol with its solve rule and cap) trained one after the other as single runs
(``Trainer.run()``), then as one population (``Population.run()``), in this process, into a
temporary database, on one thread. Prints the process CPU time of both and their ratio.
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[3]))  # pnoise_cli, envs, storage

from pnoise_cli.registry import resolve_config
from pnoise_cli.training.loop import Trainer
from pnoise_cli.training.population import Population
from storage.db import open_database


def main() -> None:
    torch.set_num_threads(1)
    for n in [int(arg) for arg in sys.argv[1:]]:
        configs = [
            resolve_config("dqn", explorer, "Chain-v0", {"n": n}, seed, {})
            for explorer in ("param", "eps-greedy")
            for seed in range(3)
        ]
        with tempfile.TemporaryDirectory() as tmp:
            db = open_database(str(Path(tmp) / "runs.db"))
            try:
                start = time.process_time()
                steps = 0
                for config in configs:
                    trainer = Trainer(config, db, show_progress=False)
                    trainer.run()
                    steps += trainer.global_step
                single = time.process_time() - start
                start = time.process_time()
                Population(configs, db).run()
                population = time.process_time() - start
            finally:
                db.close()
        print(
            f"n={n}: {steps} env steps; single runs {single:.1f} s CPU, population {population:.1f} s CPU,"
            f" ratio {single / population:.2f}",
            flush=True,
        )


if __name__ == "__main__":
    main()
