"""The HTML report (`write_report`), its binned series, the regression check against a baseline,
and the report in a real browser (headless Chromium, skipped when /usr/bin/chromium is missing)."""

from __future__ import annotations

import base64
import re
import shutil
import subprocess
import sys
import xml.etree.ElementTree as ET
from collections.abc import Iterator
from pathlib import Path
from typing import Any
from urllib.parse import unquote

import numpy as np
import pytest
from sqlalchemy import insert
from sqlalchemy.orm import Session

from pnoise_cli.report.baseline import (
    Regression,
    check_against_baseline,
    load_baseline,
    missing_cells,
    save_baseline,
)
from pnoise_cli.report.compare import CompareFilters
from pnoise_cli.report.curves import binned_panels, noise_panels, selected_runs
from pnoise_cli.report.html import write_report
from storage.db import Database, open_database
from storage.models import Episode, Metric, Recording, Run
from storage.recording import EpisodeRecorder
from tests import helpers

CHROMIUM = Path("/usr/bin/chromium")
ARTIFACTS = Path(__file__).parent / "artifacts"
FIGURES = ("learning_curves_train", "learning_curves_eval", "chain_episodes_to_solve", "parameter_noise")


def add_run(
    session: Session,
    *,
    n: int | None = 10,
    solved_at: int | None = None,
    episodes: int = 0,
    cap: int = 30,
    **fields: Any,
) -> Run:
    """A run (``helpers.add_run``) with ``episodes`` training episodes of ``n + 9`` env steps, solved
    at episode ``solved_at`` (None: unsolved) under an episode cap of ``cap``."""
    return helpers.add_run(
        session,
        n=n,
        config={"protocol": {"episodes": cap}},
        train_episodes=episodes,
        total_steps=episodes * ((n or 0) + 9),
        solved=solved_at is not None,
        episodes_to_solve=solved_at,
        **fields,
    )


def add_episodes(session: Session, run: Run, n: int, returns: list[float], *, noise: bool) -> None:
    """A training and an evaluation episode per return, ``n + 9`` env steps each; parameter-noise
    runs also log sigma and distance metrics every 19 steps."""
    rows: list[dict[str, Any]] = []
    metrics: list[dict[str, Any]] = []
    for i, ret in enumerate(returns):
        step = (i + 1) * (n + 9)
        for phase in ("train", "eval"):
            rows.append(
                {"run_id": run.id, "phase": phase, "index": i, "global_step": step, "return_": ret,
                 "length": n + 9, "solved": ret >= 12, "sigma": 0.01 if noise else None}
            )  # fmt: skip
        if noise:
            metrics += [
                {"run_id": run.id, "step": step, "key": "sigma", "value": 0.01 * (1 + i / 10)},
                {"run_id": run.id, "step": step, "key": "distance", "value": 0.05},
            ]
    session.execute(insert(Episode), rows)
    if metrics:
        session.execute(insert(Metric), metrics)


def add_recording(database: Database, session: Session, run: Run) -> Path:
    relative = Path("recordings") / f"run-{run.id}" / "train-000000.mcap"
    recorder = EpisodeRecorder(database.data_dir / relative, {"run_id": str(run.id)})
    for t in range(5):
        recorder.log_step(t, np.zeros(3, dtype=np.float32), 1, 0.0, t == 4, False)
    info = recorder.close()
    session.add(
        Recording(
            run_id=run.id,
            phase="train",
            episode_index=0,
            path=relative.as_posix(),
            sha256=info.sha256,
            size_bytes=info.size_bytes,
            message_counts=info.message_counts,
        )
    )
    return database.data_dir / relative


@pytest.fixture
def database(tmp_path: Path) -> Iterator[Database]:
    db = open_database(str(tmp_path / "x.db"))
    yield db
    db.close()


@pytest.fixture
def filled(database: Database) -> Database:
    """Chain n = 10 and 20, param and eps-greedy, 3 seeds, 30 episodes each; one recording."""
    with database.session() as session:
        for n in (10, 20):
            for explorer in ("param", "eps-greedy"):
                for seed in range(3):
                    solves = explorer == "param" or (n == 10 and seed == 0)
                    solved_at = 10 + 5 * seed if solves else None
                    returns = [12.0 if solved_at and i >= solved_at else 0.001 * i for i in range(30)]
                    run = add_run(session, n=n, explorer=explorer, final=returns[-1], solved_at=solved_at,
                                  episodes=30, code_version="v1" if seed < 2 else "v2")  # fmt: skip
                    add_episodes(session, run, n, returns, noise=explorer == "param")
        first = session.query(Run).order_by(Run.id).first()
        assert first is not None
        add_recording(database, session, first)
    return database


# -- binned series ---------------------------------------------------------------------------------


