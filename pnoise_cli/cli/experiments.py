"""`pnoise experiments`: the thesis' experiments (pnoise_cli.experiments.catalog), one row each:
its figure, claims, grid size, budget at scale 1 and an estimate of its time on this machine
from a short measured training rate (pnoise_cli.experiments.estimate)."""

from __future__ import annotations

import csv
import io
import json
from collections.abc import Sequence
from typing import TYPE_CHECKING, Annotated, Any

import typer
from rich.text import Text

from pnoise_cli.cli.app import app, choice_option, print_note, stdout, user_errors
from pnoise_cli.cli.compare import OutputFormat
from pnoise_cli.cli.output import show
from pnoise_cli.errors import UsageError, unknown_name

if TYPE_CHECKING:
    from rich.table import Table

    from pnoise_cli.experiments.estimate import Estimate, GroupKey, Rate
    from pnoise_cli.experiments.spec import Experiment

COLUMNS = ("id", "figure", "title", "claims", "runs", "budget (scale 1)", "estimate (this machine)")


@app.command()
@user_errors
def experiments(
    experiment_ids: Annotated[
        list[str] | None,
        typer.Argument(metavar="[EXPERIMENT]...", help="Experiment ids (default: all).", show_default=False),
    ] = None,
    format_: Annotated[
        OutputFormat, choice_option(OutputFormat, "--format", help="table, csv, json or markdown.")
    ] = OutputFormat.table,
    jobs: Annotated[int, typer.Option(help="Estimate for J runs (or populations) in parallel.")] = 1,
    population: Annotated[
        int | None,
        typer.Option(
            help="Estimate for populations of K cells (default: each experiment's, as pnoise reproduce"
            " trains it; 1: single runs).",
            show_default=False,
        ),
    ] = None,
    measure: Annotated[
        bool,
        typer.Option(
            "--measure", help="Measure the training rates again (a short run per agent and env family)."
        ),
    ] = False,
) -> None:
    """The thesis' experiments: figure, claims, grid size (runs at the experiment's seeds), budget
    at scale 1, and an estimate of the time on this machine from a short measured training rate
    (of single runs, and of populations of the size pnoise reproduce trains; cached; measured on
    first use, again with --measure)."""
    from pnoise_cli.experiments.estimate import estimate, rate_key

    if jobs < 1:
        raise UsageError(f"--jobs must be >= 1, got {jobs}")
    if population is not None and population < 1:
        raise UsageError(f"--population must be >= 1, got {population}")
    chosen = chosen_experiments(experiment_ids or [])
    rates, failed = current_rates(chosen, again=measure, population=population)
    estimates = [estimate(e, rates, jobs=jobs, failed=failed, population=population) for e in chosen]
    used = list({rate_key(r): r for found in estimates for r in found.rates}.values())
    if format_ is OutputFormat.json:
        print(render_json(chosen, estimates, used, jobs))
    elif format_ is OutputFormat.csv:
        print(render_csv(chosen, estimates), end="")
    elif format_ is OutputFormat.markdown:
        print(render_markdown(chosen, estimates, used))
    else:
        show(experiments_table(chosen, estimates))
        for line in notes(used):
            stdout.print(line, markup=False, highlight=False, soft_wrap=True)


def chosen_experiments(ids: Sequence[str]) -> list[Experiment]:
    from pnoise_cli.experiments.catalog import EXPERIMENTS

    for given in ids:
        if given not in EXPERIMENTS:
            raise unknown_name("experiment", given, EXPERIMENTS)
    return [EXPERIMENTS[i] for i in dict.fromkeys(ids)] if ids else list(EXPERIMENTS.values())


