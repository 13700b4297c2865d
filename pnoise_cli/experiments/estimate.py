"""How long an experiment's grid takes on this machine: an estimate from a short measured rate.

The rate is env steps per second of one training process, measured by really training one short
run of a representative cell (the experiment's first cell of the agent) through the training
loop (``Trainer``) into a temporary SQLite database, and read from the steps/s metric the loop
stores, over the intervals after learning has started (an agent that only acts, before its
replay holds a batch, would look several times faster). One rate is measured per (agent, env
family) and reused for the family's other envs and the agent's other explorers: a few seconds
each, where a rate per env would take minutes. Rates are cached per (agent, env family, host,
population size) in ``rates.json`` under the cache folder (``cache_dir``), with the date they
were measured.

The total: env steps of every run (``steps`` budgets: runs x steps; episode budgets: runs x
episodes x the env's longest episode, an upper bound, as the chain stops a run once it is
solved) over the rate, over the parallel jobs. In populations of K (an experiment's default
size, what ``pnoise reproduce`` trains, or ``--population K``) the cells that can train as
populations (``population.checks.population_key``) are counted at the rate of a population of
K, measured the same way on K members of one cell (seeds 0..K-1) trained as one
(``population.Population``): all its members' env steps per second together, so that a grid's
env steps over it are the grid's time in populations of K. A grid whose last population has
fewer members is counted at the full one's rate. Not counted: evaluation rollouts outside the
chain (whose rollout after every training episode is in its measured rate)."""

from __future__ import annotations

import json
import os
import socket
import tempfile
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass
from datetime import date
from pathlib import Path
from typing import Any

from pnoise_cli.config.run_config import RunConfig
from pnoise_cli.experiments.grid import Cell
from pnoise_cli.experiments.spec import Experiment

CACHE_DIR_ENV = "PNOISE_CACHE_DIR"
#: What every estimate rests on and leaves out, said beside it.
BASIS = (
    "estimated from a short measured training rate per (agent, env family), reused for the"
    " family's other envs and explorers"
)
NOT_COUNTED = (
    "populations at the measured rate of a full one (a last, smaller one too), cells that cannot"
    " train in one as single runs; not counted: evaluation rollouts (the chain's are in its rate)"
)
RATES_FILE = "rates.json"


@dataclass(frozen=True)
class Measurement:
    """How one family's rate is measured: ``steps`` env steps in all, the steps/s metric stored
    every ``every`` steps, read from step ``skip`` on (after learning has started), with
    ``overrides`` that make the short run representative of the long one's steady state."""

    steps: int
    every: int
    skip: int
    overrides: Mapping[str, Any]


#: Per env family. The chain: learning from the first episode's end (the run's five would be up
#: to 545 steps at N = 100), never stopping when solved; DDPG learns once a batch of 128 is in the
#: replay; on Fetch the 16 envs' episodes (16 x 50 steps) reach the goal replay only when they
#: end; the Atari agents learn after 100 random steps instead of 50 000 (at their own pace from
#: then on), with a replay of 10 000 frames instead of a million (the same work per update).
MEASUREMENTS: dict[str, Measurement] = {
    "chain": Measurement(
        600, 50, 150, {"agent.learning_starts_episodes": 1, "protocol.stop_when_solved": False}
    ),
    "dense": Measurement(800, 100, 200, {}),
    "sparse": Measurement(800, 100, 200, {}),
    "fetch": Measurement(1400, 200, 800, {}),
    "atari": Measurement(350, 50, 150, {"agent.learning_starts_steps": 100, "agent.buffer_size": 10_000}),
}
#: A family not listed above (one registered later): DDPG's measurement, which suits most.
DEFAULT_MEASUREMENT = Measurement(800, 100, 200, {})


@dataclass(frozen=True)
class Rate:
    """A measured rate: env steps per second of one training process of ``agent`` on an env of
    ``family`` (measured on ``env_id`` with ``explorer``) on ``host``, on ``measured`` (a date);
    where ``population`` > 1, of a population of that many members, all their env steps
    together."""

    agent: str
    family: str
    env_id: str
    explorer: str
    host: str
    steps_per_second: float
    measured: str
    steps: int  # the env steps the rate was read over (all members' together)
    population: int = 1  # members trained as one population (a cache from before it: 1)

    def describe(self) -> str:
        together = f" as a population of {self.population}" if self.population > 1 else ""
        return (
            f"{self.agent} on {self.family} ({self.env_id}, {self.explorer}){together}:"
            f" {self.steps_per_second:,.0f} steps/s, measured {self.measured} on {self.host}"
        )


