"""Time series for the report's figures, binned to a common grid of env steps in SQL.

For each env, the steps from 0 to the largest step of its selected runs are cut into ``bins``
equal bins. One grouped query per (env, series) averages every run's values inside each bin
(``GROUP BY run_id, step / width``), so the database returns at most runs x bins rows however many
episodes it holds; only the median and quartiles across a group's runs, which SQLite cannot
compute, are taken in numpy on that small (runs x bins) array.

The success rate of the sparse and Fetch envs is a rate per evaluation block, not a value per
episode, so it is read differently: one query for all selected runs returns each run's block
success rates (runs x blocks rows), which are averaged into the same bins in numpy.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from sqlalchemy import func, select
from sqlalchemy.orm import Session

from pnoise_cli.report.compare import (
    DEFAULT_BY,
    SUCCESS_FAMILIES,
    CompareFilters,
    check_by,
    env_sort_key,
    episode_success,
    filter_clauses,
    format_value,
    group_column,
    group_sort_key,
    hashable,
)
from storage.models import Episode, Metric, Run

DEFAULT_BINS = 50
#: The explorer series of parameter-space-noise runs, as stored by training (metrics keys, and the
#: episodes columns of the same names).
NOISE_KEYS = ("sigma", "distance", "delta")


@dataclass(frozen=True)
class Band:
    """One group's series on one env: the median across its runs and the interquartile range, per
    bin. ``steps`` are bin centres in env steps; bins where no run of the group has a value are
    left out. ``runs`` counts the runs with any value."""

    label: str
    group: tuple[Any, ...]
    steps: np.ndarray
    median: np.ndarray
    q25: np.ndarray
    q75: np.ndarray
    runs: int


@dataclass(frozen=True)
class Panel:
    """One env's bands, groups in compare's order."""

    env_key: str
    bands: list[Band]


@dataclass(frozen=True)
class SelectedRun:
    id: int
    explorer: str
    env_key: str
    env_family: str
    env_id: str
    env_kwargs: dict[str, Any]
    total_steps: int
    group: tuple[Any, ...]


def group_label(values: Sequence[Any]) -> str:
    """A group's values joined by " / ", as in the compare tables."""
    return " / ".join(format_value(v) for v in values)


def selected_runs(
    session: Session, filters: CompareFilters | None = None, by: Sequence[str] = DEFAULT_BY
) -> list[SelectedRun]:
    """The runs that pass ``filters``, with their ``by`` values: one query over runs."""
    filters = filters if filters is not None else CompareFilters()
    by = check_by(by)
    stmt = select(
        Run.id,
        Run.explorer,
        Run.env_key,
        Run.env_family,
        Run.env_id,
        Run.env_kwargs,
        Run.total_steps,
        *(group_column(name).label(f"by_{i}") for i, name in enumerate(by)),
    ).where(*filter_clauses(filters))
    return [
        SelectedRun(
            id=int(r.id),
            explorer=r.explorer,
            env_key=r.env_key,
            env_family=r.env_family,
            env_id=r.env_id,
            env_kwargs=dict(r.env_kwargs or {}),
            total_steps=int(r.total_steps or 0),
            group=tuple(r[-len(by) :]),
        )
        for r in session.execute(stmt)
    ]


def runs_by_env(runs: Sequence[SelectedRun]) -> dict[str, list[SelectedRun]]:
    """Runs per env key, envs in compare's order."""
    envs: dict[str, list[SelectedRun]] = {}
    for run in runs:
        envs.setdefault(run.env_key, []).append(run)
    order = {k: env_sort_key(v[0].env_family, v[0].env_id, v[0].env_kwargs, k) for k, v in envs.items()}
    return {k: envs[k] for k in sorted(envs, key=order.__getitem__)}


def during_training() -> Any:
    """The condition "an episode of training time, not of a later `pnoise eval`" (evaluation_id
    IS NULL), written so that SQLite does not answer it from the evaluation_id index: without
    table statistics SQLite takes IS NULL on an index as selective and would scan every episode
    row through it, instead of reaching each selected run's rows by the (run_id, phase, index)
    index. Evaluation ids start at 1, so 0 never names one."""
    return func.coalesce(Episode.evaluation_id, 0) == 0


