"""The thesis' claims as predicates over stored runs, each with its statistic and a computed verdict.

A claim is the thesis' sentence (``text``, condensed in shared/CLAIMS.md), where it stands
(``where``) and a check: a function of an experiment's runs at one scale (``ExperimentRuns``) to
a ``Finding``. A finding has the verdict, the statistic in words with its value, the number of
runs it read (and their ids), the confidence interval where the statistic has one, and, when the
verdict is undecided or the claim was not run, why. ``reading`` says how a claim's vague words
("almost all", "learns", "slightly") are read as numbers: that choice is ours, not the thesis'.

The verdicts, from the checks below:
- ``holds`` / ``fails``: the statistic is on one side of the claim's threshold (or its 95 % CI
  lies on one side), with every run of the grid there; a share of runs (solved k/n) and "no run
  got a reward" are decided earlier when the runs not there cannot change them (a share is
  bounded by counting them as both outcomes);
- ``undecided``: some of the grid's runs not there (the statistic over the runs there is shown),
  fewer than MIN_RUNS on a side, or a CI that spans the threshold;
- ``not run``: no run of the claim's cells at this scale.

Probability of improvement (``claim_comparisons.improves``) is Agarwal et al. (2021)'s P(X > Y)
averaged over the claim's tasks, with its stratified bootstrap interval (``report.stats``); it
holds when the CI's lower bound is above 0.5, fails when its upper bound is at most 0.5. With
three seeds a side the bootstrap is coarse: when every run of X beats every run of Y, every
resample says so too and the CI is [1, 1]. That is what three seeds can show, and the page says
n next to it."""

from __future__ import annotations

import statistics
from collections import defaultdict
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any, Literal

from sqlalchemy import func, select

from pnoise_cli.report.stats import (
    Interval,
    median,
    spearman_interval,
)
from storage.models import Episode

if TYPE_CHECKING:
    from pnoise_cli.experiments.runs import ExperimentRuns, Outcome

Verdict = Literal["holds", "fails", "undecided", "not run"]
VERDICTS: tuple[Verdict, ...] = ("holds", "fails", "undecided", "not run")
#: Fewer runs than this on a side of a comparison: undecided, whatever the statistic says.
MIN_RUNS = 3

Pair = tuple[str, str]  # (agent, explorer)
KwargsPredicate = Callable[[Mapping[str, Any]], bool]


@dataclass(frozen=True)
class Finding:
    """A claim's check at one scale (see the module docstring)."""

    verdict: Verdict
    statistic: str
    n: int = 0
    interval: Interval | None = None
    run_ids: tuple[int, ...] = ()
    reason: str = ""


Check = Callable[["ExperimentRuns"], Finding]


@dataclass(frozen=True)
class Claim:
    """One claim of the thesis (see the module docstring)."""

    id: str
    text: str
    where: str
    check: Check
    reading: str = ""


def label(pair: Pair) -> str:
    agent, explorer = pair
    return f"{agent} {explorer}"


@dataclass(frozen=True)
class Scope:
    """Which runs of an experiment a check reads: one pair, one env id (None: every env of the
    experiment) and a predicate on the env kwargs (the chain's "N > 20"), named in words."""

    pair: Pair
    env_id: str | None = None
    where: KwargsPredicate | None = None
    words: str = ""

    def runs(self, runs: ExperimentRuns) -> list[Outcome]:
        return runs.select(self.pair, self.env_id, self.where)

    def expected(self, runs: ExperimentRuns) -> int:
        return runs.expected(self.pair, self.env_id, self.where)

    def describe(self) -> str:
        place = f" on {self.env_id}" if self.env_id else ""
        return f"{label(self.pair)}{place}{(' ' + self.words) if self.words else ''}"


def ids_of(outcomes: Sequence[Outcome]) -> tuple[int, ...]:
    return tuple(sorted(o.run_id for o in outcomes))


def not_run_finding(scope_words: str) -> Finding:
    return Finding(
        "not run", f"no finished run of {scope_words} at this scale", reason="not run at this scale"
    )


# -- shares of runs -------------------------------------------------------------------------------


