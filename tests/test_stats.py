"""The aggregate estimators of pnoise_cli.report.stats against cases computed by hand (Agarwal et al. 2021:
IQM, stratified bootstrap, probability of improvement) and the exact Mann-Whitney test against a
brute-force enumeration of every permutation; and each hand-written function against the library
that does the same job (scipy, rliable) on the same data: the module's docstring says why it does not
call them."""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterator

import numpy as np
import pytest
import scipy.stats
from rliable import library as rly
from rliable import metrics

from pnoise_cli.report.stats import (
    EXACT_MAX_VALUES,
    Interval,
    _exact_rank_sum_cdf,
    _midranks,
    holm,
    iqm,
    iqm_rows,
    mann_whitney_less,
    probability_of_improvement,
    probability_of_improvement_interval,
    spearman,
    spearman_interval,
    stratified_bootstrap,
)

# -- IQM ------------------------------------------------------------------------------------------


def test_iqm_known_arrays() -> None:
    assert iqm(range(1, 9)) == 4.5  # cut 2 at each end: mean(3, 4, 5, 6)
    assert iqm([100, 0, 3, 1, 2]) == 2.0  # n = 5 cuts floor(5/4) = 1 at each end: mean(1, 2, 3)
    assert iqm([1, 2, 3, 4]) == 2.5  # mean(2, 3)
    assert iqm([1, 2, 30]) == 11.0  # n = 3 cuts nothing (scipy.stats.trim_mean(x, 0.25) does the same)
    assert iqm([7]) == 7.0
    assert iqm([]) is None


def test_iqm_rows_matches_iqm() -> None:
    rng = np.random.default_rng(3)
    matrix = rng.normal(size=(5, 11))
    assert iqm_rows(matrix) == pytest.approx([iqm(row) for row in matrix])


def test_iqm_equals_scipy_trim_mean_and_rliable() -> None:
    # scipy.stats.trim_mean(x, 0.25) cuts int(0.25 n) = floor(n / 4) values at each end, as iqm does;
    # rliable's aggregate_iqm is trim_mean over the whole (runs, tasks) matrix. The sums run in another
    # order (trim_mean partitions, iqm sorts), so equal to rounding.
    rng = np.random.default_rng(8)
    for n in range(1, 41):
        x = np.round(rng.normal(size=n), 1)  # with ties
        assert iqm(x) == pytest.approx(scipy.stats.trim_mean(x, 0.25), rel=1e-12, abs=1e-12)
    matrix = rng.normal(size=(300, 23))
    assert iqm_rows(matrix) == pytest.approx(
        scipy.stats.trim_mean(matrix, 0.25, axis=1), rel=1e-12, abs=1e-12
    )
    scores = rng.random((7, 5))  # rliable's layout: runs x tasks
    assert iqm(scores.ravel()) == pytest.approx(metrics.aggregate_iqm(scores), rel=1e-12)


# -- stratified bootstrap ---------------------------------------------------------------------------


def test_bootstrap_is_reproducible() -> None:
    rng = np.random.default_rng(5)
    tasks = [rng.normal(size=n).tolist() for n in (4, 2, 3)]
    first = stratified_bootstrap(tasks)
    assert first == stratified_bootstrap(tasks)  # fixed default seed
    assert first == stratified_bootstrap([np.array(t) for t in tasks])
    assert first != stratified_bootstrap(tasks, seed=1)
    assert first is not None and first.low <= first.estimate <= first.high
    assert first.estimate == iqm(itertools.chain(*tasks))


def test_bootstrap_is_stratified_by_task() -> None:
    # Every resample draws 5 runs from the all-0 task and 3 from the all-1 task, so the pooled mean
    # is 3/8 in each; a bootstrap over the pooled runs would vary.
    interval = stratified_bootstrap([[0.0] * 5, [1.0] * 3], lambda m: m.mean(axis=1))
    assert interval == Interval(0.375, 0.375, 0.375)


