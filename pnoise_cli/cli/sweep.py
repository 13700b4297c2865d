"""`pnoise sweep`: a grid of agents x explorers x env kwargs x seeds, one process per running cell;
cells already finished are skipped, so running the same sweep again fills in what is missing."""

from __future__ import annotations

import itertools
from concurrent.futures import Future, ProcessPoolExecutor, as_completed
from typing import TYPE_CHECKING, Annotated, Any

import typer
from rich.text import Text

from pnoise_cli.cli.app import DbOption, DeviceOption, app, stderr, stdout, user_errors
from pnoise_cli.cli.common import split_list
from pnoise_cli.errors import UsageError

if TYPE_CHECKING:
    from rich.progress import Progress

    from pnoise_cli.config.run_config import RunConfig


@app.command()
@user_errors
def sweep(
    agent: Annotated[str, typer.Option(help="Comma-separated agents.")] = "dqn",
    explore: Annotated[str, typer.Option(help="Comma-separated explorers.")] = "param",
    env: Annotated[str, typer.Option(help="Comma-separated environment ids.")] = "Chain-v0",
    env_kwarg: Annotated[
        list[str] | None, typer.Option(help="key=v1,v2,...: one grid axis per kwarg; repeatable.")
    ] = None,
    seeds: Annotated[int, typer.Option(help="Seeds 0..K-1 per cell.")] = 3,
    first_seed: Annotated[int, typer.Option(help="Start the seeds here.")] = 0,
    episodes: Annotated[int | None, typer.Option(help="Cap on training episodes.")] = None,
    steps: Annotated[int | None, typer.Option(help="Cap on training env steps.")] = None,
    set_: Annotated[
        list[str] | None, typer.Option("--set", help="Override a setting in every cell whose config has it.")
    ] = None,
    tag: Annotated[str | None, typer.Option(help="A label for every run of the sweep.")] = None,
    jobs: Annotated[int, typer.Option(help="Runs in parallel (processes).")] = 1,
    device: DeviceOption = None,
    db: DbOption = None,
    dry_run: Annotated[
        bool, typer.Option(help="List the cells and what would be skipped; run nothing.")
    ] = False,
) -> None:
    """Run a grid of agents x explorers x env kwargs x seeds; cells already finished are skipped,
    so running the same sweep again fills in only what is missing."""
    from pnoise_cli.registry import env_key
    from storage.db import open_database
    from storage.run_store import find_finished

    if seeds < 1:
        raise UsageError(f"--seeds must be >= 1, got {seeds}")
    if jobs < 1:
        raise UsageError(f"--jobs must be >= 1, got {jobs}")
    configs = sweep_configs(
        agent,
        explore,
        env,
        env_kwarg or [],
        range(first_seed, first_seed + seeds),
        episodes,
        steps,
        set_ or [],
        device,
    )
    with open_database(db) as database:
        todo = [c for c in configs if find_finished(database, c.config_hash()) is None]
    stdout.print(
        f"sweep: {len(configs)} cells, {len(configs) - len(todo)} already finished, {len(todo)} to run"
    )
    if dry_run or not todo:
        for c in todo:
            stdout.print(
                f"  {c.agent_name} + {c.explorer_name} {env_key(c.env.id, c.env.kwargs)} seed {c.seed}",
                markup=False,
            )
        return
    failures = run_cells(todo, db, tag, jobs)
    if failures:
        raise UsageError(f"{failures} of {len(todo)} sweep cells failed (marked failed in the database)")


def sweep_configs(
    agents: str,
    explorers: str,
    envs: str,
    env_kwargs: list[str],
    seeds: range,
    episodes: int | None,
    steps: int | None,
    overrides: list[str],
    device: str | None,
) -> list[RunConfig]:
    """Every cell's config, each with the ``--set`` keys its config has, resolved before anything
    is stored: a bad value is one error line, never a half-started sweep. Prints the combinations
    skipped because they cannot work, and the keys left out of some cells."""
    from pnoise_cli.config.run_config import parse_assignments
    from pnoise_cli.config.sweep_overrides import SweepOverrides, split_overrides
    from pnoise_cli.registry import finish_config

    set_values = parse_assignments(overrides, "--set")
    agent_names, explorer_names, env_ids = (
        split_list(agents, "agent"),
        split_list(explorers, "explore"),
        split_list(envs, "env"),
    )
    check_names(agent_names, explorer_names, env_ids)
    cells, skipped_invalid = sweep_grid(
        agent_names, explorer_names, env_ids, sweep_axes(env_kwargs), seeds, episodes, steps
    )
    split = split_overrides(cells, set_values) if cells else SweepOverrides([], [])
    configs = [finish_config(c, o, device) for c, o in zip(cells, split.per_cell, strict=True)]
    for line in skipped_invalid:
        stderr.print(f"skipping {line}", markup=False, highlight=False)
    if not configs:
        raise UsageError("the sweep has no valid cells")
    for note in split.notes:
        stderr.print(note, markup=False, highlight=False, soft_wrap=True)
    return configs


def check_names(agent_names: list[str], explorer_names: list[str], env_ids: list[str]) -> None:
    from pnoise_cli.registry import AGENTS, ENVS, EXPLORERS

    known: tuple[tuple[list[str], list[str], str], ...] = (
        (agent_names, list(AGENTS), "agent"),
        (explorer_names, list(EXPLORERS), "explorer"),
        (env_ids, list(ENVS), "env"),
    )
    for names, choices, what in known:
        for item in names:
            if item not in choices:
                raise UsageError(f"unknown {what} {item!r}; choose one of: {', '.join(choices)}")