def host() -> str:
    return socket.gethostname() or "unknown-host"


def cache_dir() -> Path:
    """PNOISE_CACHE_DIR, else XDG_CACHE_HOME/pnoise, else ~/.cache/pnoise."""
    given = os.environ.get(CACHE_DIR_ENV)
    if given:
        return Path(given).expanduser()
    xdg = os.environ.get("XDG_CACHE_HOME")
    return (Path(xdg).expanduser() if xdg else Path.home() / ".cache") / "pnoise"


def rates_path() -> Path:
    return cache_dir() / RATES_FILE


def load_rates(path: Path | None = None) -> list[Rate]:
    """The cached rates; a missing or unreadable file is an empty cache (it is only a cache)."""
    path = path or rates_path()
    try:
        entries = json.loads(path.read_text())["rates"]
        return [Rate(**entry) for entry in entries]
    except (OSError, ValueError, KeyError, TypeError):
        return []


def save_rates(rates: Iterable[Rate], path: Path | None = None) -> None:
    """Replace the cached rates of the same (agent, family, host, population) with ``rates``,
    atomically."""
    path = path or rates_path()
    new = list(rates)
    replaced = {rate_key(r) for r in new}
    kept = [r for r in load_rates(path) if rate_key(r) not in replaced]
    path.parent.mkdir(parents=True, exist_ok=True)
    text = json.dumps({"rates": [asdict(r) for r in kept + new]}, indent=2) + "\n"
    with tempfile.NamedTemporaryFile("w", dir=path.parent, delete=False, suffix=".tmp") as tmp:
        tmp.write(text)
    os.replace(tmp.name, path)


def rate_key(rate: Rate) -> tuple[str, str, str, int]:
    return (rate.agent, rate.family, rate.host, rate.population)


def family_of(env_id: str) -> str:
    from pnoise_cli.registry import ENVS

    return ENVS[env_id].family


#: (agent, env family, population size): what one rate is measured and cached for.
GroupKey = tuple[str, str, int]


def measured_config(experiment: Experiment, cell: Cell, seed: int = 0) -> RunConfig:
    """``cell``'s config as its rate is measured (MEASUREMENTS of its family): a steps cap
    beside the episode cap of an episode budget."""
    from pnoise_cli.registry import resolve_config

    how = MEASUREMENTS.get(family_of(cell.env_id), DEFAULT_MEASUREMENT)
    overrides = {**experiment.overrides, **how.overrides, "protocol.metrics_every_steps": how.every}
    return resolve_config(
        cell.agent, cell.explorer, cell.env_id, dict(cell.kwargs), seed, overrides, None, how.steps
    )


def population_of(experiment: Experiment, cell: Cell, population: int | None = None) -> int:
    """The population size ``cell`` is counted in: ``population`` (None: the experiment's, what
    ``pnoise reproduce`` trains by default), or 1 where the cell cannot train as a population
    (``population_key``: so far DQN, Bootstrapped DQN and DDPG on flat observations)."""
    population = experiment.population if population is None else population
    if population == 1:
        return 1
    from pnoise_cli.population.checks import population_key

    return population if population_key(measured_config(experiment, cell)) is not None else 1


def rate_groups(
    experiments: Iterable[Experiment], population: int | None = None
) -> dict[GroupKey, tuple[Experiment, Cell]]:
    """(agent, env family, population size) -> the experiment and cell its rate is measured on:
    the first cell of that agent on that family in the order given, per population size
    (``population``; None: each experiment's own)."""
    groups: dict[GroupKey, tuple[Experiment, Cell]] = {}
    for experiment in experiments:
        size = experiment.population if population is None else population
        seen: set[tuple[str, str]] = set()
        for cell in experiment.cells():
            family = family_of(cell.env_id)
            if (cell.agent, family) not in seen:  # population_of builds a config: once per group
                seen.add((cell.agent, family))
                groups.setdefault(
                    (cell.agent, family, population_of(experiment, cell, size)), (experiment, cell)
                )
    return groups