def test_binned_panels_by_hand(database: Database) -> None:
    with database.session() as session:
        a = add_run(session, n=10, episodes=10)  # 190 steps: bins of ceil(191 / 5) = 39 steps
        b = add_run(session, n=10, episodes=10)
        add_episodes(session, a, 10, [1.0] * 10, noise=False)
        add_episodes(session, b, 10, [3.0] * 5 + [5.0] * 5, noise=False)
        add_run(session, n=20, explorer="eps-greedy", episodes=0)  # no episodes: no panel
        session.flush()
        filters = CompareFilters()
        (panel,) = binned_panels(
            session, selected_runs(session, filters), filters, "episodes", "train", bins=5
        )
    (band,) = panel.bands
    assert (panel.env_key, band.label, band.runs) == ("Chain-v0(n=10)", "dqn / param", 2)
    # Episode ends at steps 19, 38, ..., 190 -> bins 0,0,1,1,2,2,3,3,4,4 (width 39).
    assert band.steps.tolist() == [19.5, 58.5, 97.5, 136.5, 175.5]
    # Run b per bin: [3, 3, (3 + 5) / 2, 5, 5]; run a: 1 everywhere. Median of two = their mean,
    # q25 a quarter of the way from a to b.
    assert band.median == pytest.approx([2.0, 2.0, 2.5, 3.0, 3.0])
    assert band.q25 == pytest.approx([1.5, 1.5, 1.75, 2.0, 2.0])


def test_noise_panels_fall_back_to_episode_columns(database: Database) -> None:
    with database.session() as session:
        a = add_run(session, n=10, episodes=10)
        add_episodes(session, a, 10, [1.0] * 10, noise=True)  # metrics and episodes.sigma
        b = add_run(session, n=20, episodes=10)
        session.execute(
            insert(Episode),
            [{"run_id": b.id, "phase": "train", "index": i, "global_step": 29 * (i + 1), "return_": 0.0,
              "length": 29, "sigma": 0.2, "distance": 0.1} for i in range(10)],
        )  # fmt: skip
        session.flush()
        filters = CompareFilters()
        runs = selected_runs(session, filters)
        sigma = noise_panels(session, runs, filters, "sigma", bins=4)
        distance = noise_panels(session, runs, filters, "distance", bins=4)
    assert [p.env_key for p in sigma] == ["Chain-v0(n=10)", "Chain-v0(n=20)"]
    # The metrics, not the constant 0.01 column: the last bin (width 48) holds steps 152, 171, 190.
    assert sigma[0].bands[0].median[-1] == pytest.approx(0.018)
    assert sigma[1].bands[0].median == pytest.approx([0.2] * 4)  # from episodes.sigma
    assert [p.env_key for p in distance] == ["Chain-v0(n=10)", "Chain-v0(n=20)"]


# -- the HTML report -----------------------------------------------------------------------------


def _report(database: Database, out_dir: Path, **kwargs: Any) -> Path:
    with database.session() as session:
        return write_report(session, database.data_dir, out_dir, CompareFilters(), **kwargs)


def test_report_is_self_contained(filled: Database, tmp_path: Path) -> None:
    out = tmp_path / "report"
    path = _report(filled, out)
    assert path == out / "report.html"
    text = path.read_text()
    images = re.findall(r'<img class="figure" alt="[^"]*" src="data:image/png;base64,([^"]+)"', text)
    assert len(images) == len(FIGURES)
    for name, data in zip(FIGURES, images, strict=True):
        png = (out / f"{name}.png").read_bytes()
        assert png.startswith(b"\x89PNG\r\n\x1a\n")
        assert base64.b64decode(data) == png  # the inlined figure is the written file
        assert ET.parse(out / f"{name}.svg").getroot().tag == "{http://www.w3.org/2000/svg}svg"
    # No network assets: nothing is loaded from a URL, no external stylesheet or script.
    assert not re.search(r'(src|href)="(https?:)?//', text)
    assert "<link" not in text and "<script src" not in text
    assert "IQM [95% CI]" in text and "P(X &gt; Y) [95% CI]" in text
    assert text.count("<details><summary>config</summary>") == 12
    assert "<code>v1</code>" in text and "<code>v2</code>" in text


def test_report_links_recordings(filled: Database, tmp_path: Path) -> None:
    out = tmp_path / "elsewhere" / "report"
    text = _report(filled, out).read_text()
    (href,) = re.findall(r'href="([^"#]+\.mcap)"', text)
    assert not href.startswith("/")  # relative, so report and data folder can move together
    assert (out / unquote(href)).resolve() == next(filled.data_dir.rglob("*.mcap")).resolve()
    assert "/episode/step: 5" in text
    assert "(missing)" not in text


def test_report_with_no_runs(database: Database, tmp_path: Path) -> None:
    text = _report(database, tmp_path / "r").read_text()
    assert "No runs match." in text and "No episodes to plot." in text


def test_report_by_code_version(filled: Database, tmp_path: Path) -> None:
    text = _report(filled, tmp_path / "r", by=["code_version"]).read_text()
    assert "<th>Code version</th>" in text
    assert "grouped by: code_version" in text


# -- in a browser --------------------------------------------------------------------------------