def test_bootstrap_percentiles_by_hand() -> None:
    # One task [0, 1]: a resample's mean is 0, 1/2 or 1 with probabilities 1/4, 1/2, 1/4, so the
    # 2.5th and 97.5th percentiles of many resamples are 0 and 1.
    interval = stratified_bootstrap([[0.0, 1.0]], lambda m: m.mean(axis=1), reps=4000)
    assert interval == Interval(0.5, 0.0, 1.0)


def test_bootstrap_ignores_empty_tasks() -> None:
    assert stratified_bootstrap([[], []]) is None
    assert stratified_bootstrap([[1.0, 2.0], []]) == stratified_bootstrap([[1.0, 2.0]])


def test_bootstrap_coverage() -> None:
    # 3 tasks x 8 runs from N(0, 1): the population IQM is 0 (symmetry), and a 95% interval should
    # contain it in about 95% of repeated experiments (percentile intervals undercover a little at n = 24).
    rng = np.random.default_rng(12345)
    trials = 300
    hits = 0
    for trial in range(trials):
        tasks = [rng.normal(size=8) for _ in range(3)]
        interval = stratified_bootstrap(tasks, reps=1000, seed=trial)
        assert interval is not None
        hits += interval.low <= 0.0 <= interval.high
    assert 0.88 <= hits / trials <= 0.99


@pytest.fixture
def global_numpy_seed() -> Iterator[None]:
    """rliable's bootstraps draw from numpy's global generator (np.random.choice in update_indices),
    not from their ``random_state``: seed it for the test, and restore it after."""
    state = np.random.get_state()
    np.random.seed(0)
    yield
    np.random.set_state(state)


def test_bootstrap_matches_rliable(global_numpy_seed: None) -> None:
    # The same algorithm as rliable's StratifiedBootstrap with percentile intervals, from other random
    # draws, so the endpoints differ by Monte Carlo error only. The 2.5th percentile of B resamples has
    # a standard error of sqrt(0.025 * 0.975 / B) / density, about 0.027 sd * sqrt(10^4 / B) for a
    # normal bootstrap distribution, whose 95% interval is 3.92 sd wide: 1% of the width for rliable's
    # 5000 resamples (a second, as it calls the statistic once per resample), 0.2% for our 10^5.
    # 5% of the width is about 5 standard errors of the difference.
    rng = np.random.default_rng(2)
    scores = rng.normal(size=(8, 3))  # runs x tasks
    ours = stratified_bootstrap(list(scores.T), reps=100_000)
    iqm_of = lambda s: np.array([metrics.aggregate_iqm(s)])  # noqa: E731
    estimates, intervals = rly.get_interval_estimates({"x": scores}, iqm_of, reps=5000)
    assert ours is not None
    assert ours.estimate == pytest.approx(estimates["x"][0], rel=1e-12)
    width = ours.high - ours.low
    assert ours.low == pytest.approx(intervals["x"][0, 0], abs=0.05 * width)
    assert ours.high == pytest.approx(intervals["x"][1, 0], abs=0.05 * width)


# -- probability of improvement ---------------------------------------------------------------------


def test_probability_of_improvement_by_hand() -> None:
    # Task 1: x = [1, 2, 3] vs y = [2, 2]: wins (1 vs 2) 0 0, (2 vs 2) 1/2 1/2, (3 vs 2) 1 1 -> 3/6.
    # Task 2: x = [5] vs y = [1, 2, 7]: 1 + 1 + 0 -> 2/3. Task 3 has no y runs and is skipped.
    x = [[1, 2, 3], [5], [4]]
    y = [[2, 2], [1, 2, 7], []]
    assert probability_of_improvement(x, y) == pytest.approx((1 / 2 + 2 / 3) / 2)
    assert probability_of_improvement(y[:2], x[:2]) == pytest.approx(1 - (1 / 2 + 2 / 3) / 2)
    assert probability_of_improvement([[1.0]], [[1.0]]) == 0.5  # a tie counts 1/2
    assert probability_of_improvement([[]], [[1.0]]) is None