def _source(kind: str, key: str) -> tuple[Any, Any, Any, list[Any]]:
    """(run_id column, step column, value column, conditions) of a series.

    kind "episodes": ``key`` is a phase ("train" / "eval", returns of training-time episodes) or
    "train:<column>" for an explorer column of training episodes; kind "metric": a metrics key.
    """
    if kind == "metric":
        return Metric.run_id, Metric.step, Metric.value, [Metric.key == key]
    phase, _, column = key.partition(":")
    if not column:
        value = Episode.return_
    elif column in Episode.__table__.columns:
        value = getattr(Episode, column)
    else:  # a number only the explorer_state JSON has (delta)
        value = Episode.explorer_state[column].as_float()
    conditions = [Episode.phase == phase, during_training()]
    if column:
        conditions.append(value.is_not(None))
    return Episode.run_id, Episode.global_step, value, conditions


def _bin_width(max_step: int, bins: int) -> int:
    return max(1, math.ceil((max_step + 1) / bins))


def _max_step(
    session: Session, runs: Sequence[SelectedRun], where: Sequence[Any], kind: str, key: str
) -> int:
    """The env's largest step: the runs' total_steps, kept current by training; only when those are
    all 0 (rows written by other tools) is the series itself asked."""
    best = max(run.total_steps for run in runs)
    if best > 0:
        return best
    run_id, step, _, conditions = _source(kind, key)
    stmt = select(func.max(step)).join(Run, Run.id == run_id).where(*where, *conditions)
    value = session.execute(stmt).scalar_one_or_none()
    return int(value or 0)


