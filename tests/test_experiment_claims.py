"""Claims as predicates over real stored runs (pnoise_cli.experiments): which runs an experiment
reads at which scale, what it leaves out and says, the verdict rules, and `pnoise claims` on a
database and on its bundle.

The runs: a small chain experiment (n = 12 and 16, dqn + param and dqn + eps-greedy, 3 seeds,
60 episodes, solved after 5 optimal evaluations) trained by a plain `pnoise sweep`, so that the
experiment reads runs it did not make itself; then the same grid at half the budget (scale 0.5),
and one run with a setting the experiment does not make."""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

import pytest
from typer.testing import CliRunner

from pnoise_cli.cli.app import app
from pnoise_cli.experiments.catalog import EXPERIMENTS
from pnoise_cli.experiments.claim_comparisons import improves
from pnoise_cli.experiments.claims import (
    Claim,
    Finding,
    Scope,
    all_of,
    at_least_of,
    combine,
    fewer_episodes,
    never_rewarded,
    solves,
)
from pnoise_cli.experiments.runs import ExperimentRuns, Outcome
from pnoise_cli.experiments.selection import experiment_runs
from pnoise_cli.experiments.spec import Budget, EnvSpec, Experiment
from pnoise_cli.report.compare.model import DEFAULT_READING
from pnoise_cli.report.stats import Interval
from storage.db import open_database

PARAM, EPS = ("dqn", "param"), ("dqn", "eps-greedy")
GRID = ["--agent", "dqn", "--explore", "param,eps-greedy", "--env-kwarg", "n=12,16", "--seeds", "3"]


def longer_than_12(kwargs: Any) -> bool:
    return int(kwargs["n"]) > 12


TINY = Experiment(
    id="tiny-chain",
    title="a small chain",
    figure="(test)",
    pairs=(PARAM, EPS),
    envs=(EnvSpec("Chain-v0", ({"n": 12}, {"n": 16})),),
    seeds=3,
    budget=Budget("episodes", 60, solve_window=5),
    reading=DEFAULT_READING,
    metric="solved",
    claims=(
        Claim("tiny-param-all", "param solves every n", "(test)", solves(Scope(PARAM), at_least=1.0)),
        Claim(
            "tiny-eps-none",
            "eps-greedy solves no n > 12",
            "(test)",
            solves(Scope(EPS, where=longer_than_12, words="at n > 12"), at_most=0.0),
        ),
        Claim(
            "tiny-param-beats-eps",
            "param needs fewer episodes",
            "(test)",
            improves(Scope(PARAM), Scope(EPS), fewer_episodes, "episodes to solve"),
        ),
        Claim("tiny-eps-unrewarded", "eps-greedy never gets a reward", "(test)", never_rewarded(Scope(EPS))),
    ),
)


def invoke(*args: str, code: int = 0) -> str:
    result = CliRunner().invoke(app, list(args))
    assert result.exit_code == code, result.output
    return result.output


@pytest.fixture(scope="module")
def db(tmp_path_factory: pytest.TempPathFactory) -> str:
    path = str(tmp_path_factory.mktemp("claims") / "runs.db")
    invoke(
        "sweep", *GRID, "--episodes", "60", "--set", "protocol.solve_window=5", "--tag", "full", "--db", path
    )
    # The same grid at half the budget: 30 episodes and, as the experiment scales it, a window of
    # round(5 x 0.5) = 2 (Python rounds 2.5 to even).
    invoke(
        "sweep", *GRID, "--episodes", "30", "--set", "protocol.solve_window=2", "--tag", "half", "--db", path
    )
    # A setting the experiment does not make (another learning rate).
    invoke(
        "train", "--env-kwarg", "n=12", "--seed", "0", "--episodes", "60", "--set", "protocol.solve_window=5",
        "--set", "agent.learning_rate=0.01", "-q", "--db", path,
    )  # fmt: skip
    return path


@pytest.fixture
def tiny() -> Iterator[Experiment]:
    EXPERIMENTS[TINY.id] = TINY
    yield TINY
    del EXPERIMENTS[TINY.id]


def compare_records(db: str, tag: str) -> dict[tuple[str, str], dict[str, Any]]:
    """compare's own rows of one sweep: the independent count the claims must match."""
    rows = json.loads(invoke("compare", "--db", db, "--tag", tag, "--format", "json"))
    return {(r["env_key"], r["explorer"]): r for r in rows}


def read(db: str, scale: float | None = None) -> ExperimentRuns:
    with open_database(db, create=False, read_only=True) as database, database.session() as session:
        runs = experiment_runs(session, TINY, scale)
        runs.session = None  # type: ignore[assignment]  # closed below; the tests read outcomes only
        return runs


