"""`pnoise report`: what the database holds; an HTML report with the thesis' figures; a saved
baseline of the final returns, and a check of today's runs against one."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Literal

import typer

from pnoise_cli.cli.app import (
    AgentFilter,
    ByOption,
    DbOption,
    EnvFilter,
    ExploreFilter,
    StatusFilter,
    TagFilter,
    app,
    stderr,
    stdout,
    user_errors,
)
from pnoise_cli.cli.common import compare_filters, group_fields
from pnoise_cli.errors import UsageError

if TYPE_CHECKING:
    from sqlalchemy.orm import Session

    from pnoise_cli.report.compare import CompareFilters


@app.command()
@user_errors
def report(
    html: Annotated[
        str | None,
        typer.Option("--out", "--html", help="Write the HTML report and its figures to this folder."),
    ] = None,
    save_baseline: Annotated[
        str | None, typer.Option(help="Save the per-cell final returns as a baseline JSON file.")
    ] = None,
    check: Annotated[
        str | None,
        typer.Option(help="Compare with a saved baseline; exit 1 when a cell got significantly worse."),
    ] = None,
    alpha: Annotated[
        float, typer.Option(help="Significance level of --check (one-sided Mann-Whitney).")
    ] = 0.05,
    holm: Annotated[bool, typer.Option("--holm", help="Holm-correct --check across cells.")] = False,
    env: EnvFilter = None,
    agent: AgentFilter = None,
    explore: ExploreFilter = None,
    tag: TagFilter = None,
    status: StatusFilter = None,
    by: ByOption = None,
    db: DbOption = None,
) -> None:
    """What the database holds; with --out, a self-contained HTML report with the thesis' figures."""
    from pnoise_cli.report.baseline import save_baseline as write_baseline
    from pnoise_cli.report.html import write_report
    from pnoise_cli.report.summary import database_summary, render_summary
    from storage.db import open_database

    if not 0 < alpha < 1:
        raise UsageError(f"--alpha must be between 0 and 1, got {alpha}")
    if check is not None and not Path(check).is_file():
        raise UsageError(f"no baseline file at {check}")
    filters = compare_filters(env, agent, explore, tag, status)
    any_filter = any((env, agent, explore, tag, status))
    fields = group_fields(by)
    regressed = False
    with open_database(db, create=False) as database, database.session() as session:
        stdout.print(render_summary(database_summary(session)))
        try:
            if html is not None:
                path = write_report(session, database.data_dir, Path(html), filters, by=fields)
                stdout.print(f"report written to {path}", markup=False)
            if save_baseline is not None:
                write_baseline(session, Path(save_baseline), filters, fields)
                stdout.print(f"baseline saved to {save_baseline}", markup=False)
            if check is not None:
                correction: Literal["none", "holm"] = "holm" if holm else "none"
                regressed = check_baseline(session, check, filters if any_filter else None, alpha, correction)
        except ValueError as exc:
            raise UsageError(str(exc)) from None
    if regressed:
        raise typer.Exit(1)


def check_baseline(
    session: Session,
    check: str,
    chosen: CompareFilters | None,
    alpha: float,
    correction: Literal["none", "holm"],
) -> bool:
    """``--check``: print the cells significantly worse than the baseline (and the baseline's
    cells without runs now); True when there is one."""
    from pnoise_cli.report.baseline import check_against_baseline, missing_cells

    regressions = check_against_baseline(session, Path(check), chosen, alpha=alpha, correction=correction)
    for missing in missing_cells(session, Path(check), chosen):
        stderr.print(f"warning: baseline cell {missing} has no runs now", markup=False, highlight=False)
    for regression in regressions:
        stderr.print(regression.describe(), markup=False, highlight=False)
    if not regressions:
        stdout.print(f"no cell is significantly worse than {check}", markup=False)
    return bool(regressions)
