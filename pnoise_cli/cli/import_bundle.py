"""`pnoise import`: a bundle written by `pnoise export` loaded into a database."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from pnoise_cli.cli.app import DbOption, app, stdout, user_errors


@app.command("import")
@user_errors
def import_(
    folder: Annotated[str, typer.Argument(metavar="DIR", help="A bundle written by `pnoise export`.")],
    db: DbOption = None,
) -> None:
    """Load a bundle into the database (SQLite or PostgreSQL; created if new) in one transaction.
    Runs are matched by uuid: one already there with the same content is skipped, so importing
    twice adds nothing. A damaged bundle, a newer schema or a run that clashes is refused."""
    from pnoise_cli.export.import_bundle import import_bundle, read_bundle
    from storage.db import open_database

    bundle = read_bundle(Path(folder).expanduser().absolute())  # checked whole before the database opens
    with open_database(db) as database:
        summary = import_bundle(database, bundle)
        where = database.where
    rows = ", ".join(f"{n} {name}" for name, n in summary.rows.items())
    files = f", {summary.files_copied} files" if summary.files_copied else ""
    stdout.print(
        f"imported {summary.imported} runs into {where} ({rows}{files}); "
        f"{summary.skipped} already there with the same content, skipped",
        markup=False,
        highlight=False,
        soft_wrap=True,
    )
