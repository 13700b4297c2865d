"""The thesis' experiments, one module per group: every experiment by id, in the thesis' order."""

from __future__ import annotations

from pnoise_cli.experiments.catalog.atari import ATARI, ATARI_LEARNS
from pnoise_cli.experiments.catalog.chain import CHAIN
from pnoise_cli.experiments.catalog.fetch import FETCH
from pnoise_cli.experiments.catalog.mujoco import DENSE, SPARSE
from pnoise_cli.experiments.spec import Experiment

EXPERIMENTS: dict[str, Experiment] = {
    experiment.id: experiment for experiment in (CHAIN, ATARI, ATARI_LEARNS, *DENSE, *SPARSE, *FETCH)
}