def measure(experiment: Experiment, cell: Cell, workdir: Path, population: int = 1) -> Rate:
    """Train a short run of ``cell`` (MEASUREMENTS of its family) into a database in
    ``workdir`` and read its rate from the steps/s the loop stored; with ``population`` > 1,
    that many runs of it (seeds 0..K-1) as one population, whose rate is the sum of its
    members' (each stores the steps/s of its own env steps, which advance in lockstep)."""
    from sqlalchemy import select

    from pnoise_cli.population.population import Population
    from pnoise_cli.training.loop import Trainer
    from storage.db import open_database
    from storage.models import Metric

    family = family_of(cell.env_id)
    how = MEASUREMENTS.get(family, DEFAULT_MEASUREMENT)
    configs = [measured_config(experiment, cell, seed) for seed in range(population)]
    with open_database(str(workdir / "measure.db")) as database:
        if population == 1:
            run_ids = [Trainer(configs[0], database, show_progress=False).run().run_id]
        else:
            run_ids = [result.run_id for result in Population(configs, database).run()]
        with database.session() as session:
            members = [
                session.execute(
                    select(Metric.step, Metric.value)
                    .where(Metric.run_id == run_id, Metric.key == "steps_per_second")
                    .order_by(Metric.step)
                ).all()
                for run_id in run_ids
            ]
    read = [
        read_rate([(int(step), float(value)) for step, value in points], how.every, how.skip)
        for points in members
    ]
    return Rate(
        cell.agent,
        family,
        cell.env_id,
        cell.explorer,
        host(),
        sum(rate for rate, _ in read),
        date.today().isoformat(),
        sum(steps for _, steps in read),
        population,
    )


def read_rate(points: Sequence[tuple[int, float]], every: int, skip: int) -> tuple[float, int]:
    """The rate over the metric intervals that start at or after ``skip`` (each point: the step
    an interval of ``every`` steps ended at, its steps/s): their steps over their seconds."""
    used = [(step, value) for step, value in points if step - every >= skip and value > 0]
    if not used:
        raise ValueError(f"no steps/s measured after step {skip} (points: {len(points)})")
    seconds = sum(every / value for _, value in used)
    return len(used) * every / seconds, len(used) * every


def measure_all(
    groups: Mapping[GroupKey, tuple[Experiment, Cell]],
) -> tuple[list[Rate], dict[GroupKey, str]]:
    """Measure every group; a group whose run fails (an env not installed) gets a one-line why."""
    rates: list[Rate] = []
    failed: dict[GroupKey, str] = {}
    with tempfile.TemporaryDirectory(prefix="pnoise-measure-") as folder:
        for index, (key, (experiment, cell)) in enumerate(groups.items()):
            workdir = Path(folder) / str(index)
            workdir.mkdir()
            try:
                rates.append(measure(experiment, cell, workdir, key[2]))
            except Exception as exc:  # any failure leaves just this estimate open
                failed[key] = f"{type(exc).__name__}: {' '.join(str(exc).split())}"
    return rates, failed


# -- the estimate ------------------------------------------------------------------------------


@dataclass(frozen=True)
class Estimate:
    """An experiment's grid at a scale and seeds: its env steps (an upper bound where
    ``at_most``), and its wall time over ``jobs`` processes (None where a rate is missing)."""

    env_steps: int
    at_most: bool
    seconds: float | None
    jobs: int
    population: int  # the largest population size counted (1: single runs only)
    rates: tuple[Rate, ...]
    missing: tuple[str, ...]  # "agent on family: why", for groups without a rate

    def describe(self) -> str:
        """E.g. "at most ~2.1 h (1.3M env steps, 1 job, populations of 16)", or why there is no
        estimate."""
        bound = "at most " if self.at_most else ""
        jobs = f"{self.jobs} job{'' if self.jobs == 1 else 's'}"
        if self.population > 1:
            jobs += f", populations of {self.population}"
        steps = f"{format_count(self.env_steps)} env steps"
        if self.seconds is None:
            return f"no estimate: no rate for {'; '.join(self.missing)} ({bound}{steps})"
        return f"{bound}~{format_duration(self.seconds)} ({steps}, {jobs})"


def episode_bound(env_id: str, kwargs: Mapping[str, Any]) -> int | None:
    """The longest episode of the env (the chain: N + 9 steps, envs/chain.py), or None."""
    import gymnasium as gym

    from pnoise_cli.registry import ENVS

    entry = ENVS[env_id]
    resolved = {**{k: v.default for k, v in entry.kwargs.items()}, **kwargs}
    gym_id = entry.gym_id or env_id
    limit = gym.spec(gym_id).max_episode_steps
    if limit:
        return int(limit)
    env = gym.make(gym_id, **resolved)
    try:
        horizon = getattr(env.unwrapped, "horizon", None)
    finally:
        env.close()
    return None if horizon is None else int(horizon)