def sweep_axes(env_kwargs: list[str]) -> list[dict[str, Any]]:
    """`--env-kwarg n=10,20 --env-kwarg m=1,2` -> the 4 kwargs dicts of the grid."""
    from pnoise_cli.config.run_config import parse_literal

    axes: dict[str, list[Any]] = {}
    for item in env_kwargs:
        key, sep, values = item.partition("=")
        if not sep or not key.strip() or not values.strip():
            raise UsageError(f"malformed --env-kwarg {item!r}: expected key=v1,v2,..., e.g. n=10,20,50")
        axes[key.strip()] = [parse_literal(v) for v in split_list(values, f"env-kwarg {key.strip()}=")]
    keys = list(axes)
    return [dict(zip(keys, combo, strict=True)) for combo in itertools.product(*axes.values())]


def sweep_grid(
    agent_names: list[str],
    explorer_names: list[str],
    env_ids: list[str],
    kwargs_grid: list[dict[str, Any]],
    seeds: range,
    episodes: int | None,
    steps: int | None,
) -> tuple[list[RunConfig], list[str]]:
    """The sweep's cells as configs before any ``--set``, and the combinations that cannot work."""
    from pnoise_cli.registry import combination_problem, default_config

    cells: list[RunConfig] = []
    skipped_invalid: list[str] = []
    for agent, explorer, env in itertools.product(agent_names, explorer_names, env_ids):
        problem = combination_problem(agent, explorer, env)
        if problem:
            skipped_invalid.append(f"{agent} + {explorer} on {env}: {problem}")
            continue
        for kwargs, seed in itertools.product(kwargs_grid, seeds):
            cells.append(default_config(agent, explorer, env, kwargs, seed, episodes, steps))
    return cells, skipped_invalid


# -- running the cells ---------------------------------------------------------------------------

#: Set by the sweep when it is interrupted; a worker checks it before starting a cell (the pool
#: hands a worker its next cell before the current one ends, so cancelling futures is not enough).
_sweep_stopped: Any = None


def init_sweep_worker(stopped: Any) -> None:
    global _sweep_stopped
    _sweep_stopped = stopped


def stop_workers(pool: ProcessPoolExecutor, stopped: Any) -> None:
    """The sweep itself was interrupted. Ctrl-C in a terminal reaches the workers too (one process
    group), but `kill` of the sweep does not, and leaving the pool would wait for every running
    cell to end: stop new cells, then SIGTERM the workers, so each marks its run interrupted and
    exits. The pool's exit then waits for those writes."""
    stopped.set()
    # ProcessPoolExecutor has no public handle on its workers; _processes has been there since 3.2
    # (taken before shutdown, which drops it).
    workers = list((getattr(pool, "_processes", None) or {}).values())
    pool.shutdown(wait=False, cancel_futures=True)
    for process in workers:
        if process.is_alive():
            process.terminate()


def run_one_cell(
    config: RunConfig, db: str | None, tag: str | None
) -> tuple[int, str, bool, int | None] | None:
    """Worker entry point: train one cell quietly in this process (None: the sweep was stopped
    before this cell started, so no run was made)."""
    from pnoise_cli.cli.signals import sigterm_as_interrupt
    from pnoise_cli.training.loop import train
    from storage.db import open_database

    if _sweep_stopped is not None and _sweep_stopped.is_set():
        return None
    sigterm_as_interrupt()
    with open_database(db) as database:
        result = train(config, database, tag=tag, show_progress=False)
    return result.run_id, result.status, result.solved, result.episodes_to_solve


def run_cells(todo: list[RunConfig], db: str | None, tag: str | None, jobs: int) -> int:
    """Train the cells in ``jobs`` worker processes, one line per cell as it ends; returns how
    many failed."""
    import multiprocessing

    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    failures = 0
    progress = Progress(
        TextColumn("sweep"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TextColumn("{task.fields[last]}", markup=False),
        console=stderr,
    )
    context = multiprocessing.get_context("spawn")
    stopped = context.Event()
    pool = ProcessPoolExecutor(
        max_workers=jobs, mp_context=context, initializer=init_sweep_worker, initargs=(stopped,)
    )
    with progress, pool:
        task = progress.add_task("sweep", total=len(todo), last="")
        futures = {pool.submit(run_one_cell, c, db, tag): c for c in todo}
        try:
            for future in as_completed(futures):
                label = cell_label(futures[future])
                if not report_cell(progress, future, label):
                    failures += 1
                progress.update(task, advance=1, last=label)
        except KeyboardInterrupt:
            stop_workers(pool, stopped)
            raise
    return failures


def cell_label(config: RunConfig) -> str:
    from pnoise_cli.registry import env_key

    key = env_key(config.env.id, config.env.kwargs)
    return f"{config.agent_name}+{config.explorer_name} {key} seed {config.seed}"


def report_cell(progress: Progress, future: Future[Any], label: str) -> bool:
    """Print how one cell ended; False when it failed."""
    try:
        result = future.result()
        assert result is not None  # only a stopped sweep skips cells
        run_id, status, solved, to_solve = result
    except Exception as exc:
        progress.console.print(
            Text.assemble(("failed", "red"), f": {label}: {type(exc).__name__}: {exc}"), highlight=False
        )
        return False
    outcome = f"solved at {to_solve}" if solved else "unsolved"
    progress.console.print(f"run {run_id} {status}: {label} {outcome}", markup=False, highlight=False)
    return True
