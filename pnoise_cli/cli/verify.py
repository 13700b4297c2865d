"""`pnoise verify`: check the database, its artifacts, stuck runs and orphan files."""

from __future__ import annotations

from datetime import timedelta
from typing import TYPE_CHECKING, Annotated

import typer
from rich.table import Table
from rich.text import Text

from pnoise_cli.cli.app import DbOption, app, stdout, user_errors
from pnoise_cli.cli.output import show

if TYPE_CHECKING:
    from storage.verify import Checked, Problem, Repaired

# storage.reap.DEFAULT_OLDER_THAN_MINUTES, not imported so that `--help` loads no SQLAlchemy.
DEFAULT_OLDER_THAN = 30.0


@app.command()
@user_errors
def verify(
    repair: Annotated[
        bool,
        typer.Option(
            "--repair",
            help="Flag missing or damaged artifacts in the database, mark stuck runs failed and list "
            "orphan files to delete; deletes nothing.",
        ),
    ] = False,
    older_than: Annotated[
        float,
        typer.Option(
            metavar="MINUTES",
            help="A running run without a heartbeat this long counts as stuck (as for reap).",
        ),
    ] = DEFAULT_OLDER_THAN,
    db: DbOption = None,
) -> None:
    """Check the database (integrity, schema version), every checkpoint and recording against its
    stored sha256 and size, runs stuck in "running" and files no row refers to. Exit code 1 when
    anything is wrong (with --repair: anything it could not record), 0 when clean."""
    from pnoise_cli.cli.reap import check_older_than
    from storage.db import open_database
    from storage.verify import Checked, verify_database
    from storage.verify import repair as repair_database

    check_older_than(older_than)  # as for reap: a shorter threshold would call live runs stuck
    checked = Checked()
    with open_database(db, create=False, read_only=not repair) as database:
        problems = verify_database(database, older_than=timedelta(minutes=older_than), checked=checked)
        repaired = repair_database(database, problems) if repair else None
    if problems:
        show(problems_table(problems))
    stdout.print(Text(summary_line(problems, checked)), soft_wrap=True)
    failing = [p for p in problems if p.fails]
    if repaired is not None:
        print_repaired(repaired)
        failing = repaired.remaining + [p for p in failing if p.kind == "orphan"]
    if failing:
        raise typer.Exit(1)


def problems_table(problems: list[Problem]) -> Table:
    """One row per problem. Cells are Text, never markup: paths and stored text are the user's.
    Columns fold rather than cut; ``show`` writes it to a pipe as one tab-separated line per row."""
    table = Table(title="pnoise verify")
    for column in ("problem", "what", "file", "detail"):
        table.add_column(column, overflow="fold")
    for problem in problems:
        kind = f"{problem.kind} (flagged)" if problem.flagged else problem.kind
        table.add_row(Text(kind), Text(problem.subject), Text(problem.path or "-"), Text(problem.detail))
    return table


def summary_line(problems: list[Problem], checked: Checked) -> str:
    checks = (
        f"{_count(checked.checkpoints, 'checkpoint')}, {_count(checked.recordings, 'recording')} and"
        f" {_count(checked.files, 'file')} checked; schema revision {checked.revision or 'none'}"
    )
    failing = sum(p.fails for p in problems)
    known = len(problems) - failing
    if not problems:
        return f"ok: {checks}"
    parts = [_count(failing, "problem")]
    if known:
        parts.append(f"{known} known (flagged by an earlier --repair)")
    return f"{', '.join(parts)}: {checks}"


def print_repaired(repaired: Repaired) -> None:
    def say(line: str) -> None:
        stdout.print(Text(line), soft_wrap=True)

    for problem in repaired.flagged:
        say(f"flagged {problem.subject} in the database: {problem.kind}")
    for problem in repaired.cleared:
        say(f"cleared the flag of {problem.subject}: its file matches its row again")
    for run_id in repaired.marked_failed:
        say(f"marked run {run_id} failed (what it stored is kept)")
    for problem in repaired.remaining:
        say(f"not repaired: {problem.subject}: {problem.detail}")
    if repaired.orphans:
        # One path per line, unwrapped, so that the list can go to `xargs rm` once checked.
        count = len(repaired.orphans)
        say(f"{_count(count, 'orphan file')} no row refers to, kept; delete them if nothing needs them:")
        for path in repaired.orphans:
            say(path)


def _count(n: int, noun: str) -> str:
    return f"{n} {noun}{'' if n == 1 else 's'}"
