"""`pnoise compare`: one row per (env, agent, explorer) with the outcome of its runs across seeds.

The database is read with a single query: one row per matching run, with its count of solved
training episodes computed in SQL by a correlated subquery (it uses the (run_id, phase, index)
index, so a filter to a few runs never scans the whole episodes table). Medians and quartiles are
then taken in Python over those per-run values, since SQLite has no percentile function.
"""

from __future__ import annotations

import csv
import io
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

from rich.table import Table
from rich.text import Text
from sqlalchemy import func, or_, select
from sqlalchemy.orm import Session

from pnoise_cli.stats import Summary, median, summarize
from storage.models import Episode, Run

Format = Literal["table", "csv", "json", "markdown"]
FORMATS: tuple[str, ...] = ("table", "csv", "json", "markdown")


@dataclass
class CompareFilters:
    """Which runs enter the comparison. None (or an empty list) means no restriction on that field.

    ``env`` matches either the env id ("Chain-v0") or the canonical env key ("Chain-v0(n=20)").
    ``status`` defaults to finished runs only: a running or crashed run has not reached its
    episode cap, so counting it would bias the episodes-to-solve median.
    """

    env: list[str] | None = None
    agent: list[str] | None = None
    explorer: list[str] | None = None
    tag: list[str] | None = None
    status: list[str] | None = field(default_factory=lambda: ["finished"])


@dataclass(frozen=True)
class CompareRow:
    """The runs of one (env_key, agent, explorer) cell, summarized across seeds.

    Episode counts are training episodes. ``median_episodes_to_solve`` counts each unsolved run at
    its episode cap (``config.protocol.episodes``), so it is a lower bound whenever
    ``unsolved_at_cap`` > 0; ``cap`` is the largest cap among the cell's runs (None if unknown).
    """

    env_family: str
    env_id: str
    env_kwargs: dict[str, Any]
    env_key: str
    agent: str
    explorer: str
    runs: int
    final_return: Summary  # over runs with a final evaluation return
    solved_runs: int
    median_episodes_to_solve: float | None
    unsolved_at_cap: int
    cap: int | None
    median_solved_train_episodes: float | None


def _run_query(filters: CompareFilters) -> Any:
    """The per-run SELECT: outcome columns, episode cap and solved-training-episode count."""
    solved_train = (
        select(func.count(Episode.id))
        .where(Episode.run_id == Run.id, Episode.phase == "train", Episode.solved.is_(True))
        .correlate(Run)
        .scalar_subquery()
    )
    stmt = select(
        Run.env_family,
        Run.env_id,
        Run.env_kwargs,
        Run.env_key,
        Run.agent,
        Run.explorer,
        Run.final_eval_return,
        Run.solved,
        Run.episodes_to_solve,
        Run.train_episodes,
        Run.config[("protocol", "episodes")].as_integer().label("cap"),
        solved_train.label("solved_train"),
    )
    if filters.env:
        stmt = stmt.where(or_(Run.env_id.in_(filters.env), Run.env_key.in_(filters.env)))
    if filters.agent:
        stmt = stmt.where(Run.agent.in_(filters.agent))
    if filters.explorer:
        stmt = stmt.where(Run.explorer.in_(filters.explorer))
    if filters.tag:
        stmt = stmt.where(Run.tag.in_(filters.tag))
    if filters.status:
        stmt = stmt.where(Run.status.in_(filters.status))
    return stmt


def _value_key(value: Any) -> tuple[int, Any]:
    """Orders kwargs values numbers-first and numerically (10 < 100), then strings, then the rest."""
    if isinstance(value, bool | int | float):
        return (0, float(value))
    if isinstance(value, str):
        return (1, value)
    return (2, json.dumps(value, sort_keys=True))


def _kwargs_key(kwargs: dict[str, Any] | None) -> tuple[tuple[str, tuple[int, Any]], ...]:
    return tuple((name, _value_key(value)) for name, value in sorted((kwargs or {}).items()))


def _row_sort_key(row: CompareRow) -> tuple[Any, ...]:
    # env_key last among the env fields only breaks ties between kwargs that compare equal.
    return (row.env_family, row.env_id, _kwargs_key(row.env_kwargs), row.env_key, row.agent, row.explorer)