def test_probability_of_improvement_interval() -> None:
    x = [[1, 2, 3, 4], [5, 6, 7]]
    y = [[2, 2, 3], [1, 2, 7, 8]]
    interval = probability_of_improvement_interval(x, y, reps=300, seed=7)
    assert interval is not None
    assert interval.estimate == probability_of_improvement(x, y)
    assert 0.0 <= interval.low <= interval.estimate <= interval.high <= 1.0
    assert interval == probability_of_improvement_interval(x, y, reps=300, seed=7)

    # The count trick equals resampling the runs and averaging the win matrix over drawn pairs.
    rng = np.random.default_rng(7)
    brute = np.zeros(300)
    for xs, ys in zip(x, y, strict=True):
        xa, ya = np.asarray(xs, float), np.asarray(ys, float)
        ix = rng.integers(0, xa.size, size=(300, xa.size))
        iy = rng.integers(0, ya.size, size=(300, ya.size))
        for r in range(300):
            a, b = xa[ix[r]], ya[iy[r]]
            brute[r] += ((a[:, None] > b[None, :]) + 0.5 * (a[:, None] == b[None, :])).mean()
    brute /= len(x)
    assert interval.low == pytest.approx(np.percentile(brute, 2.5))
    assert interval.high == pytest.approx(np.percentile(brute, 97.5))


def test_probability_of_improvement_separated() -> None:
    interval = probability_of_improvement_interval([[5, 6, 7]], [[1, 2, 3]])
    assert interval == Interval(1.0, 1.0, 1.0)


def test_probability_of_improvement_equals_rliable() -> None:
    # rliable takes (runs, tasks) matrices and computes each task's P(X > Y) as scipy's Mann-Whitney U
    # over n m (0.5 where the two columns are equal): the same numbers, exactly.
    rng = np.random.default_rng(4)
    for _ in range(60):
        tasks = int(rng.integers(1, 5))
        x = np.round(rng.normal(size=(int(rng.integers(1, 9)), tasks)))  # rounded: ties
        y = np.round(rng.normal(0.3, size=(int(rng.integers(1, 9)), tasks)))
        if rng.random() < 0.2:
            y = x.copy()
        assert probability_of_improvement(list(x.T), list(y.T)) == metrics.probability_of_improvement(x, y)
    # Tasks with different numbers of runs, which rliable's matrices cannot hold: its per-task values,
    # one column at a time, averaged.
    x_tasks = [rng.normal(size=n) for n in (3, 5, 2)]
    y_tasks = [rng.normal(size=n) for n in (4, 1, 6)]
    per_task = [
        metrics.probability_of_improvement(a[:, None], b[:, None])
        for a, b in zip(x_tasks, y_tasks, strict=True)
    ]
    assert probability_of_improvement(x_tasks, y_tasks) == np.mean(per_task)


def test_probability_of_improvement_interval_matches_rliable(global_numpy_seed: None) -> None:
    # rliable's StratifiedIndependentBootstrap (X and Y resampled independently within each task) with
    # percentile intervals; other random draws. rliable calls scipy once per task and resample (about
    # 0.7 ms), so it gets 2000 resamples: a standard error of 1.5% of the width (see
    # test_bootstrap_matches_rliable); P(X > Y) moves in steps of 1/200 here, 1.4% of the width.
    # 6% of the width is 4 such errors.
    rng = np.random.default_rng(2)
    x, y = rng.normal(size=(10, 2)), rng.normal(0.3, size=(10, 2))
    ours = probability_of_improvement_interval(list(x.T), list(y.T), reps=100_000)
    estimates, intervals = rly.get_interval_estimates(
        {"xy": [x, y]}, metrics.probability_of_improvement, reps=2000
    )
    assert ours is not None
    assert ours.estimate == estimates["xy"]
    width = ours.high - ours.low
    assert ours.low == pytest.approx(intervals["xy"][0, 0], abs=0.06 * width)
    assert ours.high == pytest.approx(intervals["xy"][1, 0], abs=0.06 * width)


# -- Mann-Whitney --------------------------------------------------------------------------------


def _brute_force_p(x: list[float], y: list[float]) -> float:
    """P(rank sum of X <= observed) over every split of the pooled values into |X| and |Y|."""
    pooled = np.array(x + y, dtype=float)
    ranks = _midranks(pooled)
    observed = ranks[: len(x)].sum()
    sums = [ranks[list(c)].sum() for c in itertools.combinations(range(pooled.size), len(x))]
    return sum(s <= observed + 1e-9 for s in sums) / len(sums)


