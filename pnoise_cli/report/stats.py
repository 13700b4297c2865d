"""Robust summary statistics for comparing runs, and the aggregate estimators and tests built on them.

Seeds of an RL benchmark are few and their outcomes heavy-tailed (a cell either solves or it does
not), so comparisons use the median and the 25th/75th percentiles rather than mean and std.
Percentiles use numpy's default linear interpolation between order statistics.

Across tasks, the interquartile mean, the stratified bootstrap and the probability of improvement
follow Agarwal et al. (2021), "Deep Reinforcement Learning at the Edge of the Statistical Precipice"
(NeurIPS), and its reference library rliable. Every function here is hand-written in numpy: scipy
and rliable are test dependencies only, and tests/test_stats.py asserts that each function gives
their numbers on the same data. Why none is called (times from ``python benchmarks/stats_speed.py``,
10 tasks x 50 runs, 2000 resamples, on two shared cores):

- ``iqm``, ``iqm_rows``: ``scipy.stats.trim_mean(x, 0.25)``, which rliable's ``aggregate_iqm``
  calls, gives the same numbers (to rounding), but is 5.6x slower on the bootstrap's
  (resamples, runs) matrix, and importing scipy.stats takes 0.9-1 s, about twice what importing
  the whole ``compare --aggregate`` stack takes now, for a three-line function.
- ``stratified_bootstrap``, ``probability_of_improvement_interval``: rliable's
  ``get_interval_estimates`` (StratifiedBootstrap, StratifiedIndependentBootstrap, percentile
  method) takes a rectangular runs x tasks matrix, but tasks here have different numbers of runs;
  it draws from numpy's global generator (its ``random_state`` is not used for the draws), so a
  fixed seed would mean reseeding global state; and it calls the statistic once per resample:
  20-34x slower for the IQM interval, 100-500x for P(X > Y), 9-17 s for each pair of groups.
- ``probability_of_improvement``: equal to ``rliable.metrics.probability_of_improvement``, which
  needs the same rectangular matrices and would make rliable (with arch, statsmodels and pandas)
  a runtime dependency.
- ``mann_whitney_less``: ``scipy.stats.mannwhitneyu(method="exact")`` assumes no ties, and its
  default falls back to the normal approximation when there are ties; final chain returns are
  mostly 0 or 12, so ties are the rule. On x = [0, 0, 0, 12], y = [12, 12, 12, 0] the p-value
  given the ties is 0.243; scipy's exact method gives 0.171 and its default 0.124. Exact
  permutations with ties (``method=PermutationMethod(n_resamples=inf)``) give 0.243 but enumerate
  every split: 1800-2100x slower at 8 + 8 values, infeasible at 30 + 30. Tie-free, it equals
  scipy's exact method (which is faster there: 0.4 ms against 2.3 ms at 30 + 30); above
  EXACT_MAX_VALUES, scipy's asymptotic one, which is not called either, as scipy's only runtime use
  would then be that rarely reached branch.
- ``holm``: scipy has no Holm correction (``false_discovery_control`` is Benjamini-Hochberg /
  Benjamini-Yekutieli) and statsmodels is not a dependency; tested against the step-down
  procedure itself.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Summary:
    """Median and quartiles of ``n`` values; all statistics are None when ``n`` is 0."""

    n: int
    median: float | None
    q25: float | None
    q75: float | None


def _as_array(values: Iterable[float]) -> np.ndarray:
    return np.asarray(list(values), dtype=float)


def median(values: Iterable[float]) -> float | None:
    """The median of ``values`` (mean of the middle two for an even count); None when empty."""
    data = _as_array(values)
    if data.size == 0:
        return None
    return float(np.median(data))


def iqr(values: Iterable[float]) -> tuple[float | None, float | None]:
    """The 25th and 75th percentiles ``(q25, q75)`` of ``values``, linearly interpolated;
    ``(None, None)`` when empty."""
    data = _as_array(values)
    if data.size == 0:
        return None, None
    q25, q75 = np.percentile(data, [25.0, 75.0])
    return float(q25), float(q75)


def summarize(values: Iterable[float]) -> Summary:
    """Count, median and quartiles of ``values`` in one pass over the data."""
    data = _as_array(values)
    if data.size == 0:
        return Summary(n=0, median=None, q25=None, q75=None)
    q25, mid, q75 = np.percentile(data, [25.0, 50.0, 75.0])
    return Summary(n=int(data.size), median=float(mid), q25=float(q25), q75=float(q75))


# -- aggregate estimators across tasks (Agarwal et al. 2021) ----------------------------------------
#
# R. Agarwal, M. Schwarzer, P. S. Castro, A. Courville, M. G. Bellemare, "Deep Reinforcement
# Learning at the Edge of the Statistical Precipice", NeurIPS 2021. With a handful of seeds per task,
# point estimates are unreliable; the paper recommends the interquartile mean (IQM) of normalized
# scores pooled over all runs of all tasks, with percentile confidence intervals from a *stratified*
# bootstrap (runs resampled within each task, so every resample keeps the task mix), and the
# probability of improvement P(X > Y) as a scale-free pairwise comparison. The definitions below
# follow the paper's reference implementation (the `rliable` library) so numbers are comparable.

#: Bootstrap resamples per interval (rliable's default for interval estimates).
BOOTSTRAP_REPS = 2000
#: Fixed seed of every bootstrap: the same database always gives the same intervals.
BOOTSTRAP_SEED = 0
#: Two-sided coverage of the percentile intervals.
CONFIDENCE = 0.95


@dataclass(frozen=True)
class Interval:
    """A point estimate with a bootstrap percentile confidence interval ``[low, high]``."""

    estimate: float
    low: float
    high: float


def _trim(size: int) -> int:
    # scipy.stats.trim_mean(x, 0.25), which rliable's IQM calls: floor(n / 4) values cut at each end.
    return size // 4


def iqm(values: Iterable[float]) -> float | None:
    """The interquartile mean: the mean of the values left after cutting ``floor(n/4)`` of the
    smallest and as many of the largest (the 25% trimmed mean of Agarwal et al. 2021 / rliable).
    Robust to outlier runs like the median, but uses half the data instead of one or two values.
    None when empty."""
    data = np.sort(_as_array(values))
    if data.size == 0:
        return None
    k = _trim(data.size)
    return float(data[k : data.size - k].mean())


def iqm_rows(matrix: np.ndarray) -> np.ndarray:
    """The IQM of every row of a 2-D array (one bootstrap resample per row), vectorized."""
    data = np.sort(np.asarray(matrix, dtype=float), axis=1)
    k = _trim(data.shape[1])
    return data[:, k : data.shape[1] - k].mean(axis=1)


def _task_arrays(tasks: Sequence[Iterable[float]]) -> list[np.ndarray]:
    arrays = [_as_array(task) for task in tasks]
    return [a for a in arrays if a.size > 0]


def _percentile_interval(estimate: float, samples: np.ndarray, confidence: float) -> Interval:
    tail = 100.0 * (1.0 - confidence) / 2.0
    low, high = np.percentile(samples, [tail, 100.0 - tail])
    return Interval(float(estimate), float(low), float(high))


def stratified_bootstrap(
    tasks: Sequence[Iterable[float]],
    statistic: Callable[[np.ndarray], np.ndarray] = iqm_rows,
    *,
    reps: int = BOOTSTRAP_REPS,
    seed: int = BOOTSTRAP_SEED,
    confidence: float = CONFIDENCE,
) -> Interval | None:
    """A percentile interval for ``statistic`` of the scores pooled over ``tasks`` (one sequence of
    per-run scores per task), from a bootstrap stratified by task (Agarwal et al. 2021, sec. 4):
    each resample draws, for every task, as many runs as it has, with replacement, from that task's
    runs only. ``statistic`` maps a ``(reps, runs)`` array to one value per row (default: IQM).

    The generator is seeded with ``seed`` on every call and the tasks are drawn in the order given,
    so the same input always gives the same interval. Tasks without runs are ignored; None when no
    task has any.
    """
    arrays = _task_arrays(tasks)
    if not arrays:
        return None
    rng = np.random.default_rng(seed)
    pooled = np.concatenate(arrays)
    resampled = np.concatenate([a[rng.integers(0, a.size, size=(reps, a.size))] for a in arrays], axis=1)
    estimate = float(statistic(pooled[None, :])[0])
    return _percentile_interval(estimate, statistic(resampled), confidence)


def _win_matrix(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """W[i, j] = 1 if x_i > y_j, 1/2 if x_i == y_j, else 0: the Mann-Whitney kernel."""
    return (x[:, None] > y[None, :]) + 0.5 * (x[:, None] == y[None, :])


def probability_of_improvement(
    x_tasks: Sequence[Iterable[float]], y_tasks: Sequence[Iterable[float]]
) -> float | None:
    """P(X > Y) of Agarwal et al. 2021 (sec. 4.3): for each task, the probability that a run of X
    scores higher than a run of Y, ties counted 1/2 (the Mann-Whitney U statistic divided by
    ``n * m``), averaged over the tasks where both have runs (paired by position in the two
    sequences). None when there is no such task."""
    per_task = [
        float(_win_matrix(x, y).mean())
        for x, y in zip(map(_as_array, x_tasks), map(_as_array, y_tasks), strict=True)
        if x.size and y.size
    ]
    return float(np.mean(per_task)) if per_task else None


def probability_of_improvement_interval(
    x_tasks: Sequence[Iterable[float]],
    y_tasks: Sequence[Iterable[float]],
    *,
    reps: int = BOOTSTRAP_REPS,
    seed: int = BOOTSTRAP_SEED,
    confidence: float = CONFIDENCE,
) -> Interval | None:
    """P(X > Y) with a percentile interval from a stratified bootstrap that resamples X's and Y's
    runs independently within each task (rliable's StratifiedIndependentBootstrap). Seeded as
    ``stratified_bootstrap``; None when no task has runs of both."""
    pairs = [
        (x, y)
        for x, y in zip(map(_as_array, x_tasks), map(_as_array, y_tasks), strict=True)
        if x.size and y.size
    ]
    if not pairs:
        return None
    rng = np.random.default_rng(seed)
    total = np.zeros(reps)
    for x, y in pairs:
        wins = _win_matrix(x, y)
        # A resample's P(X > Y) is the mean of W over its drawn (i, j) pairs; with cx[i], cy[j] the
        # times run i of X and run j of Y were drawn, that is cx @ W @ cy / (n m): no n x m x reps array.
        cx = _draw_counts(rng, x.size, reps)
        cy = _draw_counts(rng, y.size, reps)
        total += ((cx @ wins) * cy).sum(axis=1) / (x.size * y.size)
    estimate = probability_of_improvement([x for x, _ in pairs], [y for _, y in pairs])
    assert estimate is not None
    return _percentile_interval(estimate, total / len(pairs), confidence)


def _draw_counts(rng: np.random.Generator, size: int, reps: int) -> np.ndarray:
    """How often each of ``size`` items was drawn, per resample of ``size`` draws with replacement."""
    draws = rng.integers(0, size, size=(reps, size))
    # One bincount over (resample, item) pairs flattened to resample * size + item.
    flat = (np.arange(reps)[:, None] * size + draws).ravel()
    return np.bincount(flat, minlength=reps * size).reshape(reps, size).astype(float)


# -- a rank correlation, for "needs more episodes as N grows" ------------------------------------


def spearman(x: Iterable[float], y: Iterable[float]) -> float | None:
    """Spearman's rank correlation of paired values: the Pearson correlation of their midranks
    (``scipy.stats.spearmanr``'s statistic, which tests/test_stats.py checks it against; scipy is
    a test dependency only, see the module docstring). None with fewer than 2 pairs or when
    either side is constant (no ranking to correlate)."""
    xs, ys = _as_array(x), _as_array(y)
    if xs.size != ys.size:
        raise ValueError(f"spearman needs paired values, got {xs.size} and {ys.size}")
    if xs.size < 2:
        return None
    rx, ry = _midranks(xs), _midranks(ys)
    rx, ry = rx - rx.mean(), ry - ry.mean()
    scale = math.sqrt(float((rx**2).sum() * (ry**2).sum()))
    return None if scale == 0 else float((rx * ry).sum() / scale)


def spearman_interval(
    x: Iterable[float],
    y: Iterable[float],
    *,
    reps: int = BOOTSTRAP_REPS,
    seed: int = BOOTSTRAP_SEED,
    confidence: float = CONFIDENCE,
) -> Interval | None:
    """Spearman's correlation with a percentile interval from a bootstrap over the pairs (each
    resample draws as many (x, y) pairs as there are, with replacement); a resample whose x or y
    is constant has no correlation and is left out of the percentiles. Seeded as
    ``stratified_bootstrap``; None when ``spearman`` is."""
    xs, ys = _as_array(x), _as_array(y)
    estimate = spearman(xs, ys)
    if estimate is None:
        return None
    rng = np.random.default_rng(seed)
    draws = rng.integers(0, xs.size, size=(reps, xs.size))
    samples = [spearman(xs[d], ys[d]) for d in draws]
    values = np.array([v for v in samples if v is not None])
    if values.size == 0:
        return Interval(estimate, estimate, estimate)
    return _percentile_interval(estimate, values, confidence)


# -- a one-sided two-sample test for regressions ---------------------------------------------------

#: Above this many values in total, the Mann-Whitney p-value uses the normal approximation.
EXACT_MAX_VALUES = 60


def _midranks(pooled: np.ndarray) -> np.ndarray:
    """1-based ranks of ``pooled`` with ties given the mean of the ranks they span."""
    _, inverse, counts = np.unique(pooled, return_inverse=True, return_counts=True)
    first = np.cumsum(counts) - counts  # 0-based position of each distinct value's first copy
    return (first + (counts + 1) / 2.0)[inverse.reshape(-1)]


def mann_whitney_less(x: Iterable[float], y: Iterable[float]) -> float | None:
    """One-sided Mann-Whitney U test of "X tends to be smaller than Y": the p-value
    P(U <= u_observed) under the null that X and Y have the same distribution, with
    U = #{x_i > y_j} + #{x_i == y_j} / 2.

    Up to EXACT_MAX_VALUES values in total the p-value is exact: the permutation distribution of
    the rank sum of X given the observed ties, counted by dynamic programming over all
    C(n+m, n) splits (so it is valid for the few seeds of a benchmark, where the normal
    approximation is poor). Beyond that: the normal approximation with tie and continuity
    corrections. None when either sample is empty.
    """
    xs, ys = _as_array(x), _as_array(y)
    n, m = xs.size, ys.size
    if n == 0 or m == 0:
        return None
    ranks = _midranks(np.concatenate([xs, ys]))
    rank_sum = float(ranks[:n].sum())  # U = rank_sum - n (n + 1) / 2
    if n + m <= EXACT_MAX_VALUES:
        return _exact_rank_sum_cdf(ranks, n, rank_sum)
    total = n + m
    mean = n * (total + 1) / 2.0
    _, tie_counts = np.unique(ranks, return_counts=True)
    ties = float((tie_counts**3 - tie_counts).sum())
    variance = n * m / 12.0 * ((total + 1) - ties / (total * (total - 1)))
    if variance <= 0:
        return 1.0  # every value equal: no evidence either way
    z = (rank_sum - mean + 0.5) / np.sqrt(variance)
    return float(0.5 * math.erfc(-z / math.sqrt(2.0)))


def _exact_rank_sum_cdf(ranks: np.ndarray, n: int, observed: float) -> float:
    """P(sum of n ranks drawn without replacement from ``ranks`` <= observed), every n-subset
    equally likely. Midranks are multiples of 1/2, so doubled they are integers to count over."""
    doubled = np.rint(2 * ranks).astype(int)
    limit = round(2 * observed)
    # ways[k, s]: number of k-subsets of the items seen so far whose doubled rank sum is s <= limit.
    ways = np.zeros((n + 1, limit + 1))
    ways[0, 0] = 1.0
    for r in doubled:
        if r <= limit:
            shifted = np.zeros_like(ways)
            shifted[1:, r:] = ways[:-1, : limit + 1 - r]
            ways += shifted
    return float(min(1.0, ways[n].sum() / math.comb(ranks.size, n)))


def holm(pvalues: Sequence[float]) -> list[float]:
    """Holm-Bonferroni adjusted p-values (family-wise error control over several cells), in the
    order given."""
    order = sorted(range(len(pvalues)), key=lambda i: pvalues[i])
    adjusted = [0.0] * len(pvalues)
    running = 0.0
    for rank, i in enumerate(order):
        running = max(running, min(1.0, (len(pvalues) - rank) * pvalues[i]))
        adjusted[i] = running
    return adjusted
