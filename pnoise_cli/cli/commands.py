"""What each CLI command does, once its options are parsed. Input is checked completely before
the database is opened, so bad input never touches what is stored."""

from __future__ import annotations

import itertools
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from datetime import timedelta
from typing import Any

from rich.console import Console
from rich.table import Table

from pnoise_cli.config.run_config import RunConfig, parse_assignments, parse_literal
from pnoise_cli.errors import UsageError
from pnoise_cli.training.record_policy import RecordPolicy

stdout = Console()
stderr = Console(stderr=True)


def use_software_rendering_by_default() -> None:
    """MuJoCo renders through MUJOCO_GL; without a GPU, OSMesa (Debian's libosmesa6) works."""
    import os

    os.environ.setdefault("MUJOCO_GL", "osmesa")


def split_list(text: str, what: str) -> list[str]:
    """'a,b,c' -> ['a', 'b', 'c']; an empty item is a mistake, not something to skip."""
    items = [item.strip() for item in text.split(",")]
    if not all(items):
        raise UsageError(f"malformed --{what} {text!r}: expected comma-separated values without empty ones")
    return items


def run_train(
    *,
    agent: str,
    explore: str,
    env: str,
    env_kwargs: list[str],
    seed: int,
    episodes: int | None,
    steps: int | None,
    overrides: list[str],
    tag: str | None,
    name: str | None,
    db: str | None,
    record: str | None,
    record_frames: bool,
    quiet: bool,
    device: str | None = None,
) -> None:
    if record_frames:
        use_software_rendering_by_default()
    from pnoise_cli.registry import ENVS, records_frames, resolve_config
    from pnoise_cli.training.loop import train
    from storage.db import open_database

    config = resolve_config(
        agent,
        explore,
        env,
        parse_assignments(env_kwargs, "--env-kwarg"),
        seed,
        parse_assignments(overrides, "--set"),
        episodes,
        steps,
        device=device,
    )
    policy = RecordPolicy.parse(record)
    if record_frames:
        if not ENVS[env].renders:
            raise UsageError(f"{env} renders no frames; --record-frames needs a MuJoCo env")
        if not policy.active:
            raise UsageError(
                "--record-frames records the episodes --record chooses; add e.g. --record first-last"
            )
    record_frames = policy.active and records_frames(config.env.id, record_frames)
    with open_database(db) as database:
        result = train(
            config,
            database,
            name=name,
            tag=tag,
            record=policy,
            record_frames=record_frames,
            show_progress=not quiet,
        )
    if quiet:
        print(result.run_id)
        return
    outcome = (
        f"solved after {result.episodes_to_solve} episodes"
        if result.solved
        else f"not solved in {result.train_episodes} episodes"
    )
    final = "n/a" if result.final_eval_return is None else f"{result.final_eval_return:.4g}"
    stdout.print(
        f"run {result.run_id} {result.status}: {outcome}, {result.total_steps} steps, "
        f"final eval return {final}"
    )
    stdout.print(f"run id: {result.run_id}")


@dataclass(frozen=True)
class SweepCell:
    agent: str
    explorer: str
    env: str
    env_kwargs: dict[str, Any]
    seed: int


def sweep_axes(env_kwargs: list[str]) -> list[dict[str, Any]]:
    """`--env-kwarg n=10,20 --env-kwarg m=1,2` -> the 4 kwargs dicts of the grid."""
    axes: dict[str, list[Any]] = {}
    for item in env_kwargs:
        key, sep, values = item.partition("=")
        if not sep or not key.strip() or not values.strip():
            raise UsageError(f"malformed --env-kwarg {item!r}: expected key=v1,v2,..., e.g. n=10,20,50")
        axes[key.strip()] = [parse_literal(v) for v in split_list(values, f"env-kwarg {key.strip()}=")]
    keys = list(axes)
    return [dict(zip(keys, combo, strict=True)) for combo in itertools.product(*axes.values())]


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


