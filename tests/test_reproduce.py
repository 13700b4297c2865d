"""`pnoise reproduce`: an experiment's grid run through the sweep machinery. Its configs are the
plain sweep's (the same config hashes, so each skips what the other finished), a second run
skips everything, the runs carry the experiment's id as their tag, a dry run stores nothing, and
bad input is one line and exit code 2. Real SQLite files, real (short) training."""

from __future__ import annotations

import hashlib
import shlex
import sqlite3
from pathlib import Path

import pytest
from typer.testing import CliRunner

from pnoise_cli.cli.app import app
from pnoise_cli.experiments.catalog import EXPERIMENTS
from pnoise_cli.experiments.estimate import Rate, host, save_rates
from pnoise_cli.experiments.spec import Budget, EnvSpec, Experiment
from pnoise_cli.report.compare.model import DEFAULT_READING
from pnoise_cli.sweep.grid import sweep_configs

runner = CliRunner()

TINY = Experiment(
    id="tiny-chain",
    title="two short chains",
    figure="(test)",
    pairs=(("dqn", "param"),),
    envs=(EnvSpec("Chain-v0", ({"n": 4}, {"n": 5})),),
    seeds=1,
    budget=Budget("episodes", 10, solve_window=5),
    reading=DEFAULT_READING,
    metric="solved",
)


def invoke(*args: str):
    return runner.invoke(app, list(args), catch_exceptions=False)


def query(db: Path, sql: str) -> list[tuple]:
    conn = sqlite3.connect(db)
    try:
        return conn.execute(sql).fetchall()
    finally:
        conn.close()


def digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.fixture
def tiny(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> Experiment:
    """TINY in the catalog, and a cached rate for it: a dry run's estimate measures nothing."""
    monkeypatch.setitem(EXPERIMENTS, TINY.id, TINY)
    monkeypatch.setenv("PNOISE_CACHE_DIR", str(tmp_path / "cache"))
    save_rates([Rate("dqn", "chain", "Chain-v0", "param", host(), 100.0, "2026-01-01", 450)])
    return TINY


def test_chain_at_scale_1_makes_the_plain_sweeps_configs() -> None:
    """`pnoise reproduce chain-5.2` and `pnoise sweep --agent A --explore E --env Chain-v0
    --env-kwarg n=4,...,100 --seeds 3` make the same runs: a grid swept by hand is skipped."""
    experiment = EXPERIMENTS["chain-5.2"]
    lengths = "n=" + ",".join(str(n) for n in range(4, 101))
    plain: list[str] = []
    for agent, explorer in experiment.pairs:
        grid = sweep_configs(agent, explorer, "Chain-v0", [lengths], range(3), None, None, [], None)
        plain += [c.config_hash() for c in grid.configs]
    reproduced = [c.config_hash() for c in experiment.configs(1.0)]
    assert len(reproduced) == 873 == len(set(reproduced))
    assert reproduced == plain


def test_reproduce_runs_the_grid_tagged_and_a_second_run_skips_everything(
    tiny: Experiment, tmp_path: Path
) -> None:
    db = tmp_path / "runs.db"
    first = invoke("reproduce", tiny.id, "--db", str(db))
    assert first.exit_code == 0, first.output
    assert "reproduce tiny-chain ((test)) at scale 1: 2 runs of 10 episodes, tag tiny-chain" in first.stdout
    assert "sweep: 2 cells, 0 already finished, 2 to run" in first.stdout
    rows = query(db, "SELECT status, tag, env_key FROM runs ORDER BY env_key")
    assert rows == [("finished", "tiny-chain", "Chain-v0(n=4)"), ("finished", "tiny-chain", "Chain-v0(n=5)")]
    hashes = {h for (h,) in query(db, "SELECT config_hash FROM runs")}
    assert hashes == {c.config_hash() for c in tiny.configs()}

    again = invoke("reproduce", tiny.id, "--db", str(db))
    assert again.exit_code == 0, again.output
    assert "sweep: 2 cells, 2 already finished, 0 to run" in again.stdout
    assert query(db, "SELECT count(*) FROM runs") == [(2,)]

    # The plain sweeps a dry run prints make the same runs: they find them all finished.
    dry = invoke("reproduce", tiny.id, "--db", str(db), "--dry-run")
    commands = [line.strip() for line in dry.stdout.splitlines() if line.strip().startswith("pnoise sweep")]
    assert len(commands) == 1
    swept = invoke(*shlex.split(commands[0])[1:], "--db", str(db))
    assert swept.exit_code == 0, swept.output
    assert "sweep: 2 cells, 2 already finished, 0 to run" in swept.stdout


def test_a_scaled_reproduce_is_a_new_grid_and_its_plain_sweep_says_the_window(
    tiny: Experiment, tmp_path: Path
) -> None:
    db = tmp_path / "runs.db"
    result = invoke("reproduce", tiny.id, "--scale", "0.4", "--db", str(db), "--tag", "mine")
    assert result.exit_code == 0, result.output
    assert query(db, "SELECT DISTINCT tag FROM runs") == [("mine",)]
    assert {e for (e,) in query(db, "SELECT json_extract(config, '$.protocol.episodes') FROM runs")} == {4}
    dry = invoke("reproduce", tiny.id, "--scale", "0.4", "--db", str(db), "--dry-run")
    assert "sweep: 2 cells, 2 already finished, 0 to run" in dry.stdout
    assert "--episodes 4 --set protocol.solve_window=2 --tag tiny-chain" in dry.stdout


def test_a_dry_run_stores_nothing_and_makes_no_database(tiny: Experiment, tmp_path: Path) -> None:
    missing = tmp_path / "none.db"
    result = invoke("reproduce", tiny.id, "--db", str(missing), "--dry-run")
    assert result.exit_code == 0, result.output
    assert not missing.exists() and not list(tmp_path.glob("none*"))
    out = result.stdout
    assert "dqn + param on Chain-v0 n=4,5 x 1 seed: 2 runs of 10 episodes" in out
    assert "sweep: 2 cells, 0 already finished, 2 to run" in out
    # 10 episodes of at most 13 and 14 steps at the cached 100 steps/s: 2.7 s.
    assert "estimate on this machine: at most ~3 s (270 env steps, 1 job)" in out
    assert (
        "pnoise sweep --agent dqn --explore param --env Chain-v0 --env-kwarg n=4,5 --seeds 1 --episodes 10"
        in out
    )

    db = tmp_path / "runs.db"
    assert invoke("reproduce", tiny.id, "--db", str(db), "--seeds", "1").exit_code == 0
    before = {p.name: digest(p) for p in tmp_path.glob("runs.db*")}
    again = invoke("reproduce", tiny.id, "--db", str(db), "--dry-run", "--seeds", "2")
    assert again.exit_code == 0, again.output
    assert "sweep: 4 cells, 2 already finished, 2 to run" in again.stdout
    # The estimate is of the 2 runs still to train (seed 1 of n = 4 and 5), not of the grid's 4.
    assert (
        "estimate on this machine for the 2 runs not finished: at most ~3 s (270 env steps, 1 job)"
        in again.stdout
    )
    assert {p.name: digest(p) for p in tmp_path.glob("runs.db*")} == before


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (
            ["reproduce", "chain-9.9"],
            "error: unknown experiment 'chain-9.9'; did you mean 'chain-5.2'? choose one of: chain-5.2, ",
        ),
        (["reproduce", "chain-5.2", "--scale", "0"], "error: --scale must be > 0"),
        (["reproduce", "chain-5.2", "--scale", "-1"], "error: --scale must be > 0"),
        (["reproduce", "chain-5.2", "--seeds", "0"], "error: --seeds must be >= 1, got 0"),
        (["reproduce", "chain-5.2", "--jobs", "0"], "error: --jobs must be >= 1, got 0"),
        (["reproduce", "chain-5.2", "--population", "0"], "error: --population must be >= 1, got 0"),
        (["reproduce", "chain-5.2", "--address", "h:1"], "error: --address is the Ray cluster's"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(tmp_path: Path, args: list[str], message: str) -> None:
    db = tmp_path / "runs.db"
    result = invoke(*args, "--db", str(db))
    assert result.exit_code == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(message), result.stderr
    assert not db.exists()


def test_an_experiment_that_needs_a_gpu_is_refused_without_one(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    import torch

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    db = tmp_path / "runs.db"
    result = invoke("reproduce", "atari-5.2", "--db", str(db))
    assert result.exit_code == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    assert lines[0].startswith("error: atari-5.2 needs a GPU (189 runs of 10,000,000 steps)")
    assert "--on ray" in lines[0] and "--force" in lines[0]
    assert not db.exists()
