"""The API's tables as pandas DataFrames: runs, episodes, evaluations, metrics (docs/api.md lists
their columns). Every function takes compare's filters (``env``, ``agent``, ``explorer``,
``tag``, ``status``: a name or a list of names); unlike compare they default to every status, as
`pnoise export` does, so that nothing is left out without a word.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Literal

from pnoise_cli.api.source import (
    Names,
    Source,
    child_table,
    frame,
    make_filters,
    opened,
    runs_table,
    with_run_context,
)

if TYPE_CHECKING:
    import pandas as pd

Phase = Literal["train", "eval", "all"]
PHASES: tuple[str, ...] = ("train", "eval", "all")


def runs(
    source: Source,
    *,
    env: Names = None,
    agent: Names = None,
    explorer: Names = None,
    tag: Names = None,
    status: Names = None,
) -> pd.DataFrame:
    """One row per run (every column of the runs table; config, env_kwargs, package_versions and
    resumes as Python values), in uuid order."""
    filters = make_filters(env, agent, explorer, tag, status, default_status=None)
    with opened(source) as where:
        return frame("runs", runs_table(where, filters))


def _child(
    name: str, source: Source, env: Names, agent: Names, explorer: Names, tag: Names, status: Names
) -> pd.DataFrame:
    filters = make_filters(env, agent, explorer, tag, status, default_status=None)
    with opened(source) as where:
        selected = runs_table(where, filters)
        rows = child_table(where, name, selected)
    return with_run_context(frame(name, rows), frame("runs", selected))


def episodes(
    source: Source,
    phase: Phase = "train",
    *,
    env: Names = None,
    agent: Names = None,
    explorer: Names = None,
    tag: Names = None,
    status: Names = None,
) -> pd.DataFrame:
    """The episodes of the selected runs, one phase at a time: ``"train"`` (the default: the
    training episodes, exploration on), ``"eval"`` (the noise-free evaluation episodes; those of
    a `pnoise eval` have an ``evaluation_id``, those of training-time blocks none), or ``"all"``
    (both, told apart by ``phase``)."""
    if phase not in PHASES:
        raise ValueError(f"unknown phase {phase!r}: choose one of {', '.join(PHASES)}")
    data = _child("episodes", source, env, agent, explorer, tag, status)
    if phase != "all":
        data = data[data["phase"] == phase].reset_index(drop=True)
    return data


def evaluations(
    source: Source,
    *,
    env: Names = None,
    agent: Names = None,
    explorer: Names = None,
    tag: Names = None,
    status: Names = None,
) -> pd.DataFrame:
    """The `pnoise eval` blocks of the selected runs (the evaluations table); their episodes are
    ``episodes(source, "eval")`` rows with that ``evaluation_id``."""
    return _child("evaluations", source, env, agent, explorer, tag, status)


def metrics(
    source: Source,
    key: Names = None,
    *,
    env: Names = None,
    agent: Names = None,
    explorer: Names = None,
    tag: Names = None,
    status: Names = None,
) -> pd.DataFrame:
    """The scalar series of the selected runs (losses, sigma, distance, steps_per_second, ...),
    one row per (run, key, step); ``key`` keeps only those keys."""
    data = _child("metrics", source, env, agent, explorer, tag, status)
    if key is not None:
        keys = [key] if isinstance(key, str) else list(key)
        data = data[data["key"].isin(keys)].reset_index(drop=True)
    return data