def test_runs_of_a_plain_sweep_belong_to_the_experiment_at_their_scale(db: str) -> None:
    """The largest scale by default (1: 60 episodes); the half-budget runs are another scale,
    counted and not read; the run with another learning rate is another setting, counted."""
    runs = read(db)
    assert runs.scale == 1.0
    assert len(runs.outcomes) == 12
    assert {o.cap for o in runs.outcomes} == {60}
    assert runs.other_scales == {0.5: 12}
    assert runs.other_settings == 1
    assert runs.notes() == [
        "runs at other scales, not read: 12 at scale 0.5 (--scale reads them)",
        "1 runs of the grid's cells with other settings (a --set or another budget rule), not read",
    ]
    half = read(db, 0.5)
    assert (half.scale, len(half.outcomes), half.other_scales) == (0.5, 12, {1.0: 12})
    assert {o.cap for o in half.outcomes} == {30}


def test_the_verdicts_count_what_compare_counts(db: str, tiny: Experiment) -> None:
    """Each claim's k/n is compare's solved k/n of the same runs, and its verdict follows."""
    rows = compare_records(db, "full")
    solved = {key: (r["solved_runs"], r["runs"]) for key, r in rows.items()}
    param_k = sum(k for (env, explorer), (k, _) in solved.items() if explorer == "param")
    eps_16 = solved[("Chain-v0(n=16)", "eps-greedy")][0]
    records = json.loads(invoke("claims", "tiny-chain", "--db", db, "--format", "json"))
    results = {r["claim"]: r for r in records if r["scale"] == 1.0}
    param_all = results["tiny-param-all"]
    assert param_all["statistic"].startswith(f"solved {param_k}/6 runs of dqn param")
    assert param_all["verdict"] == ("holds" if param_k == 6 else "fails")
    assert param_all["n"] == 6 and param_all["scale"] == 1.0
    eps_none = results["tiny-eps-none"]
    assert eps_none["statistic"].startswith(f"solved {eps_16}/3 runs of dqn eps-greedy at n > 12")
    assert eps_none["verdict"] == ("holds" if eps_16 == 0 else "fails")
    # Every chain episode that reaches s1 earns 0.001: eps-greedy's runs are rewarded.
    assert results["tiny-eps-unrewarded"]["verdict"] == "fails"
    # Both scales are checked, largest first, and no verdict stands for another scale.
    everything = json.loads(invoke("claims", "tiny-chain", "--db", db, "--format", "json"))
    assert [r["scale"] for r in everything] == [1.0] * 4 + [0.5] * 4
    only_half = json.loads(invoke("claims", "tiny-chain", "--db", db, "--format", "json", "--scale", "0.5"))
    assert [r["scale"] for r in only_half] == [0.5] * 4
    assert all(set(r["run_ids"]).isdisjoint(param_all["run_ids"]) for r in only_half)


def test_claims_read_a_bundle_as_they_read_its_database(db: str, tiny: Experiment, tmp_path: Path) -> None:
    invoke("export", str(tmp_path / "bundle"), "--db", db)
    from_db = invoke("claims", "tiny-chain", "--db", db, "--format", "json")
    from_bundle = invoke("claims", "tiny-chain", "--bundle", str(tmp_path / "bundle"), "--format", "json")
    assert json.loads(from_bundle) == json.loads(from_db)


def test_table_and_markdown_name_every_claim_and_what_was_left_out(db: str, tiny: Experiment) -> None:
    table = invoke("claims", "tiny-chain", "--db", db)
    markdown = invoke("claims", "tiny-chain", "--db", db, "--format", "markdown")
    for text in (table, markdown):
        for claim in TINY.claims:
            assert claim.id in text
        assert "tiny-chain at scale 1: runs at other scales, not read: 12 at scale 0.5" in text


def test_bad_input_is_one_line_and_exit_2(db: str, tmp_path: Path) -> None:
    for args, words in (
        (["claims", "no-such", "--db", db], "unknown experiment 'no-such'; choose one of: chain-5.2"),
        (["claims", "--db", db, "--bundle", str(tmp_path)], "give --db or --bundle, not both"),
        (["claims", "--db", db, "--scale", "0"], "--scale must be > 0"),
        (["claims", "--bundle", str(tmp_path / "absent")], "no such folder"),
        (["claims", "--page", str(tmp_path), "chain-5.2"], "--page reads the bundles in DIR/data/"),
    ):
        output = invoke(*args, code=2)
        assert words in output
        assert len(output.strip().splitlines()) == 1, output


# -- the verdict rules, on outcomes made by hand ----------------------------------------------------


def outcome(run_id: int, n: int, pair: tuple[str, str], solved: bool, episodes: int | None) -> Outcome:
    return Outcome(
        run_id=run_id,
        agent=pair[0],
        explorer=pair[1],
        env_id="Chain-v0",
        env_kwargs={"n": n},
        env_key=f"Chain-v0(n={n})",
        solved=solved,
        episodes_to_solve=episodes,
        cap=60,
        train_episodes=episodes or 60,
        final=None,
        final_success=None,
        eval_successes=None,
        eval_total=None,
        from_start=False,
        solved_train=0,
    )


