"""Runs whose process is gone. A run killed hard (SIGKILL, a lost machine) never gets to record
how it ended: it stays "running" with a heartbeat that stopped. ``pnoise reap`` finds such runs
by their stale heartbeat and marks them failed; their episodes, evaluations, metrics, recordings
and checkpoints stay as they are.

A live run heartbeats every few seconds (``training.HEARTBEAT_SECONDS``, checked between
training episodes), so only a heartbeat far older than that says the process is gone. The update
is conditional on the status and the heartbeat, so a run that heartbeats after it was listed is
left running. Heartbeats carry the clock of the run's host: with runs on several machines (one
PostgreSQL database) their clocks must agree to well within the threshold.

A run trained by a sweep has a claim on its cell (``storage.claims``) heartbeated by a thread of
its worker, all the way through long episodes: while that claim heartbeats the run is alive and
is never marked. A claim whose heartbeat died is released, so a later sweep trains the cell again.
Marking a run recounts its training episodes from the rows it stored (its last heartbeat's count
is older).
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime, timedelta
from typing import Any, cast

from sqlalchemy import ColumnElement, exists, select, update
from sqlalchemy.engine import CursorResult
from sqlalchemy.orm import Session

from storage.db import Database
from storage.models import Claim, Run, utcnow
from storage.recount import stored_steps, stored_train_episodes


@dataclass(frozen=True)
class StaleRun:
    """A "running" run with a stale heartbeat, as listed."""

    id: int
    agent: str
    explorer: str
    env_key: str
    seed: int
    host: str
    heartbeat: datetime  # UTC, as stored


def cutoff_before(older_than: timedelta, now: datetime | None = None) -> datetime:
    """The time a heartbeat must be older than, for ``older_than`` before ``now`` (UTC)."""
    now = utcnow() if now is None else now
    try:
        return now - older_than
    except OverflowError:
        return datetime.min  # further back than any date: no heartbeat is older


def stale_runs(db: Database, cutoff: datetime) -> list[StaleRun]:
    """The runs still "running" whose last heartbeat is before ``cutoff``, oldest first."""
    query = (
        select(Run.id, Run.agent, Run.explorer, Run.env_key, Run.seed, Run.host, Run.heartbeat)
        .where(Run.status == "running", Run.heartbeat < cutoff, ~_claim_alive(cutoff))
        .order_by(Run.heartbeat, Run.id)
    )
    with db.session() as session:
        return [StaleRun(*row) for row in session.execute(query)]


def _claim_alive(cutoff: datetime) -> ColumnElement[bool]:
    """The run's sweep worker still heartbeats the run's claim: the process is alive."""
    return exists().where(Claim.run_id == Run.id, Claim.state == "active", Claim.heartbeat >= cutoff)


def reap_error(heartbeat: datetime) -> str:
    return f"no heartbeat since {format_utc(heartbeat)} (process gone?); marked by pnoise reap"


def format_utc(moment: datetime) -> str:
    return f"{moment.isoformat(sep=' ', timespec='seconds')} UTC"


def mark_failed(db: Database, runs: list[StaleRun], cutoff: datetime) -> list[StaleRun]:
    """Mark ``runs`` failed in one transaction and return those marked. Each update holds only
    while the run is still "running" with the heartbeat it was listed with (so before ``cutoff``):
    one that heartbeated or ended since it was listed is left alone, and so is one whose claim
    heartbeated. ``ended`` becomes the last heartbeat, the last time the run was known to be
    alive; ``train_episodes`` and ``total_steps`` are recounted from the stored episodes."""

    def work(session: Session) -> list[StaleRun]:
        marked: list[StaleRun] = []
        for run in runs:
            statement = (
                update(Run)
                .where(
                    Run.id == run.id,
                    Run.status == "running",
                    Run.heartbeat == run.heartbeat,
                    Run.heartbeat < cutoff,
                    ~_claim_alive(cutoff),
                )
                .values(
                    status="failed",
                    error=reap_error(run.heartbeat),
                    ended=run.heartbeat,
                    train_episodes=stored_train_episodes(Run.id),
                    total_steps=stored_steps(),
                )
            )
            # Cast: Session.execute is typed as returning Result, but an UPDATE gives a
            # CursorResult, whose rowcount says whether the row still matched.
            result = cast("CursorResult[Any]", session.execute(statement))
            if result.rowcount == 1:
                marked.append(run)
        return marked

    return db.write(work) if runs else []
