"""`pnoise sweep --population K`: the sweep's cells in populations of up to K, one population
per worker task (``population/population.py``), each cell still claimed, skipped, finished and
reported on its own as ``worker`` does for one.

A cell whose interrupted or failed run has a resume checkpoint (a population killed hard, a
stopped sweep, run again) is resumed as a member of the population, on its run's row, from that
checkpoint (``population/resume.py``), beside the fresh cells: so a population of 12 killed at 58 %
goes on as one population, not as 12 single runs one after the other (a population step of 12
DDPG members costs ~4.5 single steps). Each member stores what its uninterrupted single run
stores; one whose resume is refused starts over as a fresh member, and ``--restart`` starts every
cell over."""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Sequence
from concurrent.futures import Future
from contextlib import suppress
from typing import Any

import torch

from pnoise_cli.config.run_config import RunConfig
from pnoise_cli.errors import UsageError
from pnoise_cli.population.checks import check_population, input_width, population_key
from pnoise_cli.population.member import MemberTrainer
from pnoise_cli.population.population import Population
from pnoise_cli.population.resume import resumed_member
from pnoise_cli.sweep.worker import CellOutcome, claim_or_say_why, task_watch
from storage.claims import CellClaim, beat, claim_for_next_run, finish_claim, release_claim
from storage.db import Database, open_database
from storage.run_queries import find_resumable


def populations(todo: Sequence[RunConfig], size: int, memory: float | None = None) -> list[list[RunConfig]]:
    """The cells grouped by ``population_key``, cut into populations of at most ``size``;
    refuses, in one line, cells that cannot train in a population, and a population that would
    not fit in memory (``memory`` bytes, where given: a Ray cluster's
    largest node; else what this machine has available).

    Within a group the cells keep sweep order, explorer by explorer: cells of one explorer tend
    to run about as long (on the chain, parameter noise solves within a few hundred episodes
    where eps-greedy mostly runs to the cap from n = 31 on, docs/results/causes/chain-eps-none.md),
    so its populations stay full longer; a population runs at the width of its members still
    running."""
    if size < 1:
        raise UsageError(f"--population must be >= 1, got {size}")
    groups: dict[Any, list[RunConfig]] = defaultdict(list)
    for config in todo:
        groups[population_key(config)].append(config)
    explorers = {c.explorer_name: i for i, c in reversed(list(enumerate(todo)))}  # first appearance
    for cells in groups.values():
        cells.sort(key=lambda c: explorers[c.explorer_name])
    chunks = [cells[i : i + size] for cells in groups.values() for i in range(0, len(cells), size)]
    # Members of one input width (the chain's n) side by side: the first layer is batched per
    # run of one width (``population.mlp.Net.widths``).
    chunks = [sorted(chunk, key=input_width) for chunk in chunks]
    for chunk in chunks:
        if memory is None:
            check_population(chunk)
        else:
            check_population(chunk, int(memory), "on the largest Ray node")
    return chunks


def cell_futures(future: Future[Any], cells: int) -> list[Future[Any]]:
    """A population's future as one finished future per cell, for ``progress.report_cell``: its
    outcome, or the population's error for every cell when the population as a whole failed."""
    out: list[Future[Any]] = []
    error = future.exception()
    outcomes = None if error is not None else future.result()
    for i in range(cells):
        done: Future[Any] = Future()
        if error is not None:
            done.set_exception(error)
        else:
            assert outcomes is not None  # only a stopped sweep skips cells
            done.set_result(outcomes[i])
        out.append(done)
    return out


def run_population_cells(
    configs: list[RunConfig], db: str | None, tag: str | None, restart: bool, device: str | None = None
) -> list[CellOutcome] | None:
    """Worker entry point (``worker.run_one_cell`` for a population): None when the sweep was
    stopped before it started."""
    watch = task_watch()
    if watch is None:
        return None
    with watch.cell():
        return train_claimed_population(configs, db, tag, restart, device)


def train_claimed_population(
    configs: list[RunConfig], db: str | None, tag: str | None, restart: bool, device: str | None = None
) -> list[CellOutcome]:
    """Claim each cell; train the claimed ones as one population, a cell with a resumable run
    (unless ``restart``) as a member resumed on that run; finish or release each claim as its
    member ended."""
    outcomes: dict[int, CellOutcome] = {}
    with open_database(db) as database:
        claimed: list[tuple[int, CellClaim]] = []
        for i, config in enumerate(configs):
            claim = claim_or_say_why(database, config)
            if isinstance(claim, CellClaim):
                claimed.append((i, claim))
            else:
                outcomes[i] = CellOutcome(None, "skipped", note=claim.describe())
        notes: dict[int, str] = {}  # position in the population -> the note for its cell's line
        try:
            cells = [configs[i] for i, _ in claimed]
            resumable = {} if restart else resumable_runs(database, cells)
            claims = [c for _, c in claimed]
            results = train_members(database, cells, claims, tag, device, resumable, notes)
        except BaseException:
            for _, claim in claimed:
                with suppress(Exception):
                    release_claim(database, claim)
            raise
        for position, ((i, claim), result) in enumerate(zip(claimed, results, strict=True)):
            if result.status == "finished":
                finish_claim(database, claim, result.run_id)
            else:
                release_claim(database, claim)
            solved, to_solve = result.solved, result.episodes_to_solve
            outcomes[i] = CellOutcome(result.run_id, result.status, solved, to_solve, notes.get(position))
    return [outcomes[i] for i in range(len(configs))]


def resumable_runs(database: Database, cells: list[RunConfig]) -> dict[int, int]:
    """Position -> the id of that cell's interrupted or failed run with a resume checkpoint."""
    found = {i: find_resumable(database, config.config_hash()) for i, config in enumerate(cells)}
    return {i: run_id for i, run_id in found.items() if run_id is not None}


def train_members(
    database: Database,
    configs: list[RunConfig],
    claims: list[CellClaim],
    tag: str | None,
    device: str | None = None,
    resumable: dict[int, int] | None = None,
    notes: dict[int, str] | None = None,
) -> list[Any]:
    """The population of ``configs`` (on ``device``; None: the CPU), each member's row linked to
    its cell's claim, the claims heartbeating while it trains. ``resumable``: position -> the run
    that member resumes on (``population.resume``; one that cannot be resumed starts over as a
    fresh member), with its note in ``notes``."""
    if not configs:
        return []
    resuming: dict[int, int] = resumable or {}
    said: dict[int, str] = notes if notes is not None else {}

    class ClaimedPopulation(Population):
        def create_member(
            self, config: RunConfig, position: int, tag: str | None, population: dict[str, Any]
        ) -> MemberTrainer:
            with claim_for_next_run(claims[position]):  # the row made or reopened links the claim
                run_id = resuming.get(position)
                if run_id is not None:
                    member, said[position] = resumed_member(self.db, run_id, position, population)
                    if member is not None:
                        return member
                return super().create_member(config, position, tag, population)

    population = ClaimedPopulation(
        configs, database, tag=tag, device=None if device is None else torch.device(device)
    )

    def beat_claims() -> None:
        for claim in claims:
            with suppress(Exception):  # a database busy for long: the next beat tries again
                beat(database, claim)

    population.on_heartbeat = beat_claims
    return population.run()
