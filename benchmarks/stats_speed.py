"""pnoise_cli.report.stats against scipy and rliable, timed on the same data.

The data has the shape that `benchmarks/report_scale.py` gives one group of `compare --aggregate`:
10 tasks x 50 runs, 2000 bootstrap resamples (BOOTSTRAP_REPS). tests/test_stats.py checks that
both sides give the same numbers; this only times them.

    python benchmarks/stats_speed.py             # about 20 s, most of it rliable's P(X > Y) interval
    python benchmarks/stats_speed.py --reps 500

Output: one ``name ours_s library_s ratio`` line per function (ratio = library / ours, best of
--repeat calls), then the time to import scipy.stats in a fresh interpreter.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import scipy.stats
from rliable import library as rly
from rliable import metrics

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pnoise_cli.report import stats


def best(call: Callable[[], Any], repeat: int) -> float:
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        call()
        times.append(time.perf_counter() - start)
        if sum(times) > 2.0:  # one call of rliable's P(X > Y) interval takes seconds
            break
    return min(times)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--reps", type=int, default=stats.BOOTSTRAP_REPS)
    parser.add_argument(
        "--repeat", type=int, default=5, help="calls per side (fewer past 2 s); the fastest counts"
    )
    args = parser.parse_args(argv)
    warnings.simplefilter("ignore", FutureWarning)  # arch's notice about rliable's random_state

    rng = np.random.default_rng(0)
    x, y = rng.random((50, 10)), rng.random((50, 10))  # (runs, tasks), rliable's layout
    x_tasks, y_tasks = list(x.T), list(y.T)
    rows = rng.random((args.reps, x.size))  # one IQM per bootstrap resample
    tied_x, tied_y = rng.choice([0.0, 12.0], 8), rng.choice([0.0, 12.0], 8)  # chain-like returns
    free_x, free_y = rng.normal(size=30), rng.normal(size=30)
    exact_permutations = scipy.stats.PermutationMethod(n_resamples=np.inf)

    def rliable_iqm_interval() -> Any:
        iqm = lambda s: np.array([metrics.aggregate_iqm(s)])  # noqa: E731
        return rly.get_interval_estimates({"x": x}, iqm, reps=args.reps)

    def rliable_poi_interval() -> Any:
        poi = metrics.probability_of_improvement
        return rly.get_interval_estimates({"xy": [x, y]}, poi, reps=args.reps)

    cases: list[tuple[str, Callable[[], Any], Callable[[], Any]]] = [
        (
            "iqm_rows vs trim_mean(axis=1)",
            lambda: stats.iqm_rows(rows),
            lambda: scipy.stats.trim_mean(rows, 0.25, axis=1),
        ),
        (
            "stratified_bootstrap vs rliable IQM interval",
            lambda: stats.stratified_bootstrap(x_tasks, reps=args.reps),
            rliable_iqm_interval,
        ),
        (
            "probability_of_improvement vs rliable",
            lambda: stats.probability_of_improvement(x_tasks, y_tasks),
            lambda: metrics.probability_of_improvement(x, y),
        ),
        (
            "probability_of_improvement_interval vs rliable",
            lambda: stats.probability_of_improvement_interval(x_tasks, y_tasks, reps=args.reps),
            rliable_poi_interval,
        ),
        (
            "mann_whitney_less 8+8 tied vs scipy permutation",
            lambda: stats.mann_whitney_less(tied_x, tied_y),
            lambda: scipy.stats.mannwhitneyu(tied_x, tied_y, alternative="less", method=exact_permutations),
        ),
        (
            "mann_whitney_less 30+30 vs scipy exact",
            lambda: stats.mann_whitney_less(free_x, free_y),
            lambda: scipy.stats.mannwhitneyu(free_x, free_y, alternative="less", method="exact"),
        ),
    ]
    print("name ours_s library_s ratio")
    for name, ours, library in cases:
        t_ours, t_library = best(ours, args.repeat), best(library, args.repeat)
        print(f"{name}: {t_ours:.4f} {t_library:.4f} {t_library / t_ours:.1f}", flush=True)

    command = [sys.executable, "-c", "import time; t = time.perf_counter(); import scipy.stats; "]
    command[-1] += "print(f'{time.perf_counter() - t:.2f}')"
    imports = [
        float(subprocess.run(command, capture_output=True, text=True, check=True).stdout) for _ in range(3)
    ]
    print(f"import scipy.stats (fresh interpreter, best of 3): {min(imports):.2f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
