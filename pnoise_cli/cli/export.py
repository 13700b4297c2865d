"""`pnoise export`: the runs that pass compare's filters, as a bundle of Parquet files."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Annotated

import typer

from pnoise_cli.cli.app import (
    AgentFilter,
    DbOption,
    EnvFilter,
    ExploreFilter,
    StatusFilter,
    TagFilter,
    app,
    print_note,
    stdout,
    user_errors,
)
from pnoise_cli.cli.common import check_filter_names, compare_filters
from pnoise_cli.errors import UsageError


@app.command()
@user_errors
def export(
    folder: Annotated[str, typer.Argument(metavar="DIR", help="A new or empty folder for the bundle.")],
    env: EnvFilter = None,
    agent: AgentFilter = None,
    explore: ExploreFilter = None,
    tag: TagFilter = None,
    status: StatusFilter = None,
    with_files: Annotated[
        bool,
        typer.Option(
            "--with-files",
            help="Also copy each run's policy checkpoints and recordings (those matching their sha256).",
        ),
    ] = False,
    db: DbOption = None,
) -> None:
    """Write the runs that pass the filters (default: every run, whatever its status), with their
    episodes, evaluations, metrics, checkpoint and recording rows, as Parquet files and a manifest
    in DIR; `pnoise import DIR` loads them into another database."""
    from pnoise_cli.export.bundle import export_bundle
    from storage.db import open_database

    if not folder.strip():
        raise UsageError("the bundle folder is empty: name a folder")
    out = Path(folder).expanduser().absolute()
    # Every status unless asked: an export must not leave runs out silently (compare's default
    # is finished runs only); the line it prints counts each status.
    filters = dataclasses.replace(
        compare_filters(env, agent, explore, tag, status),
        status=[s.value for s in status] if status else None,
    )
    with open_database(db, create=False, read_only=True) as database:
        with database.session() as session:
            check_filter_names(session, filters)
        summary = export_bundle(database, filters, out, with_files=with_files)
    statuses = ", ".join(f"{n} {s}" for s, n in summary.by_status.items())
    rows = ", ".join(f"{n} {name}" for name, n in summary.rows.items() if name != "runs")
    files = f"; {summary.files_copied} files copied" if with_files else ""
    stdout.print(
        f"exported {summary.rows['runs']} runs ({statuses}) to {out}: {rows}{files}"
        f" ({summary.bytes / 1e6:.2f} MB)",
        markup=False,
        highlight=False,
        soft_wrap=True,
    )
    for skipped in summary.files_skipped:
        print_note(f"warning: not copied: {skipped}; `pnoise verify` checks the data folder")