def runs_of(outcomes: list[Outcome], experiment: Experiment = TINY) -> ExperimentRuns:
    cells = tuple(experiment.cells())
    return ExperimentRuns(cells, experiment.seeds, 1.0, outcomes, [], session=None)  # type: ignore[arg-type]


#: TINY with one length, n = 12: 3 runs per pair make its grid.
ONE_LENGTH = replace(TINY, envs=(EnvSpec("Chain-v0", ({"n": 12},)),))


def test_missing_runs_are_counted_both_ways() -> None:
    """5 of the grid's 6 param runs: all solved is undecided (the sixth may fail), one unsolved
    fails whatever the sixth does."""
    check = solves(Scope(PARAM), at_least=1.0)
    five_solved = [outcome(i, 12 if i < 3 else 16, PARAM, True, 10) for i in range(5)]
    finding = check(runs_of(five_solved))
    assert (finding.verdict, finding.reason) == ("undecided", "1 of the grid's runs not there")
    one_unsolved = [*five_solved[:4], outcome(4, 16, PARAM, False, None)]
    assert check(runs_of(one_unsolved)).verdict == "fails"
    six = [*five_solved, outcome(5, 16, PARAM, True, 20)]
    assert check(runs_of(six)).verdict == "holds"
    # "none solves": one solved fails it; none solved with a run missing is undecided.
    none = solves(Scope(PARAM), at_most=0.0)
    assert none(runs_of(six)).verdict == "fails"
    unsolved_five = [outcome(i, 12 if i < 3 else 16, PARAM, False, None) for i in range(5)]
    assert none(runs_of(unsolved_five)).verdict == "undecided"
    assert solves(Scope(EPS), at_least=1.0)(runs_of(six)).verdict == "not run"


def test_every_seed_solved_counts_only_cells_with_all_their_runs() -> None:
    """n = 12 has its 3 seeds (2 solved), n = 16 one seed, solved: the one-seed cell must not
    read as "every seed solved"; it is named as not counted."""
    runs = [
        outcome(0, 12, PARAM, True, 10),
        outcome(1, 12, PARAM, True, 12),
        outcome(2, 12, PARAM, False, None),
        outcome(3, 16, PARAM, True, 11),
    ]
    statistic = solves(Scope(PARAM), at_least=1.0)(runs_of(runs)).statistic
    assert (
        "every seed solved in 0/1 cells; the median over seeds solved in 1/1 cells of 3 runs"
        " (1 cells with fewer runs there not counted)"
    ) in statistic
    complete = [*runs[:2], outcome(2, 12, PARAM, True, 9)]
    statistic = solves(Scope(PARAM), at_least=1.0)(runs_of(complete)).statistic
    assert statistic.endswith("every seed solved in 1/1 cells; the median over seeds solved in 1/1 cells)"), (
        statistic
    )


def test_the_median_over_seeds_is_solved_where_more_than_half_of_them_solve() -> None:
    """Fig. 5.2 plots the median of 3 seeds: n = 12 with 1 of 3 solved has no point (its median
    is the cap), n = 16 with 2 of 3 solved has one."""
    runs = [
        outcome(0, 12, PARAM, True, 10),
        outcome(1, 12, PARAM, False, None),
        outcome(2, 12, PARAM, False, None),
        outcome(3, 16, PARAM, True, 11),
        outcome(4, 16, PARAM, True, 30),
        outcome(5, 16, PARAM, False, None),
    ]
    statistic = solves(Scope(PARAM), at_least=1.0)(runs_of(runs)).statistic
    assert "every seed solved in 0/2 cells; the median over seeds solved in 1/2 cells" in statistic


def test_improvement_leaves_out_a_task_with_too_few_runs_and_says_so() -> None:
    """A task whose seeds are still running on one side (one param run at n = 16) is left out of
    P(X > Y) and counted in the statistic, instead of leaving the claim with no estimate; the
    runs used are the counted tasks' only, and the verdict stays undecided while the grid's runs
    are not all there."""
    check = improves(Scope(PARAM), Scope(EPS), fewer_episodes, "episodes")
    fast = [outcome(i, 12, PARAM, True, 10 + i) for i in range(3)]
    slow = [outcome(10 + i, 12, EPS, True, 40 + i) for i in range(3)]
    half = [outcome(20, 16, PARAM, True, 50), *(outcome(21 + i, 16, EPS, True, 5 + i) for i in range(3))]
    finding = check(runs_of(fast + slow + half))
    assert finding.interval == Interval(1.0, 1.0, 1.0)
    assert "(1 tasks with fewer than 3 runs on a side not counted)" in finding.statistic, finding.statistic
    assert (finding.n, sorted(finding.run_ids)) == (6, [0, 1, 2, 10, 11, 12])
    assert finding.verdict == "undecided"