def compare_rows(session: Session, filters: CompareFilters | None = None) -> list[CompareRow]:
    """One CompareRow per (env_key, agent, explorer) among the runs that pass ``filters``, sorted by
    env family, env id, env kwargs (numerically), agent and explorer."""
    filters = filters if filters is not None else CompareFilters()
    cells: dict[tuple[str, str, str], list[Any]] = {}
    for run in session.execute(_run_query(filters)):
        cells.setdefault((run.env_key, run.agent, run.explorer), []).append(run)

    rows = []
    for (env_key, agent, explorer), runs in cells.items():
        to_solve: list[float] = []
        at_cap = 0
        for run in runs:
            if run.solved and run.episodes_to_solve is not None:
                to_solve.append(run.episodes_to_solve)
                continue
            # An episode-capped run that never solved needed more than its cap; a step-capped
            # protocol has no episode cap, so the episodes it did run are the bound instead.
            bound = run.cap if run.cap is not None else run.train_episodes
            to_solve.append(bound)
            at_cap += 1
        caps = [run.cap for run in runs if run.cap is not None]
        first = runs[0]
        rows.append(
            CompareRow(
                env_family=first.env_family,
                env_id=first.env_id,
                env_kwargs=dict(first.env_kwargs or {}),
                env_key=env_key,
                agent=agent,
                explorer=explorer,
                runs=len(runs),
                final_return=summarize(r.final_eval_return for r in runs if r.final_eval_return is not None),
                solved_runs=sum(1 for r in runs if r.solved),
                median_episodes_to_solve=median(to_solve),
                unsolved_at_cap=at_cap,
                cap=max(caps) if caps else None,
                median_solved_train_episodes=median(r.solved_train for r in runs),
            )
        )
    rows.sort(key=_row_sort_key)
    return rows


def empty_message(filters: CompareFilters | None = None) -> str:
    """What to print when no run matches, naming the statuses that were asked for."""
    statuses = (filters or CompareFilters()).status
    if not statuses:
        return "no runs match"
    return f"no {'/'.join(statuses)} runs match"


# -- formatting -------------------------------------------------------------------------------

MISSING = "-"
COLUMNS: tuple[str, ...] = (
    "Env",
    "Agent",
    "Explorer",
    "Runs",
    "Final return median [q25, q75]",
    "Solved k/n",
    "Episodes to solve (median)",
    "Solved train eps (median)",
)
# Columns whose cells are numbers, right-aligned in the rich and markdown tables.
NUMERIC_COLUMNS = frozenset(COLUMNS[3:])


def format_number(value: float | None) -> str:
    """A human-readable number: integers without decimals, others with at most 3 decimals (trailing
    zeros dropped), tiny nonzero values with 3 significant digits so they do not print as 0."""
    if value is None:
        return MISSING
    if not math.isfinite(value):
        return str(value)
    if value == int(value):
        return str(int(value))
    if abs(value) < 1e-3:
        return f"{value:.3g}"
    return f"{value:.3f}".rstrip("0").rstrip(".")


def format_final_return(summary: Summary) -> str:
    """The final evaluation return as 'median [q25, q75]'; '-' when no run of the cell has one."""
    if summary.n == 0:
        return MISSING
    return f"{format_number(summary.median)} [{format_number(summary.q25)}, {format_number(summary.q75)}]"


def format_episodes_to_solve(row: CompareRow) -> str:
    """The median, flagged when unsolved runs were counted at the cap: "230 (1 at cap)"; with ">="
    when the median itself rests on capped runs (at least half of them), ">=2000 (all at cap)"."""
    text = format_number(row.median_episodes_to_solve)
    if row.unsolved_at_cap == 0 or row.median_episodes_to_solve is None:
        return text
    if row.unsolved_at_cap == row.runs:
        return f">={text} (all at cap)"
    # With half or more of the values censored at the cap, the median is a lower bound.
    prefix = ">=" if 2 * row.unsolved_at_cap >= row.runs else ""
    return f"{prefix}{text} ({row.unsolved_at_cap} at cap)"