def test_midranks() -> None:
    assert _midranks(np.array([3.0, 1.0, 1.0, 2.0, 1.0])).tolist() == [5, 2, 2, 4, 2]


def test_midranks_equal_scipy_rankdata() -> None:
    rng = np.random.default_rng(3)
    for size in (1, 2, 7, 50):
        values = rng.integers(0, 5, size).astype(float)
        assert _midranks(values).tolist() == scipy.stats.rankdata(values).tolist()


# -- Spearman -------------------------------------------------------------------------------------


def test_spearman_equals_scipy_with_and_without_ties() -> None:
    rng = np.random.default_rng(5)
    for ties in (False, True):
        x = rng.integers(0, 6, 40).astype(float) if ties else rng.random(40)
        y = x + (rng.integers(0, 4, 40) if ties else rng.random(40))
        assert spearman(x, y) == pytest.approx(scipy.stats.spearmanr(x, y).statistic, abs=1e-12)


def test_spearman_undefined_cases() -> None:
    assert spearman([1.0], [2.0]) is None
    assert spearman([1.0, 1.0, 1.0], [1.0, 2.0, 3.0]) is None  # x constant: no ranking
    with pytest.raises(ValueError, match="paired"):
        spearman([1.0, 2.0], [1.0])


def test_spearman_interval_is_reproducible_and_covers_the_estimate() -> None:
    rng = np.random.default_rng(7)
    x = rng.random(60)
    y = x + rng.normal(0, 0.5, 60)
    first, second = spearman_interval(x, y), spearman_interval(x, y)
    assert first == second and first is not None
    assert first.low <= first.estimate <= first.high
    # A clear monotone trend: the interval is above 0; none at all: it spans 0.
    trend = spearman_interval(np.arange(30.0), np.arange(30.0) + rng.normal(0, 3, 30))
    assert trend is not None and trend.low > 0
    noise = spearman_interval(rng.random(30), rng.random(30))
    assert noise is not None and noise.low < 0 < noise.high


def test_mann_whitney_by_hand() -> None:
    assert mann_whitney_less([1, 2, 3], [4, 5, 6]) == pytest.approx(1 / 20)  # the one most extreme split
    assert mann_whitney_less([4, 5, 6], [1, 2, 3]) == 1.0
    assert mann_whitney_less([1, 2], [3]) == pytest.approx(1 / 3)
    # Ties: pooled midranks [2, 2, 2, 4], X's sum 4; of the 6 pairs, 3 sum to 4 and 3 to 6.
    assert mann_whitney_less([1, 1], [1, 2]) == pytest.approx(0.5)
    assert mann_whitney_less([1, 1], [1, 1]) == 1.0
    assert mann_whitney_less([], [1]) is None


def test_mann_whitney_matches_brute_force() -> None:
    rng = np.random.default_rng(0)
    for _ in range(40):
        n, m = rng.integers(1, 7, size=2)
        # Rounded values give ties, which the exact test must handle.
        x = np.round(rng.normal(0.0, 1.0, size=n), 1).tolist()
        y = np.round(rng.normal(0.7, 1.0, size=m), 1).tolist()
        assert mann_whitney_less(x, y) == pytest.approx(_brute_force_p(x, y))


def test_mann_whitney_normal_approximation_is_close() -> None:
    rng = np.random.default_rng(1)
    x = rng.normal(0.0, 1.0, size=35)
    y = rng.normal(0.8, 1.0, size=35)
    assert x.size + y.size > EXACT_MAX_VALUES
    approx = mann_whitney_less(x, y)
    ranks = _midranks(np.concatenate([x, y]))
    exact = _exact_rank_sum_cdf(ranks, x.size, float(ranks[: x.size].sum()))
    assert approx is not None
    assert approx == pytest.approx(exact, abs=0.005)
    assert approx < 0.05