def current_rates(
    chosen: Sequence[Experiment], again: bool = False, population: int | None = None
) -> tuple[list[Rate], dict[GroupKey, str]]:
    """This host's cached rates, with those ``chosen`` needs and lacks (every one, ``again``)
    measured first and cached, at ``population`` (None: each experiment's own size); the groups
    whose measuring failed, with why."""
    from pnoise_cli.experiments import estimate as est

    rates = est.load_rates()
    todo = (
        est.rate_groups(chosen, population)
        if again
        else est.missing_groups(chosen, rates, population=population)
    )
    if not todo:
        return rates, {}
    names = ", ".join(
        f"{agent} on {family}" + (f" as a population of {size}" if size > 1 else "")
        for agent, family, size in todo
    )
    print_note(
        f"measuring the training rate of {names}: a short run each (a few seconds),"
        f" cached in {est.rates_path()}"
    )
    measured, failed = est.measure_all(todo)
    for (agent, family, size), why in failed.items():
        together = f" as a population of {size}" if size > 1 else ""
        print_note(f"could not measure {agent} on {family}{together}: {why}")
    est.save_rates(measured)
    fresh = {est.rate_key(r) for r in measured}
    return [r for r in rates if est.rate_key(r) not in fresh] + measured, failed


def row_cells(experiment: Experiment, found: Estimate) -> list[str]:
    return [
        experiment.id,
        experiment.figure,
        experiment.title + (" (needs a GPU)" if experiment.needs_gpu else ""),
        str(len(experiment.claims)),
        f"{experiment.size():,}",
        experiment.budget.describe(),
        found.describe(),
    ]


def experiments_table(chosen: Sequence[Experiment], estimates: Sequence[Estimate]) -> Table:
    from rich.table import Table

    table = Table(title="experiments (pnoise reproduce ID runs one; pnoise claims ID checks it)")
    for column in COLUMNS:
        table.add_column(column, overflow="fold", justify="right" if column in ("claims", "runs") else "left")
    for experiment, found in zip(chosen, estimates, strict=True):
        table.add_row(*(Text(cell) for cell in row_cells(experiment, found)))
    return table


def notes(used: Sequence[Rate]) -> list[str]:
    """What the estimates rest on: the rates, and what they leave out."""
    from pnoise_cli.experiments.estimate import BASIS, NOT_COUNTED

    lines = [f"estimates: {BASIS}; {NOT_COUNTED}; rates (env steps per second of one process):"]
    lines += [f"  {rate.describe()}" for rate in used]
    return lines


def render_markdown(chosen: Sequence[Experiment], estimates: Sequence[Estimate], used: Sequence[Rate]) -> str:
    from pnoise_cli.report.compare.render import markdown_cell

    lines = [
        "| " + " | ".join(COLUMNS) + " |",
        "|" + "|".join("---:" if c in ("claims", "runs") else "---" for c in COLUMNS) + "|",
    ]
    for experiment, found in zip(chosen, estimates, strict=True):
        lines.append("| " + " | ".join(markdown_cell(c) for c in row_cells(experiment, found)) + " |")
    lines.append("")
    lines += [f"- {markdown_cell(line.strip())}" for line in notes(used)]
    return "\n".join(lines)


def render_csv(chosen: Sequence[Experiment], estimates: Sequence[Estimate]) -> str:
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(COLUMNS)
    for experiment, found in zip(chosen, estimates, strict=True):
        writer.writerow(row_cells(experiment, found))
    return buffer.getvalue()


def render_json(
    chosen: Sequence[Experiment], estimates: Sequence[Estimate], used: Sequence[Rate], jobs: int
) -> str:
    from dataclasses import asdict

    from pnoise_cli.experiments.estimate import BASIS, NOT_COUNTED

    records: list[dict[str, Any]] = []
    for experiment, found in zip(chosen, estimates, strict=True):
        records.append(
            {
                "id": experiment.id,
                "figure": experiment.figure,
                "title": experiment.title,
                "claims": [claim.id for claim in experiment.claims],
                "runs": experiment.size(),
                "seeds": experiment.seeds,
                "budget": {"unit": experiment.budget.unit, "amount": experiment.budget.amount},
                "needs_gpu": experiment.needs_gpu,
                "population": experiment.population,
                "command": experiment.command(),
                "estimate": {
                    "seconds": found.seconds,
                    "env_steps": found.env_steps,
                    "at_most": found.at_most,
                    "jobs": found.jobs,
                    "missing": list(found.missing),
                    "text": found.describe(),
                },
            }
        )
    document = {
        "experiments": records,
        "jobs": jobs,
        "rates": [asdict(r) for r in used],
        "note": f"{BASIS}; {NOT_COUNTED}",
    }
    return json.dumps(document, indent=2)