def _display_cells(row: CompareRow) -> list[str]:
    return [
        row.env_key,
        row.agent,
        row.explorer,
        str(row.runs),
        format_final_return(row.final_return),
        f"{row.solved_runs}/{row.runs}",
        format_episodes_to_solve(row),
        format_number(row.median_solved_train_episodes),
    ]


def to_records(rows: Sequence[CompareRow]) -> list[dict[str, Any]]:
    """Flat machine-readable records, one per row: numbers as numbers, None for missing."""
    return [
        {
            "env_key": row.env_key,
            "env_family": row.env_family,
            "env_id": row.env_id,
            "agent": row.agent,
            "explorer": row.explorer,
            "runs": row.runs,
            "final_return_n": row.final_return.n,
            "final_return_median": row.final_return.median,
            "final_return_q25": row.final_return.q25,
            "final_return_q75": row.final_return.q75,
            "solved_runs": row.solved_runs,
            "episodes_to_solve_median": row.median_episodes_to_solve,
            "unsolved_at_cap": row.unsolved_at_cap,
            "cap": row.cap,
            "solved_train_episodes_median": row.median_solved_train_episodes,
        }
        for row in rows
    ]


# The keys of to_records, in order: the csv header.
RECORD_FIELDS: tuple[str, ...] = (
    "env_key",
    "env_family",
    "env_id",
    "agent",
    "explorer",
    "runs",
    "final_return_n",
    "final_return_median",
    "final_return_q25",
    "final_return_q75",
    "solved_runs",
    "episodes_to_solve_median",
    "unsolved_at_cap",
    "cap",
    "solved_train_episodes_median",
)


def render_table(rows: Sequence[CompareRow]) -> Table:
    """A rich Table titled "pnoise compare"."""
    table = Table(title="pnoise compare")
    # Text, not str: rich would read "[q25, q75]" (or brackets in an env key) as console markup.
    # The group's names never wrap: a cell is found by them. Numbers may wrap in narrow terminals.
    for index, name in enumerate(COLUMNS):
        table.add_column(
            Text(name), justify="right" if name in NUMERIC_COLUMNS else "left", no_wrap=index < 3
        )
    for row in rows:
        table.add_row(*(Text(cell) for cell in _display_cells(row)))
    return table


def render_csv(rows: Sequence[CompareRow]) -> str:
    """CSV with a header row of RECORD_FIELDS; missing values are empty cells."""
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=RECORD_FIELDS, lineterminator="\n")
    writer.writeheader()
    for record in to_records(rows):
        writer.writerow({k: ("" if v is None else v) for k, v in record.items()})
    return buffer.getvalue()


def render_json(rows: Sequence[CompareRow]) -> str:
    """A JSON list of records (see to_records)."""
    return json.dumps(to_records(rows), indent=2)


def _markdown_cell(text: str) -> str:
    # A literal pipe would end the cell.
    return text.replace("|", "\\|")


def render_markdown(rows: Sequence[CompareRow]) -> str:
    """A GitHub pipe table with the same columns and cells as the rich table."""
    header = "| " + " | ".join(COLUMNS) + " |"
    rule = "|" + "|".join("---:" if name in NUMERIC_COLUMNS else "---" for name in COLUMNS) + "|"
    lines = [header, rule]
    lines += ["| " + " | ".join(_markdown_cell(c) for c in _display_cells(row)) + " |" for row in rows]
    return "\n".join(lines) + "\n"


def render(rows: Sequence[CompareRow], fmt: Format = "table", empty: str | None = None) -> str | Table:
    """Render rows as a rich Table ("table") or as text ("csv", "json", "markdown").

    With no rows, the human formats (table, markdown) return the message ``empty`` (default
    "no finished runs match"; see empty_message); csv and json stay parseable (a header / "[]").
    """
    if fmt not in FORMATS:
        raise ValueError(f"unknown format {fmt!r}; expected one of {', '.join(FORMATS)}")
    if not rows and fmt in ("table", "markdown"):
        return empty if empty is not None else empty_message()
    if fmt == "table":
        return render_table(rows)
    if fmt == "csv":
        return render_csv(rows)
    if fmt == "json":
        return render_json(rows)
    return render_markdown(rows)
