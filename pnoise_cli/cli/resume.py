"""`pnoise resume RUN_ID`: continue an interrupted, failed or dead run from its last resume
checkpoint, with the same id, config hash and code version (``training.resume``)."""

from __future__ import annotations

from typing import TYPE_CHECKING, Annotated

import typer

from pnoise_cli.cli.app import DbOption, app, user_errors
from storage.heartbeat import DEFAULT_OLDER_THAN_MINUTES

if TYPE_CHECKING:
    from pnoise_cli.training.loop import Trainer
    from storage.db import Database


@app.command()
@user_errors
def resume(
    run_id: Annotated[int, typer.Argument(help="The run to continue.", show_default=False)],
    force: Annotated[
        bool,
        typer.Option(
            "--force", help="Resume even if this is another code version than the run's (stored as such)."
        ),
    ] = False,
    older_than: Annotated[
        float,
        typer.Option(
            help="A run still marked running is resumed only when its heartbeat is older than this"
            " many minutes (its process is gone), as for `pnoise reap`.",
        ),
    ] = DEFAULT_OLDER_THAN_MINUTES,
    db: DbOption = None,
    quiet: Annotated[
        bool, typer.Option("--quiet", "-q", help="No progress bar; print only the run id.")
    ] = False,
) -> None:
    """Continue a run (interrupted, failed, or running with a dead heartbeat) from its last resume
    checkpoint: what it stored after that checkpoint is replaced, so the run ends as if it had
    never stopped. A finished run, or one without a usable resume checkpoint, is refused."""
    from pnoise_cli.cli.reap import check_older_than
    from pnoise_cli.cli.train import run_and_report
    from pnoise_cli.training.resume import start_resumed

    check_older_than(older_than)

    def reopened(database: Database) -> Trainer:
        return start_resumed(
            database, run_id, force=force, older_than_minutes=older_than, show_progress=not quiet
        )

    run_and_report(db, reopened, quiet, create=False)