def _chromium(*args: str, profile: Path) -> subprocess.CompletedProcess[str]:
    command = [
        str(CHROMIUM), "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
        "--disable-component-update", "--disable-sync", "--no-first-run", "--hide-scrollbars",
        f"--user-data-dir={profile}", "--virtual-time-budget=10000", *args,
    ]  # fmt: skip
    return subprocess.run(command, capture_output=True, text=True, timeout=120, check=False)


@pytest.mark.skipif(
    not CHROMIUM.exists(), reason="headless browser test needs /usr/bin/chromium (apt-get install chromium)"
)
def test_report_renders_in_chromium(filled: Database, tmp_path: Path) -> None:
    path = _report(filled, tmp_path / "report")
    result = _chromium("--dump-dom", path.as_uri(), profile=tmp_path / "profile")
    assert result.returncode == 0, result.stderr[-2000:]
    dom = result.stdout
    assert f'data-figures="{len(FIGURES)}"' in dom, dom[-2000:]
    assert 'data-figures-failed="0"' in dom
    widths = [int(w) for w in re.findall(r'data-natural-width="(\d+)"', dom)]
    assert len(widths) == len(FIGURES) and all(w > 100 for w in widths)

    shot = tmp_path / "report.png"
    result = _chromium(
        f"--screenshot={shot}", "--window-size=1400,2400", path.as_uri(), profile=tmp_path / "profile"
    )
    assert result.returncode == 0, result.stderr[-2000:]
    assert shot.read_bytes().startswith(b"\x89PNG")
    if ARTIFACTS.is_dir():
        shutil.copyfile(shot, ARTIFACTS / "report.png")


# -- baseline check --------------------------------------------------------------------------------


def test_baseline_round_trip_has_no_regression(filled: Database, tmp_path: Path) -> None:
    with filled.session() as session:
        path = save_baseline(session, tmp_path / "baseline.json")
        document = load_baseline(path)
        assert document["by"] == ["agent", "explorer"] and len(document["cells"]) == 4
        assert check_against_baseline(session, path) == []
        assert missing_cells(session, path) == []


def test_baseline_flags_a_significant_drop(database: Database, tmp_path: Path) -> None:
    with database.session() as session:
        for final in (12.0, 12.0, 12.0, 11.0):
            add_run(session, explorer="param", final=final, tag="old")
        for final in (5.0, 12.0, 0.0):
            add_run(session, explorer="eps-greedy", final=final, tag="old")
        add_run(session, n=20, final=1.0, tag="old")
        session.flush()
        path = save_baseline(session, tmp_path / "b.json", CompareFilters(tag=["old"]))

        # param drops below every baseline run; eps-greedy drops in the median but overlaps.
        for final in (0.0, 1.0, 0.5, 0.001):
            add_run(session, explorer="param", final=final, tag="new")
        for final in (4.0, 11.0, 0.0):
            add_run(session, explorer="eps-greedy", final=final, tag="new")
        session.flush()
        new = CompareFilters(tag=["new"])
        (regression,) = check_against_baseline(session, path, new)
        assert isinstance(regression, Regression)
        assert (regression.env_key, regression.group) == (
            "Chain-v0(n=10)",
            {"agent": "dqn", "explorer": "param"},
        )
        assert (regression.baseline_median, regression.current_median) == (12.0, 0.2505)
        # Every one of the 4 current runs below all 4 baseline runs: the one most extreme of C(8, 4) splits.
        assert regression.p_value == pytest.approx(1 / 70)
        assert "one-sided Mann-Whitney p = 0.0143" in regression.describe()
        # Holm over the two tested cells doubles the smallest p-value: still below 0.05.
        (holm,) = check_against_baseline(session, path, new, correction="holm")
        assert holm.p_value == pytest.approx(2 / 70)
        assert missing_cells(session, path, new) == ["Chain-v0(n=20) [agent=dqn, explorer=param]"]
        # With the baseline's own filters the current runs are the baseline runs: nothing worse.
        assert check_against_baseline(session, path) == []


def test_baseline_rejects_other_files(tmp_path: Path) -> None:
    (tmp_path / "x.json").write_text("[1, 2]")
    with pytest.raises(ValueError, match="not a pnoise baseline"):
        load_baseline(tmp_path / "x.json")
    (tmp_path / "y.json").write_text("{")
    with pytest.raises(ValueError, match="not JSON"):
        load_baseline(tmp_path / "y.json")
    with pytest.raises(ValueError, match="cannot read"):
        load_baseline(tmp_path / "none.json")


# -- the scale benchmark stays runnable --------------------------------------------------------------


def test_report_scale_benchmark_runs_small(tmp_path: Path) -> None:
    script = Path(__file__).parents[1] / "benchmarks" / "report_scale.py"
    result = subprocess.run(
        [sys.executable, str(script), "--runs", "24", "--episodes", "20", "--out", str(tmp_path / "bench")],
        capture_output=True, text=True, timeout=300, check=False,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr[-3000:]
    assert "write_report" in result.stdout
    assert (tmp_path / "bench" / "report" / "report.html").exists()