def test_mann_whitney_equals_scipy_exact_without_ties() -> None:
    rng = np.random.default_rng(6)
    for _ in range(60):
        n, m = (int(k) for k in rng.integers(1, 31, size=2))
        x, y = rng.normal(size=n), rng.normal(0.5, size=m)
        expected = scipy.stats.mannwhitneyu(x, y, alternative="less", method="exact").pvalue
        assert mann_whitney_less(x, y) == pytest.approx(expected, rel=1e-12, abs=1e-15)


def test_mann_whitney_equals_scipy_permutations_with_ties() -> None:
    # scipy's exact permutation test (every split of the pooled values enumerated) keeps the ties.
    every_split = scipy.stats.PermutationMethod(n_resamples=np.inf)
    rng = np.random.default_rng(7)
    for _ in range(30):
        n, m = (int(k) for k in rng.integers(2, 7, size=2))  # permutation_test needs 2 values a side
        x, y = np.round(rng.normal(size=n)), np.round(rng.normal(0.5, size=m))
        expected = scipy.stats.mannwhitneyu(x, y, alternative="less", method=every_split).pvalue
        assert mann_whitney_less(x, y) == pytest.approx(expected, rel=1e-12)


def test_scipy_exact_ignores_ties() -> None:
    # Why the exact p-value is hand-written: chain returns are mostly 0 or 12, and scipy's "exact"
    # method counts splits as if there were no ties (its default falls back to the normal approximation).
    x, y = [0.0, 0.0, 0.0, 12.0], [12.0, 12.0, 12.0, 0.0]
    assert mann_whitney_less(x, y) == pytest.approx(17 / 70)  # 0.243, as scipy's permutation test above
    assert scipy.stats.mannwhitneyu(x, y, alternative="less", method="exact").pvalue == pytest.approx(12 / 70)
    assert scipy.stats.mannwhitneyu(x, y, alternative="less").pvalue == pytest.approx(0.1235, abs=1e-4)


def test_mann_whitney_normal_approximation_equals_scipy() -> None:
    # Above EXACT_MAX_VALUES: scipy's asymptotic method, with the same tie and continuity corrections.
    rng = np.random.default_rng(9)
    for _ in range(20):
        n, m = (int(k) for k in rng.integers(31, 60, size=2))
        x, y = np.round(rng.normal(size=n), 1), np.round(rng.normal(0.3, size=m), 1)
        assert n + m > EXACT_MAX_VALUES
        expected = scipy.stats.mannwhitneyu(x, y, alternative="less", method="asymptotic").pvalue
        assert mann_whitney_less(x, y) == pytest.approx(expected, rel=1e-12)


def test_holm() -> None:
    assert holm([0.01, 0.04, 0.03]) == pytest.approx([0.03, 0.06, 0.06])
    assert holm([0.5]) == [0.5]
    assert holm([]) == []
    assert all(math.isclose(a, 1.0) for a in holm([0.6, 0.9]))


def _holm_rejects(pvalues: list[float], alpha: float) -> set[int]:
    """Holm's step-down procedure itself: with p_(1) <= ... <= p_(m), reject H_(1), H_(2), ... while
    p_(k) <= alpha / (m - k + 1), and stop at the first that is not."""
    rejected: set[int] = set()
    for k, i in enumerate(sorted(range(len(pvalues)), key=lambda i: pvalues[i]), start=1):
        if pvalues[i] > alpha / (len(pvalues) - k + 1):
            break
        rejected.add(i)
    return rejected


def test_holm_is_the_step_down_procedure() -> None:
    # An adjusted p-value is the smallest level at which Holm's procedure rejects that hypothesis.
    rng = np.random.default_rng(10)
    for _ in range(200):
        pvalues = (rng.random(int(rng.integers(1, 13))) ** 3).tolist()  # many small ones
        if len(pvalues) > 2:
            pvalues[1] = pvalues[2]  # a tie
        adjusted = holm(pvalues)
        for alpha in (0.001, 0.01, 0.05, 0.1, 0.25, 0.5):
            assert {i for i, a in enumerate(adjusted) if a <= alpha} == _holm_rejects(pvalues, alpha)
