"""`pnoise reap`: mark failed the runs left "running" by a process that is gone."""

from __future__ import annotations

import math
from datetime import timedelta
from typing import Annotated

import typer

from pnoise_cli.cli.app import DbOption, app, stdout, user_errors
from pnoise_cli.errors import UsageError
from storage.reap import DEFAULT_OLDER_THAN_MINUTES


@app.command()
@user_errors
def reap(
    older_than: Annotated[
        float,
        typer.Option(
            metavar="MINUTES",
            help="Only runs whose last heartbeat is older than this (runs heartbeat every 5 s).",
        ),
    ] = DEFAULT_OLDER_THAN_MINUTES,
    dry_run: Annotated[bool, typer.Option(help="List the runs it would mark; change nothing.")] = False,
    db: DbOption = None,
) -> None:
    """Mark failed the runs left "running" by a process that is gone (killed hard, machine lost):
    those without a heartbeat for --older-than minutes. What they stored is kept."""
    from storage.db import open_database
    from storage.models import utcnow
    from storage.reap import cutoff_before, format_utc, mark_failed, stale_runs

    if not math.isfinite(older_than) or older_than <= 0:
        raise UsageError(f"--older-than must be a positive number of minutes, got {older_than:g}")
    now = utcnow()
    cutoff = cutoff_before(timedelta(minutes=older_than), now)
    with open_database(db, create=False) as database:
        listed = stale_runs(database, cutoff)
        marked = listed if dry_run else mark_failed(database, listed, cutoff)
    if not listed:
        stdout.print(
            f"no running run without a heartbeat for {older_than:g} minutes", highlight=False, soft_wrap=True
        )
        return
    for run in marked:
        stdout.print(
            f"run {run.id} {run.agent} + {run.explorer} {run.env_key} seed {run.seed} on {run.host}: "
            f"no heartbeat since {format_utc(run.heartbeat)} ({format_age(now - run.heartbeat)} ago)",
            highlight=False,
            markup=False,
            soft_wrap=True,
        )
    for run_id in sorted({r.id for r in listed} - {r.id for r in marked}):
        stdout.print(
            f"run {run_id} heartbeated or ended since it was listed: left as it is",
            highlight=False,
            soft_wrap=True,
        )
    runs = f"{len(marked)} run{'' if len(marked) == 1 else 's'}"
    if dry_run:
        stdout.print(f"dry run: {runs} would be marked failed", highlight=False, soft_wrap=True)
    else:
        stdout.print(f"marked {runs} failed", highlight=False, soft_wrap=True)


def format_age(age: timedelta) -> str:
    """'40 s', '25 min', '3.5 h', '12 days': how long ago, at the scale that reads best."""
    seconds = age.total_seconds()
    if seconds < 120:
        return f"{seconds:.0f} s"
    if seconds < 120 * 60:
        return f"{seconds / 60:.0f} min"
    if seconds < 48 * 3600:
        return f"{seconds / 3600:.1f} h"
    return f"{seconds / 86400:.0f} days"
