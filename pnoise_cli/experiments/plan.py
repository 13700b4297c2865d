"""What `pnoise reproduce` runs, in words: the grid, one line per (agent, explorer) and env, and
the plain `pnoise sweep` command lines that make the same runs (the same configs, hence the same
config hashes: each skips what the other finished)."""

from __future__ import annotations

import json
import shlex
from collections.abc import Iterator, Mapping, Sequence
from itertools import product
from typing import Any

from pnoise_cli.experiments.spec import EnvSpec, Experiment


def grid_lines(experiment: Experiment, seeds: int, scale: float) -> Iterator[str]:
    """One line per (agent, explorer) pair and env of the grid: its kwargs, seeds and runs."""
    budget = experiment.budget.describe(scale)
    for (agent, explorer), env in product(experiment.pairs, experiment.envs):
        runs = len(env.kwargs) * seeds
        settings = describe_kwargs(env.kwargs)
        where = f"{env.env_id} {settings}" if settings else env.env_id
        yield (
            f"{agent} + {explorer} on {where} x {seeds} seed{'' if seeds == 1 else 's'}:"
            f" {runs} run{'' if runs == 1 else 's'} of {budget}"
        )


def describe_kwargs(kwargs: Sequence[Mapping[str, Any]]) -> str:
    """``n=4..100`` (a run of consecutive integers), ``n=4,6,8``, ``a=1 b=2``; "" for no kwargs."""
    keys = list(dict.fromkeys(key for item in kwargs for key in item))
    parts = []
    for key in keys:
        values = list(dict.fromkeys(item.get(key) for item in kwargs))
        ints = [v for v in values if isinstance(v, int) and not isinstance(v, bool)]
        if len(ints) == len(values) > 2 and ints == list(range(ints[0], ints[0] + len(ints))):
            parts.append(f"{key}={ints[0]}..{ints[-1]}")
        else:
            parts.append(f"{key}={','.join(literal(v) for v in values)}")
    return " ".join(parts)


def literal(value: Any) -> str:
    """A value as `--set` and `--env-kwarg` read it back (``parse_literal``): JSON, or the string."""
    return value if isinstance(value, str) else json.dumps(value)


def kwargs_axes(kwargs: Sequence[Mapping[str, Any]]) -> list[str] | None:
    """``--env-kwarg`` values (``key=v1,v2``) whose product is ``kwargs`` in sweep order, or None
    when it is no product (then each kwargs dict is a sweep of its own)."""
    keys = list(kwargs[0]) if kwargs else []
    if any(list(item) != keys for item in kwargs):
        return None
    values = {key: list(dict.fromkeys(literal(item[key]) for item in kwargs)) for key in keys}
    combos = [dict(zip(keys, combo, strict=True)) for combo in product(*values.values())]
    if combos != [{key: literal(item[key]) for key in keys} for item in kwargs]:
        return None
    return [f"{key}={','.join(values[key])}" for key in keys]


def env_groups(envs: Sequence[EnvSpec]) -> list[tuple[list[str], list[list[str]]]]:
    """The envs that one sweep can cover together (the same kwargs), and their ``--env-kwarg``
    lists: one list per sweep (a single empty one for envs without kwargs)."""
    groups: dict[tuple[str, ...], tuple[list[str], list[list[str]]]] = {}
    for env in envs:
        key = tuple(json.dumps(dict(item), sort_keys=True) for item in env.kwargs)
        if key not in groups:
            axes = kwargs_axes(env.kwargs)
            if axes is not None:
                axis_lists = [axes]
            else:
                axis_lists = [[f"{k}={literal(v)}" for k, v in item.items()] for item in env.kwargs]
            groups[key] = ([], axis_lists)
        groups[key][0].append(env.env_id)
    return list(groups.values())


def sweep_overrides(experiment: Experiment, scale: float) -> dict[str, Any]:
    """The ``--set`` of the plain sweep: the experiment's overrides and, where it differs from the
    family's default, the scaled solve window (``Experiment.config`` sets both)."""
    from pnoise_cli.registry import ENVS, FAMILIES

    overrides = dict(experiment.overrides)
    window = experiment.budget.window_at(scale)
    if window is not None:
        defaults = {FAMILIES[ENVS[env.env_id].family].protocol().solve_window for env in experiment.envs}
        if defaults != {window}:
            overrides["protocol.solve_window"] = window
    return overrides


def sweep_commands(
    experiment: Experiment, scale: float, seeds: int, tag: str | None, population: int = 1
) -> list[str]:
    """The plain `pnoise sweep` command lines that make the grid's runs: one per agent (its
    explorers together), and per group of envs with the same kwargs."""
    agents: dict[str, list[str]] = {}
    for agent, explorer in experiment.pairs:
        agents.setdefault(agent, []).append(explorer)
    budget = f"--{experiment.budget.unit}", str(experiment.budget.at(scale))
    sets = [
        arg for k, v in sweep_overrides(experiment, scale).items() for arg in ("--set", f"{k}={literal(v)}")
    ]
    tail = [*(("--tag", tag) if tag else ()), *(("--population", str(population)) if population != 1 else ())]
    commands = []
    for agent, explorers in agents.items():
        for env_ids, axis_lists in env_groups(experiment.envs):
            for axes in axis_lists:
                args = ["pnoise", "sweep", "--agent", agent, "--explore", ",".join(explorers)]
                args += ["--env", ",".join(env_ids)]
                args += [arg for axis in axes for arg in ("--env-kwarg", axis)]
                args += ["--seeds", str(seeds), *budget, *sets, *tail]
                commands.append(shlex.join(args))
    return commands