def cell_steps(experiment: Experiment, cell: Cell, scale: float) -> int | None:
    """Env steps of one run of ``cell`` at ``scale`` (episode budgets: at most)."""
    amount = experiment.budget.at(scale)
    if experiment.budget.unit == "steps":
        return amount
    bound = episode_bound(cell.env_id, cell.kwargs)
    return None if bound is None else amount * bound


def find_rate(
    rates: Sequence[Rate], agent: str, env_id: str, family: str, here: str, population: int = 1
) -> Rate | None:
    """This host's rate of ``agent`` on ``env_id`` if one was measured there, else on its family
    (of a population of ``population``)."""
    mine = [
        r
        for r in rates
        if r.host == here and r.agent == agent and r.family == family and r.population == population
    ]
    exact = [r for r in mine if r.env_id == env_id]
    found = exact or mine
    return found[-1] if found else None


def estimate(
    experiment: Experiment,
    rates: Sequence[Rate],
    *,
    scale: float = 1.0,
    seeds: int | None = None,
    jobs: int = 1,
    failed: Mapping[GroupKey, str] | None = None,
    here: str | None = None,
    runs_of: Callable[[Cell], int] | None = None,
    population: int | None = None,
) -> Estimate:
    """The grid's env steps and wall time: per cell, seeds x its steps / its rate; over ``jobs``
    (runs, or populations of ``population``, in parallel; None: the experiment's own size).
    ``runs_of``: how many of a cell's runs to count instead of all its seeds (a dry run counts
    those a database has not finished)."""
    here = host() if here is None else here
    seeds_of = experiment.seeds if seeds is None else seeds
    total_steps, seconds = 0, 0.0
    used: dict[GroupKey, Rate] = {}
    missing: dict[GroupKey, str] = {}
    sizes: dict[tuple[str, str], int] = {}
    population = experiment.population if population is None else population
    for cell in experiment.cells():
        count = seeds_of if runs_of is None else runs_of(cell)
        if count == 0:
            continue
        steps = cell_steps(experiment, cell, scale)
        family = family_of(cell.env_id)
        if (cell.agent, family) not in sizes:
            sizes[(cell.agent, family)] = population_of(experiment, cell, population)
        key = (cell.agent, family, sizes[(cell.agent, family)])
        if steps is None:
            missing[key] = f"{cell.env_id}: no episode length to bound its steps"
            continue
        total_steps += count * steps
        rate = find_rate(rates, cell.agent, cell.env_id, family, here, key[2])
        if rate is None:
            why = (failed or {}).get(key, "not measured")
            together = f" as a population of {key[2]}" if key[2] > 1 else ""
            missing[key] = f"{cell.agent} on {family}{together} ({why})"
            continue
        used[key] = rate
        seconds += count * steps / rate.steps_per_second
    return Estimate(
        env_steps=total_steps,
        at_most=experiment.budget.unit == "episodes",
        seconds=None if missing else seconds / jobs,
        jobs=jobs,
        population=max([1, *(size for (_, _, size) in used)]),
        rates=tuple(used.values()),
        missing=tuple(missing.values()),
    )


def format_duration(seconds: float) -> str:
    """45 s, 12 min, 3.4 h, 2.1 days: two significant digits, which is all an estimate has."""
    if seconds < 90:
        return f"{max(1, round(seconds))} s"
    if seconds < 90 * 60:
        return f"{round(seconds / 60)} min"
    if seconds < 48 * 3600:
        return f"{seconds / 3600:.2g} h"
    days = seconds / 86400
    return f"{days:.2g} days" if days < 100 else f"{days:,.0f} days"


def format_count(n: int) -> str:
    """1,234; 56k; 1.3M: env steps to two or three significant digits."""
    if n < 10_000:
        return f"{n:,}"
    if n < 1_000_000:
        return f"{n / 1000:.3g}k"
    if n < 1_000_000_000:
        return f"{n / 1e6:.3g}M"
    return f"{n / 1e9:.3g}G"


def missing_groups(
    experiments: Iterable[Experiment],
    rates: Sequence[Rate],
    here: str | None = None,
    population: int | None = None,
) -> dict[GroupKey, tuple[Experiment, Cell]]:
    """The (agent, family, population) groups of ``experiments`` that have no rate on this host."""
    here = host() if here is None else here
    have = {(r.agent, r.family, r.population) for r in rates if r.host == here}
    return {key: value for key, value in rate_groups(experiments, population).items() if key not in have}
