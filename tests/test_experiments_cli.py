"""`pnoise experiments` and the estimate behind it: the arithmetic from a fixed rate (no timing
asserts), the rate read from the steps/s the training loop stores, the cache of rates, a real
short measurement, and the table as whole values off a terminal."""

from __future__ import annotations

import json
from datetime import date
from pathlib import Path

import pytest
from typer.testing import CliRunner

from pnoise_cli.cli.app import app
from pnoise_cli.experiments.catalog import EXPERIMENTS
from pnoise_cli.experiments.estimate import (
    Rate,
    estimate,
    format_duration,
    host,
    load_rates,
    rate_groups,
    rates_path,
    read_rate,
    save_rates,
)
from pnoise_cli.experiments.spec import Budget, EnvSpec, Experiment
from pnoise_cli.report.compare.model import DEFAULT_READING

runner = CliRunner()

CHAIN = Experiment(
    id="tiny-chain",
    title="two short chains",
    figure="(test)",
    pairs=(("dqn", "param"), ("dqn", "eps-greedy")),
    envs=(EnvSpec("Chain-v0", ({"n": 4}, {"n": 5})),),
    seeds=2,
    budget=Budget("episodes", 10, solve_window=5),
    reading=DEFAULT_READING,
    metric="solved",
)
STEPS = Experiment(
    id="tiny-dense",
    title="two dense tasks",
    figure="(test)",
    pairs=(("ddpg", "none"), ("ddpg", "param")),
    envs=(EnvSpec("HalfCheetah-v5"), EnvSpec("Hopper-v5")),
    seeds=3,
    budget=Budget("steps", 1000),
    reading=DEFAULT_READING,
    metric="return",
)


def rate(
    agent: str,
    family: str,
    env_id: str,
    steps_per_second: float,
    where: str | None = None,
    population: int = 1,
) -> Rate:
    return Rate(
        agent, family, env_id, "none", where or host(), steps_per_second, "2026-01-01", 100, population
    )


def invoke(*args: str):
    return runner.invoke(app, list(args), catch_exceptions=False)


