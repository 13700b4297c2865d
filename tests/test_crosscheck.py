"""benchmarks/crosscheck.py in its smallest mode: both libraries train FetchReach for 300 steps and
the script ends with the line that names both final success rates."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

# The CI installs the `test` extra only; stable-baselines3 is the `bench` extra.
pytest.importorskip(
    "stable_baselines3",
    reason="the cross-check runs stable-baselines3 (pip install -e '.[bench]'), not in the test extra",
)

ROOT = Path(__file__).resolve().parents[1]


def test_smoke_mode_prints_both_final_success_rates(tmp_path: Path) -> None:
    figure = tmp_path / "reach.png"
    result = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "crosscheck.py"), "--smoke", "--out", str(figure)],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=240,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    last = result.stdout.strip().splitlines()[-1]
    match = re.fullmatch(r"crosscheck FetchReach-v4 pnoise=(\S+) sb3=(\S+)", last)
    assert match, result.stdout[-3000:]
    assert all(0.0 <= float(value) <= 1.0 for value in match.groups())
    # Both networks have the same sizes (the script prints them), and the figure is written.
    assert "note: the two libraries' networks differ" not in result.stdout
    assert figure.stat().st_size > 0 and figure.with_suffix(".json").exists()
