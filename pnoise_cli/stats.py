"""Robust summary statistics for comparing runs: median and interquartile range.

Seeds of an RL benchmark are few and their outcomes heavy-tailed (a cell either solves or it does
not), so comparisons use the median and the 25th/75th percentiles rather than mean and std.
Percentiles use numpy's default linear interpolation between order statistics.
"""

from __future__ import annotations

from collections.abc import Iterable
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
