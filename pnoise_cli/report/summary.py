"""`pnoise report` (for now): what a database holds, by run status and by env family.

Everything comes from the runs table, whose progress columns (train_episodes, total_steps,
heartbeat) are kept current while runs go, so the summary never scans the episodes table.
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime

from rich.console import Group, RenderableType
from rich.table import Table
from rich.text import Text
from sqlalchemy import func, select
from sqlalchemy.orm import Session

from storage.models import RUN_STATUSES, Run


@dataclass(frozen=True)
class FamilySummary:
    """The runs of one env family. ``envs`` counts distinct env keys (env id with its kwargs)."""

    env_family: str
    runs: int
    envs: int
    agents: int
    explorers: int
    train_episodes: int  # training episodes, summed over runs
    env_steps: int  # training environment steps, summed over runs
    last_activity: datetime | None  # latest end, or heartbeat of a run that has not ended (UTC)


@dataclass(frozen=True)
class DatabaseSummary:
    """Run counts by status (every known status, zeros included) and one entry per env family."""

    by_status: dict[str, int]
    families: list[FamilySummary]

    @property
    def total_runs(self) -> int:
        return sum(self.by_status.values())


def database_summary(session: Session) -> DatabaseSummary:
    """Two grouped queries over runs: counts by status, and per-family totals."""
    counts = dict(session.execute(select(Run.status, func.count()).group_by(Run.status)).all())
    # Known statuses first in their lifecycle order, then anything unexpected so nothing is hidden.
    by_status = {status: int(counts.pop(status, 0)) for status in RUN_STATUSES}
    by_status.update({status: int(n) for status, n in sorted(counts.items())})

    family_stmt = (
        select(
            Run.env_family,
            func.count(),
            func.count(func.distinct(Run.env_key)),
            func.count(func.distinct(Run.agent)),
            func.count(func.distinct(Run.explorer)),
            func.coalesce(func.sum(Run.train_episodes), 0),
            func.coalesce(func.sum(Run.total_steps), 0),
            func.max(func.coalesce(Run.ended, Run.heartbeat)),
        )
        .group_by(Run.env_family)
        .order_by(Run.env_family)
    )
    families = [
        FamilySummary(
            env_family=family,
            runs=int(runs),
            envs=int(envs),
            agents=int(agents),
            explorers=int(explorers),
            train_episodes=int(episodes),
            env_steps=int(steps),
            last_activity=last,
        )
        for family, runs, envs, agents, explorers, episodes, steps, last in session.execute(family_stmt)
    ]
    return DatabaseSummary(by_status=by_status, families=families)


def _format_time(value: datetime | None) -> str:
    return "-" if value is None else value.strftime("%Y-%m-%d %H:%M:%S")


def render_summary(summary: DatabaseSummary) -> RenderableType:
    """Two rich tables (runs by status, runs by env family), or a one-line note for an empty database."""
    if summary.total_runs == 0:
        return Text("the database holds no runs")

    # Columns fold a long value rather than cut it: "2026-12…" is no time (a pipe gets plain
    # rows instead, pnoise_cli.cli.output).
    status_table = Table(title="Runs by status")
    status_table.add_column("Status", overflow="fold")
    status_table.add_column("Runs", justify="right", overflow="fold")
    for status, n in summary.by_status.items():
        status_table.add_row(Text(status), str(n))
    status_table.add_row("total", str(summary.total_runs), style="bold")

    family_table = Table(title="Runs by env family")
    family_table.add_column("Family", overflow="fold")
    for name in ("Runs", "Envs", "Agents", "Explorers", "Train episodes", "Env steps"):
        family_table.add_column(name, justify="right", overflow="fold")
    family_table.add_column("Last activity (UTC)", overflow="fold")
    for f in summary.families:
        family_table.add_row(
            Text(f.env_family),  # Text: a name is never console markup
            str(f.runs),
            str(f.envs),
            str(f.agents),
            str(f.explorers),
            f"{f.train_episodes:,}",
            f"{f.env_steps:,}",
            _format_time(f.last_activity),
        )
    return Group(status_table, family_table)
