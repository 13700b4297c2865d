"""`pnoise reproduce EXPERIMENT`: one of the thesis' experiments (pnoise_cli.experiments) run
through the sweep machinery at F times its budget: finished cells are skipped, each cell is
claimed before it trains and an interrupted one resumes, exactly as `pnoise sweep` does it, and
its runs are the plain sweep's of the same grid (the same config hashes)."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Annotated

import typer

from pnoise_cli.cli.app import DbOption, app, stdout, user_errors
from pnoise_cli.cli.common import LABEL_HELP, check_label
from pnoise_cli.cli.sweep import AddressOption, OnOption, RestartOption, run_sweep
from pnoise_cli.config.checks import MAX_JOBS, MAX_SWEEP_CELLS
from pnoise_cli.errors import UsageError, unknown_name
from pnoise_cli.sweep.checks import Backend, check_backend, check_counts, check_grid_size, check_seeds

if TYPE_CHECKING:
    from collections.abc import Callable

    from pnoise_cli.config.run_config import RunConfig
    from pnoise_cli.experiments.grid import Cell
    from pnoise_cli.experiments.spec import Experiment


@app.command()
@user_errors
def reproduce(
    experiment_id: Annotated[
        str, typer.Argument(metavar="EXPERIMENT", help="Experiment id (pnoise experiments lists them).")
    ],
    scale: Annotated[
        float,
        typer.Option(help="F times the thesis' budget (episodes or steps, and the chain's solve window)."),
    ] = 1.0,
    seeds: Annotated[
        int | None,
        typer.Option(
            help=f"Seeds 0..K-1 per cell (default: the experiment's; at most {MAX_SWEEP_CELLS} runs in all).",
            show_default=False,
        ),
    ] = None,
    population: Annotated[
        int | None,
        typer.Option(
            help="Train up to K cells in one process, each stored as its own run (default: the"
            " experiment's; 1: one process per cell).",
            show_default=False,
        ),
    ] = None,
    jobs: Annotated[
        int, typer.Option(help=f"Runs (or populations) in parallel (processes; at most {MAX_JOBS}).")
    ] = 1,
    on: OnOption = Backend.local,
    address: AddressOption = None,
    db: DbOption = None,
    tag: Annotated[
        str | None,
        typer.Option(
            help=f"A label for every run (default: the experiment id; {LABEL_HELP}).", show_default=False
        ),
    ] = None,
    restart: RestartOption = False,
    dry_run: Annotated[
        bool,
        typer.Option(
            help="Print the grid, what is finished, the time estimate and the equivalent plain sweeps;"
            " run nothing, write no database."
        ),
    ] = False,
    force: Annotated[
        bool,
        typer.Option(
            "--force", help="Train an experiment that needs a GPU on this machine's CPU anyway (Atari)."
        ),
    ] = False,
) -> None:
    """Run one of the thesis' experiments (its grid, at --scale times its budget) as a sweep:
    finished cells are skipped, so running it again fills in what is missing."""
    experiment = find_experiment(experiment_id)
    check_options(scale, seeds, population, jobs)
    check_label("--tag", tag, "tag")
    check_backend(on, address, jobs)
    count = experiment.seeds if seeds is None else seeds
    check_grid_size(experiment.size(count))  # a product: no config is built for it
    size = experiment.population if population is None else population
    label = experiment.id if tag is None else tag
    if not dry_run:
        check_gpu(experiment, on, scale, count, force)
    # Only now (lazy, as in cli/sweep.py's run_sweep): a mistake caught above is said at once.
    from pnoise_cli.sweep.plan import checking_for

    with checking_for(on):
        configs = experiment.configs(scale, count)
    stdout.print(
        f"reproduce {experiment.id} ({experiment.figure}) at scale {scale:g}: {len(configs)} runs of"
        f" {experiment.budget.describe(scale)}, tag {label}",
        markup=False,
        highlight=False,
        soft_wrap=True,
    )
    if dry_run:
        print_plan(experiment, configs, scale, count, size, jobs, db, label)
        return
    run_sweep(
        configs,
        db=db,
        tag=label,
        jobs=jobs,
        population=size,
        restart=restart,
        on=on,
        address=address,
        dry_run=False,
        device=None,  # populations on the CPU, each member its single run bit for bit
    )


def find_experiment(experiment_id: str) -> Experiment:
    from pnoise_cli.experiments.catalog import EXPERIMENTS

    experiment = EXPERIMENTS.get(experiment_id)
    if experiment is None:
        raise unknown_name("experiment", experiment_id, EXPERIMENTS)
    return experiment


def check_options(scale: float, seeds: int | None, population: int | None, jobs: int) -> None:
    if not math.isfinite(scale) or scale <= 0:
        raise UsageError(f"--scale must be > 0 (a fraction or multiple of the thesis' budget), got {scale:g}")
    if seeds is not None:
        check_seeds(0, seeds)
    check_counts(jobs, population)


def check_gpu(experiment: Experiment, on: Backend, scale: float, seeds: int, force: bool) -> None:
    """An experiment whose budget needs a GPU (Atari's 40M frames) is refused on a machine where
    torch sees none: on a CPU it would run for months. On Ray the cluster's nodes decide."""
    if not experiment.needs_gpu or force or on is Backend.ray:
        return
    import torch

    if torch.cuda.is_available():
        return
    raise UsageError(
        f"{experiment.id} needs a GPU ({experiment.size(seeds)} runs of {experiment.budget.describe(scale)})"
        " and torch sees none here: run it with --on ray on a cluster with GPU nodes, or add --force to"
        " train on this CPU anyway (at a small --scale, e.g. 0.001; pnoise experiments estimates the time)"
    )


def print_plan(
    experiment: Experiment,
    configs: list[RunConfig],
    scale: float,
    seeds: int,
    population: int,
    jobs: int,
    db: str | None,
    tag: str,
) -> None:
    """The dry run: the grid, what the database has finished (read only: a database that is not
    there is not made), the estimate and the plain sweeps that make the same runs."""
    from pnoise_cli.experiments.plan import grid_lines, sweep_commands
    from pnoise_cli.sweep.plan import pending_cells, sweep_line
    from pnoise_cli.sweep.population import populations

    def say(line: str) -> None:
        stdout.print(line, markup=False, highlight=False, soft_wrap=True)

    for line in grid_lines(experiment, seeds, scale):
        say(f"  {line}")
    todo, busy = pending_cells(configs, db, read_only=True)
    stdout.print(sweep_line(configs, todo, busy), highlight=False, soft_wrap=True)
    if population != 1:
        chunks = populations(todo, population)  # refuses what cannot train as a population
        say(f"populations: {len(chunks)}, of up to {population} cells each")
    # ``configs`` is the grid cell by cell, ``seeds`` configs each (``Experiment.configs``): count
    # each cell's unfinished runs from it rather than building every config again.
    pending = {config.config_hash() for config in todo}
    left = [
        sum(config.config_hash() in pending for config in configs[start : start + seeds])
        for start in range(0, len(configs), seeds)
    ]
    left_of = {cell_key(cell): n for cell, n in zip(experiment.cells(), left, strict=True)}

    def runs_to_train(cell: Cell) -> int:
        return left_of[cell_key(cell)]

    scope = "" if len(todo) == len(configs) else f" for the {len(todo)} runs not finished"
    found = estimate_line(experiment, scale, seeds, jobs, runs_to_train, population)
    say(f"estimate on this machine{scope}: {found}")
    say("the same runs as plain sweeps:")
    for command in sweep_commands(experiment, scale, seeds, tag, population):
        say(f"  {command}")


def cell_key(cell: Cell) -> tuple[str, str, str, tuple[tuple[str, object], ...]]:
    """A cell as a dict key (its kwargs are a mapping)."""
    return (cell.agent, cell.explorer, cell.env_id, tuple(sorted(cell.kwargs.items())))


def estimate_line(
    experiment: Experiment,
    scale: float,
    seeds: int,
    jobs: int,
    runs_of: Callable[[Cell], int],
    population: int,
) -> str:
    """The estimate of ``runs_of`` each cell's runs in populations of ``population``, from this
    host's cached rates, measuring the missing ones first."""
    from pnoise_cli.cli.experiments import current_rates
    from pnoise_cli.experiments.estimate import NOT_COUNTED, estimate

    rates, failed = current_rates([experiment], population=population)
    found = estimate(
        experiment,
        rates,
        scale=scale,
        seeds=seeds,
        jobs=jobs,
        failed=failed,
        runs_of=runs_of,
        population=population,
    )
    return f"{found.describe()}; {NOT_COUNTED}"