def binned_panels(
    session: Session,
    runs: Sequence[SelectedRun],
    filters: CompareFilters,
    kind: str,
    key: str,
    *,
    bins: int = DEFAULT_BINS,
) -> list[Panel]:
    """Median and IQR across each group's runs of a binned series, one Panel per env that has data.
    ``runs`` are the selected_runs of ``filters`` (the filters are repeated in SQL rather than a
    list of run ids, which could exceed the database's limit on bound parameters).

    ``kind``/``key``: ("episodes", "train") training returns (exploration on), ("episodes", "eval")
    evaluation returns (noise off), ("episodes", "train:sigma") an explorer column of training
    episodes, ("metric", "sigma") a metrics key. Values are in the series' units; steps in env steps.
    """
    panels = []
    for env_key, env_runs in runs_by_env(runs).items():
        where = [*filter_clauses(filters), Run.env_key == env_key]
        width = _bin_width(_max_step(session, env_runs, where, kind, key), bins)
        run_id, step, value, conditions = _source(kind, key)
        bin_ = (step // width).label("bin")
        stmt = (
            select(run_id, bin_, func.avg(value))
            .join(Run, Run.id == run_id)
            .where(*where, *conditions)
            .group_by(run_id, bin_)
        )
        grid = _grid(env_runs, session.execute(stmt).all())
        if grid is not None:
            panels.append(Panel(env_key, _bands(env_runs, grid, width)))
    return panels


def _grid(env_runs: Sequence[SelectedRun], rows: Sequence[Sequence[Any]]) -> np.ndarray | None:
    """The (run, bin) array of ``rows`` of (run id, bin, value), NaN where a run has no value; the
    values a run has in one bin are averaged (binned_panels' rows are one per (run, bin) already,
    averaged in SQL; success_panels' are one per evaluation block). None when no row is of
    ``env_runs``."""
    index = {r.id: i for i, r in enumerate(env_runs)}
    rows = [row for row in rows if row[0] in index]  # a run added since selected_runs read
    if not rows:
        return None
    ids, cols, vals = zip(*rows, strict=True)
    at = (np.asarray([index[i] for i in ids]), np.asarray(cols, dtype=int))
    shape = (len(env_runs), int(at[1].max()) + 1)
    total, count = np.zeros(shape), np.zeros(shape)
    np.add.at(total, at, np.asarray(vals, dtype=float))  # a NULL average (None) becomes NaN
    np.add.at(count, at, 1.0)
    return np.divide(total, count, out=np.full(shape, np.nan), where=count > 0)


def _bands(env_runs: Sequence[SelectedRun], grid: np.ndarray, width: int) -> list[Band]:
    groups: dict[Any, list[int]] = {}
    values: dict[Any, tuple[Any, ...]] = {}
    for i, run in enumerate(env_runs):
        key = tuple(map(hashable, run.group))
        groups.setdefault(key, []).append(i)
        values.setdefault(key, run.group)
    bands = []
    centres = (np.arange(grid.shape[1]) + 0.5) * width
    for key in sorted(groups, key=lambda k: group_sort_key(values[k])):
        block = grid[groups[key]]
        has = ~np.isnan(block).all(axis=0)
        runs = int((~np.isnan(block)).any(axis=1).sum())
        if runs == 0:
            continue
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN columns are dropped below
            q25, mid, q75 = np.nanpercentile(block[:, has], [25.0, 50.0, 75.0], axis=0)
        bands.append(Band(group_label(values[key]), values[key], centres[has], mid, q25, q75, runs))
    return bands


def noise_panels(
    session: Session,
    runs: Sequence[SelectedRun],
    filters: CompareFilters,
    key: str,
    *,
    bins: int = DEFAULT_BINS,
) -> list[Panel]:
    """Sigma or measured distance (``key`` in NOISE_KEYS) of the parameter-noise runs: from the
    metrics table, or for an env without such metrics from the training episodes' column of that
    name. Action-noise runs are left out: they store their fixed action std as ``sigma``, which is
    not the parameter-space sigma of this figure."""
    # The registry says which explorers perturb the policy (ExplorerSpec.perturbs_policy). Imported
    # here, not at the top: it loads torch, which the rest of the report does without.
    from pnoise_cli.registry import parameter_noise_explorers

    perturbing = parameter_noise_explorers()
    runs = [r for r in runs if r.explorer in perturbing]
    from_metrics = binned_panels(session, runs, filters, "metric", key, bins=bins)
    have = {p.env_key for p in from_metrics}
    rest = [r for r in runs if r.env_key not in have]
    from_episodes = (
        binned_panels(session, rest, filters, "episodes", f"train:{key}", bins=bins) if rest else []
    )
    order = list(runs_by_env(runs))
    return sorted(from_metrics + from_episodes, key=lambda p: order.index(p.env_key))


def block_success_rates(session: Session, filters: CompareFilters) -> dict[int, list[tuple[int, float]]]:
    """Per run of a SUCCESS_FAMILIES env that passes ``filters``: (global step, success rate) of
    each of its noise-free evaluation blocks of training time, in step order. One grouped query.

    A block and its success rate are compare's (its docstring; ``final_success``): the ``phase ==
    "eval"`` episodes without an evaluation_id that share a global step, and the fraction of them
    with ``solved`` true, so a run's last pair is its final success rate there. Episodes of a later
    `pnoise eval` are left out. Runs without an evaluation block are not keys.
    """
    stmt = (
        select(Episode.run_id, Episode.global_step, func.avg(episode_success(Episode)))
        .join(Run, Run.id == Episode.run_id)
        .where(
            *filter_clauses(filters),
            Run.env_family.in_(SUCCESS_FAMILIES),
            Episode.phase == "eval",
            during_training(),
        )
        .group_by(Episode.run_id, Episode.global_step)
        .order_by(Episode.run_id, Episode.global_step)
    )
    rates: dict[int, list[tuple[int, float]]] = {}
    for run_id, step, rate in session.execute(stmt):
        rates.setdefault(int(run_id), []).append((int(step), float(rate)))
    return rates


def success_panels(
    session: Session,
    runs: Sequence[SelectedRun],
    filters: CompareFilters,
    *,
    bins: int = DEFAULT_BINS,
) -> list[Panel]:
    """Evaluation success rate (in [0, 1]) against env steps, one Panel per SUCCESS_FAMILIES env
    with an evaluation block: each run's block success rates (block_success_rates) averaged per bin,
    then the median and IQR across each group's runs. The bins are those of binned_panels for the
    same runs, so the curve lines up with the evaluation returns. No query when no run in ``runs``
    is of a success family."""
    success_runs = [run for run in runs if run.env_family in SUCCESS_FAMILIES]
    if not success_runs:
        return []
    rates = block_success_rates(session, filters)
    panels = []
    for env_key, env_runs in runs_by_env(success_runs).items():
        blocks = [(run.id, step, rate) for run in env_runs for step, rate in rates.get(run.id, [])]
        if not blocks:
            continue
        # As _max_step: the runs' total_steps, or the blocks' own steps for rows without them.
        max_step = max(run.total_steps for run in env_runs) or max(step for _, step, _ in blocks)
        width = _bin_width(max_step, bins)
        grid = _grid(env_runs, [(run_id, step // width, rate) for run_id, step, rate in blocks])
        if grid is not None:
            panels.append(Panel(env_key, _bands(env_runs, grid, width)))
    return panels