@pytest.fixture
def cache(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> Path:
    monkeypatch.setenv("PNOISE_CACHE_DIR", str(tmp_path / "cache"))
    return tmp_path / "cache"


def test_a_steps_budget_is_runs_times_steps_over_the_rate_over_the_jobs() -> None:
    rates = [rate("ddpg", "dense", "HalfCheetah-v5", 100.0)]
    found = estimate(STEPS, rates)
    # 2 pairs x 2 envs x 3 seeds = 12 runs of 1000 steps at 100 steps/s, Hopper at the family's rate.
    assert (found.env_steps, found.seconds, found.at_most) == (12_000, 120.0, False)
    assert found.describe() == "~2 min (12k env steps, 1 job)"
    halved = estimate(STEPS, rates, scale=0.5, seeds=1, jobs=2)
    assert (halved.env_steps, halved.seconds) == (2000, 10.0)
    assert halved.describe() == "~10 s (2,000 env steps, 2 jobs)"
    # A rate measured on the env itself is preferred over its family's.
    exact = estimate(STEPS, [*rates, rate("ddpg", "dense", "Hopper-v5", 50.0)])
    assert exact.seconds == 6 * 1000 / 100 + 6 * 1000 / 50


def test_an_episode_budget_is_an_upper_bound_from_the_longest_episode() -> None:
    found = estimate(CHAIN, [rate("dqn", "chain", "Chain-v0", 40.0)])
    # Per pair and seed: 10 episodes of at most 4 + 9 and 5 + 9 steps; 2 pairs x 2 seeds.
    assert found.env_steps == 4 * 10 * (13 + 14)
    assert found.at_most and found.seconds == pytest.approx(1080 / 40)
    assert found.describe() == "at most ~27 s (1,080 env steps, 1 job)"


def test_without_a_rate_there_is_no_estimate_and_it_says_why() -> None:
    found = estimate(STEPS, [rate("ddpg", "dense", "HalfCheetah-v5", 100.0, where="elsewhere")])
    assert found.seconds is None
    assert found.describe() == "no estimate: no rate for ddpg on dense (not measured) (12k env steps)"


def test_durations_and_the_rate_read_from_the_stored_steps_per_second() -> None:
    assert [format_duration(s) for s in (0.2, 45, 600, 5400, 7200, 86400 * 3, 86400 * 400)] == [
        "1 s",
        "45 s",
        "10 min",
        "1.5 h",
        "2 h",
        "3 days",
        "400 days",
    ]
    # Intervals of 100 steps ending at steps 100..400; from step 200 on: 200 steps in 1 + 1/3 s.
    points = [(100, 1000.0), (200, 50.0), (300, 100.0), (400, 300.0)]
    steps_per_second, steps = read_rate(points, every=100, skip=200)
    assert steps == 200 and steps_per_second == pytest.approx(150.0)
    with pytest.raises(ValueError, match="no steps/s measured after step 500"):
        read_rate(points, every=100, skip=500)


def test_the_cache_keeps_one_rate_per_agent_family_and_host(cache: Path) -> None:
    assert load_rates() == []
    save_rates([rate("dqn", "chain", "Chain-v0", 10.0), rate("ddpg", "dense", "Hopper-v5", 5.0)])
    save_rates([rate("dqn", "chain", "Chain-v0", 20.0), rate("dqn", "chain", "Chain-v0", 30.0, where="b")])
    assert rates_path() == cache / "rates.json"
    kept = sorted((r.agent, r.host, r.steps_per_second) for r in load_rates())
    assert kept == [("ddpg", host(), 5.0), ("dqn", "b", 30.0), ("dqn", host(), 20.0)]
    (cache / "rates.json").write_text("not json")
    assert load_rates() == []  # a broken cache is an empty one


def test_experiments_lists_every_experiment_with_whole_values_off_a_terminal(cache: Path) -> None:
    groups = rate_groups(EXPERIMENTS.values())
    # The chain's and MuJoCo's rates are of populations, of the size reproduce trains them in.
    assert ("dqn", "chain", 16) in groups and ("ddpg", "dense", 4) in groups and ("her", "fetch", 1) in groups
    save_rates(
        [
            rate(agent, family, cell.env_id, 100.0, population=k)
            for (agent, family, k), (_, cell) in groups.items()
        ]
    )
    result = invoke("experiments")
    assert result.exit_code == 0, result.output
    assert "measuring" not in result.stderr  # every rate was cached
    lines = result.stdout.splitlines()
    assert lines[1].split("\t") == [
        "id",
        "figure",
        "title",
        "claims",
        "runs",
        "budget (scale 1)",
        "estimate (this machine)",
    ]
    rows = {line.split("\t")[0]: line.split("\t") for line in lines[2 : 2 + len(EXPERIMENTS)]}
    assert list(rows) == list(EXPERIMENTS)
    chain = EXPERIMENTS["chain-5.2"]
    assert rows["chain-5.2"][2:6] == [chain.title, str(len(chain.claims)), "873", "2,000 episodes"]
    assert rows["chain-5.2"][6].startswith("at most ~") and rows["chain-5.2"][6].endswith(
        ", populations of 16)"
    )
    assert rows["atari-5.2"][2].endswith("(needs a GPU)")
    assert any(line.startswith("estimates: estimated from a short measured training rate") for line in lines)

    document = json.loads(invoke("experiments", "chain-5.2", "--format", "json", "--jobs", "4").stdout)
    (record,) = document["experiments"]
    assert record["claims"] == [claim.id for claim in chain.claims] and record["runs"] == 873
    steps = sum(3 * 2000 * (n + 9) for n in range(4, 101)) * 3
    assert record["estimate"]["env_steps"] == steps
    assert record["estimate"]["seconds"] == pytest.approx(steps / 100.0 / 4)
    assert [(r["agent"], r["population"]) for r in document["rates"]] == [
        ("dqn", 16),
        ("bootstrapped-dqn", 16),
    ]
    markdown = invoke("experiments", "chain-5.2", "--format", "markdown").stdout
    assert markdown.splitlines()[0].startswith("| id | figure | title |")


def test_in_populations_a_cell_counts_at_its_population_rate_and_one_that_cannot_at_its_own() -> None:
    single, together = (
        rate("ddpg", "dense", "HalfCheetah-v5", 100.0),
        rate("ddpg", "dense", "HalfCheetah-v5", 300.0),
    )
    together = Rate(**{**together.__dict__, "population": 4})
    # 4 cells x 3 seeds x 1000 steps: at the population's 300 steps/s of all its members.
    found = estimate(STEPS, [single, together], population=4, jobs=2)
    assert found.seconds == pytest.approx(12_000 / 300.0 / 2) and found.population == 4
    assert found.describe() == "~20 s (12k env steps, 2 jobs, populations of 4)"
    assert estimate(STEPS, [single, together], population=1).seconds == pytest.approx(12_000 / 100.0)
    assert estimate(STEPS, [single, together]).seconds == pytest.approx(12_000 / 100.0)  # STEPS' own: 1
    # Without the population's rate there is no estimate, and it says which is missing.
    missing = estimate(STEPS, [single], population=4)
    assert missing.seconds is None
    assert "no rate for ddpg on dense as a population of 4 (not measured)" in missing.describe()
    # HER on Fetch cannot train as a population: at --population 4 its cells count as single runs.
    fetch = EXPERIMENTS["fetch-reach-5.17"]
    rates = [rate("ddpg", "fetch", "FetchReach-v4", 50.0), rate("her", "fetch", "FetchReach-v4", 50.0)]
    found = estimate(fetch, rates, population=4)
    assert found.seconds == pytest.approx(12 * 500_000 / 50.0) and found.population == 1


def test_a_cached_rate_from_before_populations_is_a_single_runs_rate(cache: Path) -> None:
    rates_path().parent.mkdir(parents=True)
    old = rate("dqn", "chain", "Chain-v0", 10.0).__dict__
    del old["population"]
    rates_path().write_text(json.dumps({"rates": [old]}))
    (loaded,) = load_rates()
    assert loaded.population == 1
    save_rates([rate("dqn", "chain", "Chain-v0", 40.0, population=2)])  # another key: both kept
    assert sorted((r.population, r.steps_per_second) for r in load_rates()) == [(1, 10.0), (2, 40.0)]


def test_a_population_rate_is_measured_by_training_one_and_sums_its_members(
    monkeypatch: pytest.MonkeyPatch, cache: Path
) -> None:
    monkeypatch.setitem(EXPERIMENTS, CHAIN.id, CHAIN)
    result = invoke("experiments", CHAIN.id, "--population", "2", "--format", "json")
    assert result.exit_code == 0, result.output
    assert result.stderr.startswith("measuring the training rate of dqn on chain as a population of 2")
    (measured,) = load_rates()
    assert (measured.agent, measured.population) == ("dqn", 2)
    assert measured.steps == 2 * 450  # both members' steps after learning has started
    record = json.loads(result.stdout)["experiments"][0]
    assert record["estimate"]["seconds"] == pytest.approx(1080 / measured.steps_per_second)
    assert record["estimate"]["text"].endswith(", populations of 2)")
    again = invoke("experiments", CHAIN.id, "--population", "2")
    assert again.exit_code == 0 and "measuring" not in again.stderr
    bad = invoke("experiments", CHAIN.id, "--population", "0")
    assert bad.exit_code == 2 and bad.stderr.strip() == "error: --population must be >= 1, got 0"


def test_without_a_cached_rate_it_measures_one_by_training_and_caches_it(
    monkeypatch: pytest.MonkeyPatch, cache: Path
) -> None:
    monkeypatch.setitem(EXPERIMENTS, CHAIN.id, CHAIN)
    result = invoke("experiments", CHAIN.id, "--format", "json")
    assert result.exit_code == 0, result.output
    assert result.stderr.startswith("measuring the training rate of dqn on chain")
    (measured,) = load_rates()
    assert (measured.agent, measured.family, measured.env_id, measured.explorer) == (
        "dqn",
        "chain",
        "Chain-v0",
        "param",
    )
    assert measured.host == host() and measured.measured == date.today().isoformat()
    assert measured.steps_per_second > 0 and measured.steps == 450
    record = json.loads(result.stdout)["experiments"][0]
    assert record["estimate"]["seconds"] == pytest.approx(1080 / measured.steps_per_second)
    again = invoke("experiments", CHAIN.id)
    assert again.exit_code == 0 and "measuring" not in again.stderr


def test_an_unknown_experiment_is_one_line_and_exit_2(cache: Path) -> None:
    result = invoke("experiments", "chain-5.2", "nope")
    assert result.exit_code == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: unknown experiment 'nope'; choose one of:")