def share(
    scope: Scope,
    outcome: Callable[[Outcome], bool],
    what: str,
    at_least: float | None = None,
    at_most: float | None = None,
    detail: Callable[[list[Outcome]], str] | None = None,
) -> Check:
    """The share of the scope's runs with ``outcome`` (k/n), held against ``at_least`` and/or
    ``at_most``. Runs of the grid not yet there are counted both ways: the verdict is holds or
    fails only when it is the same whatever they turn out to be."""

    def check(runs: ExperimentRuns) -> Finding:
        outcomes = scope.runs(runs)
        if not outcomes:
            return not_run_finding(scope.describe())
        k, n = sum(map(outcome, outcomes)), len(outcomes)
        missing = max(0, scope.expected(runs) - n)
        worst, best = k / (n + missing), (k + missing) / (n + missing)

        def passes(value: float) -> bool:
            return (at_least is None or value >= at_least) and (at_most is None or value <= at_most)

        # The share lies between worst and best; the predicate is an interval of shares.
        verdict: Verdict
        if passes(worst) and passes(best):
            verdict = "holds"
        elif not _can_pass(worst, best, at_least, at_most):
            verdict = "fails"
        else:
            verdict = "undecided"
        statistic = f"{what} {k}/{n} runs of {scope.describe()}"
        if detail is not None:
            statistic += f" ({detail(outcomes)})"
        reason = f"{missing} of the grid's runs not there" if verdict == "undecided" else ""
        return Finding(verdict, statistic, n, run_ids=ids_of(outcomes), reason=reason)

    return check


def _can_pass(worst: float, best: float, at_least: float | None, at_most: float | None) -> bool:
    """Whether some share in [worst, best] passes both bounds."""
    low = worst if at_least is None else max(worst, at_least)
    high = best if at_most is None else min(best, at_most)
    return low <= high


def solved(o: Outcome) -> bool:
    return o.solved


def median_solved_in(cell: list[Outcome]) -> bool:
    """The cell's median episodes to solve over its seeds, an unsolved run at its cap, is below
    the cap: the cell has a point in a plot of medians over seeds (thesis Fig. 5.2 plots the
    median of 3 seeds, so a length where 1 of 3 solves has none). Without a cap (a step budget):
    more than half of its runs solved."""
    caps = {o.cap for o in cell}
    values = [o.episodes_or_cap for o in cell]
    if len(caps) != 1 or None in caps or None in values:
        return 2 * sum(o.solved for o in cell) > len(cell)
    (cap,) = caps
    assert cap is not None
    return statistics.median(v for v in values if v is not None) < cap


def solves(scope: Scope, at_least: float | None = None, at_most: float | None = None) -> Check:
    """The share of the scope's runs that solved, with how many were solved from the start (the
    first evaluation window already optimal: solved, but not by exploring)."""

    def detail(outcomes: list[Outcome]) -> str:
        from_start = sum(o.solved and o.from_start for o in outcomes)
        # Only cells with all their runs there count: a cell with one of its three seeds finished
        # would otherwise read as "every seed solved" on that one.
        cells: dict[str, list[Outcome]] = defaultdict(list)
        for o in outcomes:
            cells[o.env_key].append(o)
        full = max((len(cell) for cell in cells.values()), default=0)
        complete = [cell for cell in cells.values() if len(cell) == full]
        all_solved = sum(all(o.solved for o in cell) for cell in complete)
        median_solved = sum(median_solved_in(cell) for cell in complete)
        text = (
            f"{from_start} solved from the start; every seed solved in {all_solved}/{len(complete)} cells;"
            f" the median over seeds solved in {median_solved}/{len(complete)} cells"
        )
        partial = len(cells) - len(complete)
        if partial:
            text += f" of {full} runs ({partial} cells with fewer runs there not counted)"
        return text

    return share(scope, solved, "solved", at_least, at_most, detail)


# -- trends and comparisons -----------------------------------------------------------------------


