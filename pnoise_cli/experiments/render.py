"""`pnoise claims`' output: a rich table, markdown (docs/results/README.md) or JSON.

Every row is one claim at one scale: the claim's id and the thesis' words, the verdict, the
scale, the runs read (n), the statistic with its 95 % CI where it has one, and why a verdict is
undecided or not run. Values are never cut: a table to a pipe wraps instead (compare's rule)."""

from __future__ import annotations

import json
from collections.abc import Sequence
from typing import Any, Literal

from rich.console import Group, RenderableType
from rich.table import Table
from rich.text import Text

from pnoise_cli.experiments.claims import Finding
from pnoise_cli.experiments.evaluate import ClaimResult
from pnoise_cli.experiments.grid import format_scale

Format = Literal["table", "csv", "json", "markdown"]
VERDICT_STYLE = {"holds": "green", "fails": "red", "undecided": "yellow", "not run": "dim"}


def format_interval(finding: Finding) -> str:
    i = finding.interval
    return "" if i is None else f"{i.estimate:.2f} [{i.low:.2f}, {i.high:.2f}]"


def statistic_text(finding: Finding) -> str:
    """The statistic with its estimate and CI where it has one."""
    interval = format_interval(finding)
    return f"{finding.statistic} = {interval}" if interval else finding.statistic


def scale_text(result: ClaimResult) -> str:
    return "-" if result.scale is None else format_scale(result.scale)


def why_text(result: ClaimResult) -> str:
    return result.finding.reason


RECORD_FIELDS: tuple[str, ...] = (
    "experiment",
    "claim",
    "text",
    "where",
    "verdict",
    "scale",
    "n",
    "statistic",
    "estimate",
    "ci_low",
    "ci_high",
    "reason",
    "reading",
    "notes",
    "run_ids",
)


def record(result: ClaimResult) -> dict[str, Any]:
    """One result as JSON: everything the table shows, and the run ids."""
    finding = result.finding
    interval = finding.interval
    return {
        "experiment": result.experiment.id,
        "claim": result.claim.id,
        "text": result.claim.text,
        "where": result.claim.where,
        "verdict": finding.verdict,
        "scale": result.scale,
        "n": finding.n,
        "statistic": finding.statistic,
        "estimate": None if interval is None else interval.estimate,
        "ci_low": None if interval is None else interval.low,
        "ci_high": None if interval is None else interval.high,
        "reason": finding.reason,
        "reading": result.claim.reading,
        "notes": list(result.notes),
        "run_ids": list(finding.run_ids),
    }


def render_json(results: Sequence[ClaimResult]) -> str:
    return json.dumps([record(r) for r in results], indent=2)


def render_csv(results: Sequence[ClaimResult]) -> str:
    """One line per result, the JSON record's fields (lists joined by spaces)."""
    import csv
    import io

    out = io.StringIO()
    records = [record(r) for r in results]
    writer = csv.DictWriter(out, fieldnames=RECORD_FIELDS, lineterminator="\n")
    writer.writeheader()
    for row in records:
        writer.writerow({k: " ".join(map(str, v)) if isinstance(v, list) else v for k, v in row.items()})
    return out.getvalue()


def all_notes(results: Sequence[ClaimResult]) -> list[str]:
    """What the readings left out, once per experiment and scale."""
    notes = {f"{r.experiment.id} at scale {scale_text(r)}: {note}": None for r in results for note in r.notes}
    return list(notes)


def render_table(results: Sequence[ClaimResult]) -> RenderableType:
    table = Table(title="claims of the thesis, checked", show_lines=True)
    for name in ("Claim", "Verdict", "Scale", "n", "Statistic", "Why"):
        table.add_column(name, overflow="fold", justify="right" if name in ("Scale", "n") else "left")
    for r in results:
        verdict = r.finding.verdict
        table.add_row(
            Text(f"{r.claim.id} ({r.claim.where}): {r.claim.text}"),
            Text(verdict, style=VERDICT_STYLE[verdict]),
            Text(scale_text(r)),
            Text(str(r.finding.n)),
            Text(statistic_text(r.finding)),
            Text(why_text(r)),
        )
    return Group(table, *(Text(note) for note in all_notes(results)))


def markdown_cell(text: str) -> str:
    """Text in a markdown table cell: pipes escaped, newlines as spaces."""
    return text.replace("|", "\\|").replace("\n", " ")


def render_markdown(results: Sequence[ClaimResult]) -> str:
    lines = [
        "| claim | thesis | where | verdict | scale | n | statistic | why |",
        "|---|---|---|---|---:|---:|---|---|",
    ]
    for r in results:
        cells = [
            f"`{r.claim.id}`",
            r.claim.text,
            r.claim.where,
            f"**{r.finding.verdict}**",
            scale_text(r),
            str(r.finding.n),
            statistic_text(r.finding),
            why_text(r),
        ]
        lines.append("| " + " | ".join(markdown_cell(c) for c in cells) + " |")
    notes = all_notes(results)
    if notes:
        lines.append("")
        lines.extend(f"- {markdown_cell(note)}" for note in notes)
    return "\n".join(lines) + "\n"


def render(results: Sequence[ClaimResult], fmt: Format) -> str | RenderableType:
    if fmt == "json":
        return render_json(results)
    if fmt == "csv":
        return render_csv(results)
    if fmt == "markdown":
        return render_markdown(results)
    return render_table(results)