def test_improvement_holds_fails_or_is_undecided_by_its_interval() -> None:
    check = improves(Scope(PARAM), Scope(EPS), fewer_episodes, "episodes")
    fast = [outcome(i, 12, PARAM, True, 10 + i) for i in range(3)]
    slow = [outcome(10 + i, 12, EPS, True, 40 + i) for i in range(3)]
    holds = check(runs_of(fast + slow, ONE_LENGTH))
    assert holds.verdict == "holds" and holds.interval == Interval(1.0, 1.0, 1.0)
    slow_param = [outcome(i, 12, PARAM, True, 40 + i) for i in range(3)]
    fast_eps = [outcome(10 + i, 12, EPS, True, 10 + i) for i in range(3)]
    fails = check(runs_of(slow_param + fast_eps, ONE_LENGTH))
    assert fails.verdict == "fails" and fails.interval == Interval(0.0, 0.0, 0.0)
    mixed = [outcome(i, 12, PARAM, True, e) for i, e in enumerate((10, 30, 50))] + [
        outcome(10 + i, 12, EPS, True, e) for i, e in enumerate((20, 40, 60))
    ]
    undecided = check(runs_of(mixed, ONE_LENGTH))
    assert undecided.verdict == "undecided" and undecided.reason == "the 95 % CI spans 0.5"
    two = check(runs_of(fast[:2] + slow, ONE_LENGTH))
    assert (two.verdict, two.reason) == ("undecided", "fewer than 3 runs on a side of a task")
    # TINY's grid has n = 16 too: with its runs not there, the same clear win is undecided, and
    # says why (before, P over the tasks there was a verdict on the whole claim).
    partial = check(runs_of(fast + slow))
    assert partial.interval == Interval(1.0, 1.0, 1.0)
    assert (partial.verdict, partial.reason) == (
        "undecided",
        "6 of the grid's runs not there (the statistic is over the runs there)",
    )


def test_parts_combine() -> None:
    def fixed(verdict: Any) -> Any:
        return lambda runs: Finding(verdict, f"part {verdict}", reason="" if verdict == "holds" else "why")

    assert combine([Finding("holds", "a"), Finding("holds", "b")]).verdict == "holds"
    assert combine([Finding("holds", "a"), Finding("fails", "b")]).verdict == "fails"
    assert combine([Finding("undecided", "a", reason="r"), Finding("fails", "b")]).verdict == "fails"
    assert combine([Finding("holds", "a"), Finding("not run", "b")]).verdict == "undecided"
    assert combine([Finding("not run", "a"), Finding("not run", "a")]) == Finding("not run", "a")
    assert combine([Finding("not run", "a"), Finding("not run", "b")]).statistic == (
        "no finished run of its cells at this scale"
    )
    finding = all_of(fixed("holds"), fixed("undecided"))(runs_of([]))
    assert finding.verdict == "undecided"
    assert finding.statistic == "part holds; part undecided (undecided)"
    assert finding.reason == "part undecided: why"


def test_every_thesis_claim_is_listed_once() -> None:
    """shared/CLAIMS.md's 28 claims, each in one experiment, plus the Atari CPU check."""
    ids = [claim.id for e in EXPERIMENTS.values() for claim in e.claims]
    assert len(ids) == len(set(ids)) == 29
    claims_md = Path(__file__).parents[2] / "shared" / "CLAIMS.md"
    if claims_md.is_file():
        listed = {
            line.split("|")[1].strip() for line in claims_md.read_text().splitlines() if line.startswith("| ")
        }
        listed -= {"id"}
        assert listed == set(ids) - {"atari-pong-learns"}


def test_on_most_tasks_names_the_tasks_it_fails_on_as_well_as_those_it_holds_on() -> None:
    """dense-no-noise-competitive over 4 tasks: one holds, one fails, two open; the statistic names
    the failing one too (it was left out of both the statistic and the reason)."""

    def verdict_of(verdict: str) -> Callable[[ExperimentRuns], Finding]:
        return lambda runs: Finding(verdict, verdict, 3, run_ids=(1,))  # type: ignore[arg-type]

    parts = [("A", verdict_of("holds")), ("B", verdict_of("fails")), ("C", verdict_of("undecided"))]
    finding = at_least_of(2, [*parts, ("D", verdict_of("not run"))])(runs_of([]))
    assert finding.verdict == "undecided"
    assert finding.statistic == "holds on 1 of 4 (A); fails on 1 (B); claim: at least 2"
    assert finding.reason == "undecided or not run on C, D"