def grows(scope: Scope, key: str, value: Callable[[Outcome], float | None], what: str) -> Check:
    """``value`` grows with env kwarg ``key``: Spearman's rank correlation over the scope's runs
    with its bootstrap 95 % CI; holds when the CI's lower bound is above 0, fails when its upper
    bound is at most 0."""

    def check(runs: ExperimentRuns) -> Finding:
        outcomes = [o for o in scope.runs(runs) if value(o) is not None and key in o.env_kwargs]
        if not outcomes:
            return not_run_finding(scope.describe())
        xs = [float(o.env_kwargs[key]) for o in outcomes]
        ys = [float(v) for o in outcomes if (v := value(o)) is not None]
        interval = spearman_interval(xs, ys)
        statistic = f"Spearman correlation of {what} with {key}, {scope.describe()}"
        if interval is None or len(outcomes) < MIN_RUNS:
            return Finding(
                "undecided",
                statistic,
                len(outcomes),
                run_ids=ids_of(outcomes),
                reason="too few runs, or no spread",
            )
        verdict: Verdict = "holds" if interval.low > 0 else "fails" if interval.high <= 0 else "undecided"
        reason = "the 95 % CI spans 0" if verdict == "undecided" else ""
        missing = missing_runs(runs, scope)
        if missing and verdict != "undecided":
            verdict, reason = "undecided", incomplete_reason(missing)
        return Finding(verdict, statistic, len(outcomes), interval, ids_of(outcomes), reason)

    return check


def final(o: Outcome) -> float | None:
    """The run's final return as the experiment reads it (evaluation, or training with noise)."""
    return o.final


def final_success(o: Outcome) -> float | None:
    return o.final_success


def mean_success(o: Outcome) -> float | None:
    """The share of successful evaluation episodes over all of the run's evaluation blocks: the
    area under its success curve, which a faster learner has larger at equal final success."""
    return None if not o.eval_total else (o.eval_successes or 0) / o.eval_total


def fewer_episodes(o: Outcome) -> float | None:
    """Minus the episodes to solve (an unsolved run at its cap), so that higher is better."""
    episodes = o.episodes_or_cap
    return None if episodes is None else -episodes


def missing_runs(runs: ExperimentRuns, *scopes: Scope) -> int:
    """Runs of the grid in ``scopes`` that are not there (not run, not finished, other scales)."""
    return sum(max(0, scope.expected(runs) - len(scope.runs(runs))) for scope in scopes)


def incomplete_reason(missing: int) -> str:
    return f"{missing} of the grid's runs not there (the statistic is over the runs there)"


# -- learning at all ------------------------------------------------------------------------------


def median_above(
    scope: Scope,
    value: Callable[[Outcome], float | None],
    what: str,
    threshold: float,
    above: bool = True,
    min_runs: int = MIN_RUNS,
) -> Check:
    """The median of ``value`` over the scope's runs is above ``threshold`` (``above``) or at most
    it (not ``above``). Undecided with fewer than ``min_runs`` runs, or with fewer than half the
    grid's runs there."""

    def check(runs: ExperimentRuns) -> Finding:
        outcomes = [o for o in scope.runs(runs) if value(o) is not None]
        if not outcomes:
            return not_run_finding(scope.describe())
        values = [float(v) for o in outcomes if (v := value(o)) is not None]
        middle = median(values)
        assert middle is not None
        side = ">" if above else "<="
        statistic = f"median {what} of {scope.describe()} = {middle:.4g} (claim: {side} {threshold:g})"
        if len(outcomes) < min_runs:
            return Finding(
                "undecided",
                statistic,
                len(outcomes),
                run_ids=ids_of(outcomes),
                reason=f"fewer than {min_runs} runs",
            )
        missing = missing_runs(runs, scope)
        if missing:
            return Finding(
                "undecided",
                statistic,
                len(outcomes),
                run_ids=ids_of(outcomes),
                reason=incomplete_reason(missing),
            )
        ok = middle > threshold if above else middle <= threshold
        return Finding("holds" if ok else "fails", statistic, len(outcomes), run_ids=ids_of(outcomes))

    return check


def rewarded_train_episodes(runs: ExperimentRuns, run_ids: Sequence[int], success: bool) -> dict[int, int]:
    """Per run, its training episodes that got a reward: return > 0 (the sparse tasks, whose
    rewards are 0 until the goal), or success (Fetch, whose reward is -1 until the goal)."""
    rewarded = Episode.solved.is_(True) if success else Episode.return_ > 0
    rows = runs.session.execute(
        select(Episode.run_id, func.count(Episode.id))
        .where(Episode.run_id.in_(list(run_ids)), Episode.phase == "train", rewarded)
        .group_by(Episode.run_id)
    )
    counts = {run_id: 0 for run_id in run_ids}
    counts.update({run_id: int(count) for run_id, count in rows})
    return counts


