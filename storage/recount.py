"""What a run's counters should say, from the rows it stored: the recount of ``pnoise reap``,
of a sweep retry taking over a dead attempt's claim, and of a run ending without room. SQL
expressions, correlated to ``Run`` where given ``Run.id``; a leaf module (models only), so the
claims, reap and run-store modules can all use it."""

from __future__ import annotations

from typing import Any

from sqlalchemy import ColumnElement, case, func, select

from storage.models import Episode, Run


def stored_train_episodes(run_id: Any) -> ColumnElement[int]:
    """The number of training episodes stored for ``run_id`` (an id, or ``Run.id`` for a
    correlated subquery): what a run's ``train_episodes`` should say."""
    return (
        select(func.count())
        .select_from(Episode)
        .where(Episode.run_id == run_id, Episode.phase == "train")
        .scalar_subquery()
    )


def stored_steps() -> ColumnElement[int]:
    """The run's steps as far as its rows tell (correlated to ``Run``): the last stored
    episode's, when past the heartbeat's count."""
    last = select(func.max(Episode.global_step)).where(Episode.run_id == Run.id).scalar_subquery()
    return case((last > Run.total_steps, last), else_=Run.total_steps)