def run_sweep(
    *,
    agents: str,
    explorers: str,
    envs: str,
    env_kwargs: list[str],
    seeds: int,
    first_seed: int,
    episodes: int | None,
    steps: int | None,
    overrides: list[str],
    tag: str | None,
    jobs: int,
    db: str | None,
    dry_run: bool,
    device: str | None = None,
) -> None:
    import multiprocessing

    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from pnoise_cli.config.sweep_overrides import SweepOverrides, split_overrides
    from pnoise_cli.registry import AGENTS, ENVS, EXPLORERS, env_key, finish_config
    from storage.db import open_database
    from storage.run_store import find_finished

    if seeds < 1:
        raise UsageError(f"--seeds must be >= 1, got {seeds}")
    if jobs < 1:
        raise UsageError(f"--jobs must be >= 1, got {jobs}")
    set_values = parse_assignments(overrides, "--set")
    agent_names, explorer_names, env_ids = (
        split_list(agents, "agent"),
        split_list(explorers, "explore"),
        split_list(envs, "env"),
    )
    for names, table, what in (
        (agent_names, AGENTS, "agent"),
        (explorer_names, EXPLORERS, "explorer"),
        (env_ids, ENVS, "env"),
    ):
        for item in names:
            if item not in table:
                raise UsageError(f"unknown {what} {item!r}; choose one of: {', '.join(table)}")
    cells, skipped_invalid = sweep_grid(
        agent_names,
        explorer_names,
        env_ids,
        sweep_axes(env_kwargs),
        range(first_seed, first_seed + seeds),
        episodes,
        steps,
    )
    # Every cell is resolved, each with the --set keys its config has, before anything is printed
    # or stored: a bad value is one error line, never a half-started sweep.
    split = split_overrides(cells, set_values) if cells else SweepOverrides([], [])
    configs = [finish_config(c, o, device) for c, o in zip(cells, split.per_cell, strict=True)]
    for line in skipped_invalid:
        stderr.print(f"skipping {line}", highlight=False)
    if not configs:
        raise UsageError("the sweep has no valid cells")
    for note in split.notes:
        stderr.print(note, markup=False, highlight=False, soft_wrap=True)

    with open_database(db) as database:
        todo = [c for c in configs if find_finished(database, c.config_hash()) is None]
    stdout.print(
        f"sweep: {len(configs)} cells, {len(configs) - len(todo)} already finished, {len(todo)} to run"
    )
    if dry_run or not todo:
        for c in todo:
            stdout.print(
                f"  {c.agent_name} + {c.explorer_name} {env_key(c.env.id, c.env.kwargs)} seed {c.seed}"
            )
        return

    failures = 0
    progress = Progress(
        TextColumn("sweep"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TextColumn("{task.fields[last]}"),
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
                c = futures[future]
                label = f"{c.agent_name}+{c.explorer_name} {env_key(c.env.id, c.env.kwargs)} seed {c.seed}"
                try:
                    result = future.result()
                    assert result is not None  # only a stopped sweep skips cells
                    run_id, status, solved, to_solve = result
                    outcome = f"solved at {to_solve}" if solved else "unsolved"
                    progress.console.print(f"run {run_id} {status}: {label} {outcome}", highlight=False)
                except Exception as exc:
                    failures += 1
                    progress.console.print(
                        f"[red]failed[/red]: {label}: {type(exc).__name__}: {exc}", highlight=False
                    )
                progress.update(task, advance=1, last=label)
        except KeyboardInterrupt:
            stop_workers(pool, stopped)
            raise
    if failures:
        raise UsageError(f"{failures} of {len(todo)} sweep cells failed (marked failed in the database)")


def run_eval(
    *,
    run_id: int,
    episodes: int,
    explore: str,
    record: bool,
    record_frames: bool,
    seed: int | None,
    db: str | None,
    device: str | None = None,
) -> None:
    if record_frames:
        use_software_rendering_by_default()
    from pnoise_cli.evaluation.evaluate_run import evaluate_run
    from storage.db import open_database

    if episodes < 1:
        raise UsageError(f"--episodes must be >= 1, got {episodes}")
    with open_database(db, create=False) as database:
        result = evaluate_run(
            database,
            run_id,
            episodes=episodes,
            explore=explore,
            record=record,
            seed=seed,
            record_frames=record_frames,
            device=device,
        )
    table = Table(title=f"evaluation {result.evaluation_id} of run {run_id} (explore {explore})")
    for column in ("Episode", "Return", "Length", "Solved"):
        table.add_column(column, justify="right")
    for i, (ret, length, solved) in enumerate(result.episodes):
        table.add_row(str(i), f"{ret:.4g}", str(length), "yes" if solved else "no")
    stdout.print(table)
    stdout.print(
        f"mean return {result.mean_return:.4g}, median {result.median_return:.4g}, "
        f"solved {result.solved}/{len(result.episodes)}"
    )


def compare_filters(
    env: list[str] | None,
    agent: list[str] | None,
    explore: list[str] | None,
    tag: list[str] | None,
    status: list[str] | None,
) -> Any:
    from pnoise_cli.report.compare import CompareFilters
    from storage.models import RUN_STATUSES

    for s in status or []:
        if s not in RUN_STATUSES:
            raise UsageError(f"unknown --status {s!r}; choose one of: {', '.join(RUN_STATUSES)}")
    return CompareFilters(env=env, agent=agent, explorer=explore, tag=tag, status=status or ["finished"])


def group_fields(by: str | None) -> list[str]:
    from pnoise_cli.report.compare import DEFAULT_BY, check_by

    fields = split_list(by, "by") if by else list(DEFAULT_BY)
    try:
        check_by(fields)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    return fields


def run_compare(
    *,
    env: list[str] | None,
    agent: list[str] | None,
    explore: list[str] | None,
    tag: list[str] | None,
    status: list[str] | None,
    by: str | None,
    aggregate: bool,
    fmt: str,
    db: str | None,
) -> None:
    from pnoise_cli.report.aggregate import aggregate_rows, render_aggregate
    from pnoise_cli.report.compare import FORMATS, compare_rows, empty_message, render
    from storage.db import open_database

    if fmt not in FORMATS:
        raise UsageError(f"unknown --format {fmt!r}; choose one of: {', '.join(FORMATS)}")
    filters = compare_filters(env, agent, explore, tag, status)
    fields = group_fields(by)
    with open_database(db, create=False) as database, database.session() as session:
        try:
            if aggregate:
                output = render_aggregate(
                    aggregate_rows(session, filters, fields), fmt, empty=empty_message(filters)
                )
            else:
                output = render(
                    compare_rows(session, filters, fields), fmt, empty=empty_message(filters), by=fields
                )
        except ValueError as exc:
            raise UsageError(str(exc)) from None
    if isinstance(output, str):
        print(output)
    else:
        stdout.print(output)


def run_report(
    *,
    db: str | None,
    html: str | None = None,
    save_baseline: str | None = None,
    check: str | None = None,
    alpha: float = 0.05,
    holm: bool = False,
    env: list[str] | None = None,
    agent: list[str] | None = None,
    explore: list[str] | None = None,
    tag: list[str] | None = None,
    status: list[str] | None = None,
    by: str | None = None,
) -> int:
    """Returns the exit code: 1 when --check found a regression."""
    from pathlib import Path

    from pnoise_cli.report.baseline import check_against_baseline, missing_cells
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
    code = 0
    with open_database(db, create=False) as database, database.session() as session:
        stdout.print(render_summary(database_summary(session)))
        try:
            if html is not None:
                path = write_report(session, database.data_dir, Path(html), filters, by=fields)
                stdout.print(f"report written to {path}")
            if save_baseline is not None:
                write_baseline(session, Path(save_baseline), filters, fields)
                stdout.print(f"baseline saved to {save_baseline}")
            if check is not None:
                chosen = filters if any_filter else None
                correction = "holm" if holm else "none"
                regressions = check_against_baseline(
                    session, Path(check), chosen, alpha=alpha, correction=correction
                )
                for missing in missing_cells(session, Path(check), chosen):
                    stderr.print(f"warning: baseline cell {missing} has no runs now", highlight=False)
                for regression in regressions:
                    stderr.print(regression.describe(), highlight=False)
                if regressions:
                    code = 1
                else:
                    stdout.print(f"no cell is significantly worse than {check}")
        except ValueError as exc:
            raise UsageError(str(exc)) from None
    return code


def format_age(age: timedelta) -> str:
    """'40 s', '25 min', '3.5 h', '12 days': how long ago, at the scale that reads best."""
    seconds = age.total_seconds()
    if seconds < 120:
        return f"{seconds:.0f} s"
    if seconds < 120 * 60:
        return f"{seconds / 60:.0f} min"
    if seconds < 48 * 3600:
        return f"{seconds / 3600:.1f} h"
    return f"{seconds / 86400:.0f} days"


def run_reap(*, older_than: float, dry_run: bool, db: str | None) -> None:
    """Mark failed the "running" runs whose heartbeat is older than ``older_than`` minutes."""
    import math

    from storage.db import open_database
    from storage.models import utcnow
    from storage.reap import cutoff_before, format_utc, mark_failed, stale_runs

    if not math.isfinite(older_than) or older_than <= 0:
        raise UsageError(f"--older-than must be a positive number of minutes, got {older_than:g}")
    now = utcnow()
    cutoff = cutoff_before(timedelta(minutes=older_than), now)
    with open_database(db, create=False) as database:
        listed = stale_runs(database, cutoff)
        marked = listed if dry_run else mark_failed(database, listed, cutoff)
    if not listed:
        stdout.print(
            f"no running run without a heartbeat for {older_than:g} minutes", highlight=False, soft_wrap=True
        )
        return
    for run in marked:
        stdout.print(
            f"run {run.id} {run.agent} + {run.explorer} {run.env_key} seed {run.seed} on {run.host}: "
            f"no heartbeat since {format_utc(run.heartbeat)} ({format_age(now - run.heartbeat)} ago)",
            highlight=False,
            markup=False,
            soft_wrap=True,
        )
    for run_id in sorted({r.id for r in listed} - {r.id for r in marked}):
        stdout.print(
            f"run {run_id} heartbeated or ended since it was listed: left as it is",
            highlight=False,
            soft_wrap=True,
        )
    runs = f"{len(marked)} run{'' if len(marked) == 1 else 's'}"
    if dry_run:
        stdout.print(f"dry run: {runs} would be marked failed", highlight=False, soft_wrap=True)
    else:
        stdout.print(f"marked {runs} failed", highlight=False, soft_wrap=True)


def run_list() -> None:
    from pnoise_cli.registry import AGENTS, ENVS, EXPLORERS, combination_problem

    agents = Table(title="agents")
    agents.add_column("name")
    agents.add_column("actions")
    agents.add_column("description")
    for spec in AGENTS.values():
        agents.add_row(spec.name, spec.action_kind, spec.summary)
    explorers = Table(title="explorers")
    explorers.add_column("name")
    explorers.add_column("actions")
    explorers.add_column("description")
    for e in EXPLORERS.values():
        explorers.add_row(e.name, ", ".join(e.action_kinds), e.summary)
    environments = Table(title="environments")
    for column in ("id", "family", "actions", "kwargs", "description"):
        environments.add_column(column)
    for env in ENVS.values():
        kwargs = ", ".join(
            f"{k}={v.default} (>= {v.minimum:g})" if v.minimum is not None else f"{k}={v.default}"
            for k, v in env.kwargs.items()
        )
        environments.add_row(env.id, env.family, env.action_kind, kwargs, env.summary)
    combos = Table(title="valid combinations (agent x explorer, per action kind)")
    combos.add_column("agent")
    for e in EXPLORERS:
        combos.add_column(e, justify="center")
    for a in AGENTS:
        families = AGENTS[a].families
        env_id = next(
            i
            for i, s in ENVS.items()
            if s.action_kind == AGENTS[a].action_kind and (not families or s.family in families)
        )
        combos.add_row(a, *("yes" if combination_problem(a, e, env_id) is None else "-" for e in EXPLORERS))
    for table in (agents, explorers, environments, combos):
        stdout.print(table)