def never_rewarded(scope: Scope, success: bool = False) -> Check:
    """No training episode of the scope's runs got a reward (see ``rewarded_train_episodes``)."""

    def check(runs: ExperimentRuns) -> Finding:
        outcomes = scope.runs(runs)
        if not outcomes:
            return not_run_finding(scope.describe())
        counts = rewarded_train_episodes(runs, [o.run_id for o in outcomes], success)
        episodes = sum(counts.values())
        with_reward = sum(1 for count in counts.values() if count)
        statistic = (
            f"runs of {scope.describe()} with a rewarded training episode: {with_reward}/{len(outcomes)}"
        )
        statistic += f" ({episodes} episodes)"
        missing = max(0, scope.expected(runs) - len(outcomes))
        verdict: Verdict = "fails" if with_reward else "undecided" if missing else "holds"
        reason = f"{missing} of the grid's runs not there" if verdict == "undecided" else ""
        return Finding(verdict, statistic, len(outcomes), run_ids=ids_of(outcomes), reason=reason)

    return check


# -- combining parts ------------------------------------------------------------------------------


def combine(findings: Sequence[Finding]) -> Finding:
    """All parts of a claim: fails if one fails, holds if all hold, not run if none ran,
    undecided otherwise (a part undecided or not run)."""
    verdicts = {f.verdict for f in findings}
    verdict: Verdict
    if "fails" in verdicts:
        verdict = "fails"
    elif verdicts == {"holds"}:
        verdict = "holds"
    elif verdicts == {"not run"}:
        verdict = "not run"
    else:
        verdict = "undecided"
    ids = tuple(sorted({i for f in findings for i in f.run_ids}))
    if verdict == "not run":
        words = list(dict.fromkeys(f.statistic for f in findings))
        return Finding(
            "not run", words[0] if len(words) == 1 else "no finished run of its cells at this scale"
        )
    parts = "; ".join(_part_words(f) for f in findings)
    if len(findings) == 1:
        only = findings[0]
        return Finding(verdict, parts, len(ids), only.interval, ids, only.reason)
    reasons = [f"{f.statistic}: {f.reason}" for f in findings if f.reason and f.verdict != "holds"]
    reason = "; ".join(dict.fromkeys(reasons)) if verdict == "undecided" else ""
    return Finding(verdict, parts, len(ids), None, ids, reason)


def _part_words(finding: Finding) -> str:
    text = finding.statistic
    if finding.interval is not None:
        i = finding.interval
        text += f" = {i.estimate:.2f} [{i.low:.2f}, {i.high:.2f}]"
    return f"{text} ({finding.verdict})" if finding.verdict != "holds" else text


def all_of(*checks: Check) -> Check:
    """Every part holds (see ``combine``)."""

    def check(runs: ExperimentRuns) -> Finding:
        return combine([part(runs) for part in checks])

    return check


def at_least_of(k: int, parts: Sequence[tuple[str, Check]]) -> Check:
    """At least ``k`` of the named parts hold ("on most tasks"): holds once k hold, fails once
    fewer than k can (holding and undecided parts counted), undecided otherwise."""

    def check(runs: ExperimentRuns) -> Finding:
        findings = [(name, part(runs)) for name, part in parts]
        holding = [name for name, f in findings if f.verdict == "holds"]
        open_ = [name for name, f in findings if f.verdict in ("undecided", "not run")]
        if all(f.verdict == "not run" for _, f in findings):
            return not_run_finding("any of its tasks")
        verdict: Verdict = (
            "holds" if len(holding) >= k else "fails" if len(holding) + len(open_) < k else "undecided"
        )
        ids = tuple(sorted({i for _, f in findings for i in f.run_ids}))
        failing = [name for name, f in findings if f.verdict == "fails"]
        named = ", ".join(holding) or "none"
        statistic = f"holds on {len(holding)} of {len(findings)} ({named})"
        if failing:  # named too: a task is never left out of the reading unsaid
            statistic += f"; fails on {len(failing)} ({', '.join(failing)})"
        statistic += f"; claim: at least {k}"
        reason = f"undecided or not run on {', '.join(open_)}" if verdict == "undecided" else ""
        return Finding(verdict, statistic, len(ids), run_ids=ids, reason=reason)

    return check


def with_reason(check: Check, reason: str) -> Check:
    """``check``, with ``reason`` given when it is not run (e.g. "needs a GPU")."""

    def wrapped(runs: ExperimentRuns) -> Finding:
        finding = check(runs)
        return replace(finding, reason=reason) if finding.verdict == "not run" else finding

    return wrapped
