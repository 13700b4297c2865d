"""`pnoise sweep --on ray` on a real Ray head (PNOISE_TEST_RAY_ADDRESS; .ci/run starts one on
loopback with 2 CPUs) into the real PostgreSQL server (``postgres_url``): a cell's Ray worker
SIGKILLed mid-run is retried, takes over its claim and resumes its run; the results equal those
of the same sweep run locally. Bad input is one line, exit 2, nothing stored."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
from sqlalchemy import create_engine, text

from pnoise_cli.errors import UsageError
from pnoise_cli.sweep.on_ray import check_database_for_cluster
from tests.markers import require_marker
from tests.test_cli import invoke, query, snapshot

RAY_ADDRESS_ENV = "PNOISE_TEST_RAY_ADDRESS"
ROOT = Path(__file__).resolve().parent.parent
#: 8 cells (2 explorers x 4 seeds) of a few seconds each, with a resume checkpoint every 300 of
#: their 3800 env steps, so a kill finds one to resume from.
EPISODES = 200
GRID = [
    "--explore",
    "param,eps-greedy",
    "--env-kwarg",
    "n=10",
    "--seeds",
    "4",
    "--episodes",
    str(EPISODES),
    "--set",
    "protocol.stop_when_solved=false",
    "--set",
    "protocol.checkpoint_every_steps=300",
]
#: Bounded waits: a cell starts in seconds on an idle machine; CI shares 2 cores.
START_TIMEOUT_S = 120.0
SWEEP_TIMEOUT_S = 420.0


@pytest.fixture
def ray_address(request: pytest.FixtureRequest) -> str:
    """The address of a running Ray head; the test is skipped without one."""
    require_marker(request, "ray")
    address = os.environ.get(RAY_ADDRESS_ENV)
    if not address:
        pytest.skip(
            f"set {RAY_ADDRESS_ENV} to a running Ray head (e.g. `ray start --head --port=6390"
            " --num-cpus=2` and 127.0.0.1:6390; .ci/run starts one)"
        )
    return address


def sweep(db: str, cwd: Path, *args: str) -> subprocess.Popen[str]:
    env = {**os.environ, "PNOISE_DATA_DIR": str(cwd / "artifacts")}
    env.pop("RAY_ADDRESS", None)  # each test says where its sweep runs
    return subprocess.Popen(
        [sys.executable, "-m", "pnoise_cli", "sweep", "--db", db, *args],
        cwd=cwd,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def pg_rows(url: str, sql: str) -> list[tuple[Any, ...]]:
    engine = create_engine(url)
    try:
        with engine.connect() as conn:
            return [tuple(row) for row in conn.execute(text(sql))]
    finally:
        engine.dispose()


def compare_json(db: str) -> list[dict[str, Any]]:
    result = invoke("compare", "--format", "json", "--db", db)
    assert result.exit_code == 0, result.output
    rows: list[dict[str, Any]] = json.loads(result.stdout)
    return rows


# What a run stores that must not depend on where or how often it ran: per cell (config hash),
# every loop episode's phase, index, step, return and length.
EPISODES_SQL = (
    'SELECT r.config_hash, e.phase, e."index", e.global_step, e."return", e.length FROM episodes e'
    ' JOIN runs r ON r.id = e.run_id ORDER BY r.config_hash, e.phase, e."index", e.global_step, e."return"'
)


def kill_a_resumable_cell(url: str, sweep_proc: subprocess.Popen[str], members: int = 1) -> tuple[int, int]:
    """Wait for a worker whose ``members`` cells (a population's; one: a cell's) have all trained
    past their first resume checkpoint, SIGKILL it (the pid its claims hold); (its first run id,
    pid)."""
    sql = (
        "SELECT c.pid, min(c.run_id) FROM claims c WHERE c.state = 'active' AND EXISTS (SELECT 1 FROM"
        " checkpoints k WHERE k.run_id = c.run_id AND k.kind = 'resume')"
        f" GROUP BY c.pid HAVING count(*) = {members} ORDER BY min(c.id) LIMIT 1"
    )
    deadline = time.monotonic() + START_TIMEOUT_S
    while time.monotonic() < deadline:
        assert sweep_proc.poll() is None, sweep_proc.communicate()
        try:
            rows = pg_rows(url, sql)
        except Exception:  # the schema's tables are being made
            rows = []
        if rows:
            pid, run_id = rows[0]
            os.kill(pid, signal.SIGKILL)
            return run_id, pid
        time.sleep(0.05)
    raise AssertionError(f"no cell reached a resume checkpoint within {START_TIMEOUT_S:.0f} s")


def ray_sweep_killed_once(
    url: str, cwd: Path, ray_address: str, grid: list[str], members: int = 1
) -> tuple[int, int, str, str, float]:
    """The sweep of ``grid`` on Ray into ``url``, its worker SIGKILLed once (``kill_a_resumable_cell``);
    it must then end well: (the killed run, the killed pid, stdout, stderr, seconds)."""
    started = time.monotonic()
    proc = sweep(url, cwd, "--on", "ray", "--address", ray_address, *grid)
    try:
        killed_run, killed_pid = kill_a_resumable_cell(url, proc, members)
        out, err = proc.communicate(timeout=SWEEP_TIMEOUT_S)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, err
    return killed_run, killed_pid, out, err, time.monotonic() - started


@pytest.mark.timeout(900)
def test_a_killed_ray_worker_is_retried_and_resumes_and_the_sweep_matches_a_local_one(
    ray_address: str, postgres_url: str, tmp_path: Path
) -> None:
    killed_run, killed_pid, out, err, ray_seconds = ray_sweep_killed_once(
        postgres_url, tmp_path, ray_address, GRID
    )
    assert "sweep: 8 cells, 0 already finished, 8 to run" in out
    assert f"on Ray ({ray_address}): 1 node, " in err
    retried = [line for line in err.splitlines() if line.startswith("retried: ")]
    assert len(retried) == 1 and f"pid {killed_pid}) died; Ray runs the cell again (" in retried[0], err
    words = " ".join(err.split())  # (the cells' lines wrap at the console's width)
    assert f"run {killed_run} finished: " in words and f"(resumed run {killed_run} from step " in words, err

    # Every cell finished once, as one run: the killed one kept its id and was resumed once.
    runs = pg_rows(
        postgres_url, "SELECT id, status, config_hash, train_episodes, resumes FROM runs ORDER BY id"
    )
    assert len(runs) == 8 and {status for _, status, _, _, _ in runs} == {"finished"}
    assert len({config_hash for _, _, config_hash, _, _ in runs}) == 8
    assert [run_id for run_id, *_, resumes in runs if resumes] == [killed_run]
    resumes = next(r for run_id, *_, r in runs if run_id == killed_run)
    assert len(resumes) == 1 and resumes[0]["from_status"] == "failed", resumes
    claims = pg_rows(postgres_url, "SELECT state, run_id, owner FROM claims ORDER BY run_id")
    assert [(state, run_id) for state, run_id, _ in claims] == [("done", run_id) for run_id, *_ in runs]
    assert all(owner.startswith("ray sweep ") for *_, owner in claims)
    # No duplicate and no missing episode: each run's training episodes are 0..EPISODES-1 once.
    counts = pg_rows(
        postgres_url,
        'SELECT run_id, count(*), count(DISTINCT "index"), min("index"), max("index") FROM episodes'
        " WHERE phase = 'train' GROUP BY run_id ORDER BY run_id",
    )
    assert counts == [(run_id, EPISODES, EPISODES, 0, EPISODES - 1) for run_id, *_ in runs]
    assert {train for _, _, _, train, _ in runs} == {EPISODES}
    ray_episodes = pg_rows(postgres_url, EPISODES_SQL)

    # The same sweep, locally in 2 processes, into an SQLite file: the same results.
    local_db = str(tmp_path / "local.db")
    started = time.monotonic()
    local = sweep(local_db, tmp_path, "--jobs", "2", *GRID)
    out, err = local.communicate(timeout=SWEEP_TIMEOUT_S)
    local_seconds = time.monotonic() - started
    assert local.returncode == 0, err
    assert compare_json(postgres_url) == compare_json(local_db)
    assert ray_episodes == query(local_db, EPISODES_SQL)
    print(
        f"8-cell sweep: on Ray {ray_seconds:.1f} s (one worker killed), local --jobs 2 {local_seconds:.1f} s"
    )


#: 4 cells (2 explorers x 2 seeds) of GRID's settings as one population.
POPULATION_GRID = [*GRID[:4], "--seeds", "2", *GRID[6:], "--population", "4"]


@pytest.mark.timeout(900)
def test_a_killed_population_on_ray_is_retried_and_stores_what_a_local_population_does(
    ray_address: str, postgres_url: str, tmp_path: Path
) -> None:
    """`--population 4 --on ray`: one task trains the 4 cells as one population (each member's
    row records it). Its worker SIGKILLed past the members' first resume checkpoints, Ray runs
    the task again: the retry takes over the 4 claims and resumes the members as one population,
    each under its run id, from its checkpoint; every stored episode then equals those of the same population
    sweep run locally, uninterrupted."""
    killed_run, killed_pid, out, err, ray_seconds = ray_sweep_killed_once(
        postgres_url, tmp_path, ray_address, POPULATION_GRID, members=4
    )
    assert "sweep: 4 cells, 0 already finished, 4 to run" in out
    retried = [line for line in err.splitlines() if line.startswith("retried: ")]
    assert len(retried) == 1, err
    assert retried[0].startswith("retried: population 1 of 1 (4 cells): its worker (")
    assert f"pid {killed_pid}) died; Ray runs the population again (" in retried[0]
    words = " ".join(err.split())
    assert f"run {killed_run} finished: " in words and f"(resumed run {killed_run} from step " in words, err

    runs = pg_rows(postgres_url, "SELECT id, status, package_versions, resumes FROM runs ORDER BY id")
    assert len(runs) == 4 and {status for _, status, _, _ in runs} == {"finished"}
    # One population, in one worker: every member's row says so, and all were killed with it.
    records = [versions["population"] for _, _, versions, _ in runs]
    assert [r["size"] for r in records] == [4, 4, 4, 4] and [r["index"] for r in records] == [0, 1, 2, 3]
    assert all(len(resumes) == 1 and resumes[0]["from_status"] == "failed" for *_, resumes in runs), runs
    claims = pg_rows(postgres_url, "SELECT state, owner FROM claims ORDER BY run_id")
    assert [state for state, _ in claims] == ["done"] * 4
    assert len({owner for _, owner in claims}) == 1 and claims[0][1].startswith("ray sweep ")
    assert claims[0][1].endswith(" population 0")
    counts = pg_rows(
        postgres_url,
        'SELECT run_id, count(*), count(DISTINCT "index") FROM episodes'
        " WHERE phase = 'train' GROUP BY run_id",
    )
    assert sorted(counts) == [(run_id, EPISODES, EPISODES) for run_id, *_ in runs]

    local_db = str(tmp_path / "local.db")
    started = time.monotonic()
    local = sweep(local_db, tmp_path, *POPULATION_GRID)
    _, local_err = local.communicate(timeout=SWEEP_TIMEOUT_S)
    local_seconds = time.monotonic() - started
    print(f"4-cell population: on Ray {ray_seconds:.1f} s (killed once), local {local_seconds:.1f} s")
    assert local.returncode == 0, local_err
    assert pg_rows(postgres_url, EPISODES_SQL) == query(local_db, EPISODES_SQL)
    assert compare_json(postgres_url) == compare_json(local_db)


def refused_on_ray(db: Path, cwd: Path, ray_address: str, *args: str) -> tuple[str, str]:
    """A sweep on the Ray head with ``args`` that must be refused: exit 2; its last stderr line
    and all of stderr."""
    proc = sweep(str(db), cwd, "--on", "ray", "--address", ray_address, *args)
    _, err = proc.communicate(timeout=SWEEP_TIMEOUT_S)
    assert proc.returncode == 2, err
    return err.strip().splitlines()[-1], err


def test_a_population_no_node_can_hold_is_refused_before_anything_runs(
    ray_address: str, tmp_path: Path
) -> None:
    """The memory check of a population on Ray is the largest node's, not the sweep machine's:
    64 members of ~2 GB of replay each (each cell alone fits this machine) are one line, exit 2,
    and no run is stored."""
    db = tmp_path / "big.db"
    grid = ["--seeds", "64", "--episodes", "3", "--env-kwarg", "n=100", "--population", "64"]
    last, _ = refused_on_ray(db, tmp_path, ray_address, *grid, "--set", "agent.buffer_size=2500000")
    assert last.startswith("error: --population 64 needs about ")
    assert " is available on the largest Ray node: lower --population or agent.buffer_size" in last
    assert query(str(db), "SELECT count(*) FROM runs") == [(0,)]


@pytest.mark.parametrize(
    "grid",
    [
        ["--agent", "ddpg", "--explore", "gaussian", "--env", "SparseMountainCar-v0", "--population", "2"],
        ["--agent", "dqn", "--explore", "eps-greedy", "--env", "Breakout"],
    ],
    ids=["population", "atari"],
)
def test_cuda_on_a_ray_cluster_without_a_gpu_is_one_line(
    ray_address: str, tmp_path: Path, grid: list[str]
) -> None:
    """On Ray, --device cuda is the cluster's to have, not the sweep machine's: asked of the
    cluster once connected (this head has no GPU), one line, exit 2, no run stored (Ray would
    wait for a GPU forever). A population or an Atari cell."""
    db = tmp_path / "gpu.db"
    last, err = refused_on_ray(
        db, tmp_path, ray_address, *grid, "--seeds", "2", "--steps", "300", "--device", "cuda"
    )
    assert last.startswith(
        f"error: --device cuda: the Ray cluster has no GPU (on Ray ({ray_address}): 1 node, "
    )
    assert last.endswith("leave --device out, or add a node with one"), last
    assert "torch.cuda.is_available()" not in err
    assert not db.exists() or query(str(db), "SELECT count(*) FROM runs") == [(0,)]


def test_a_single_node_ray_head_may_write_an_sqlite_file(ray_address: str, tmp_path: Path) -> None:
    db = tmp_path / "one-node.db"
    proc = sweep(
        str(db), tmp_path, "--on", "ray", "--address", ray_address, "--seeds", "2", "--episodes", "3"
    )
    out, err = proc.communicate(timeout=SWEEP_TIMEOUT_S)
    assert proc.returncode == 0, err
    assert "sweep: 2 cells, 0 already finished, 2 to run" in out
    assert query(str(db), "SELECT status, seed FROM runs ORDER BY seed") == [("finished", 0), ("finished", 1)]
    owners = query(str(db), "SELECT state, owner FROM claims")
    assert [state for state, _ in owners] == ["done", "done"]
    assert all(owner.startswith("ray sweep ") for _, owner in owners)
    # Run again: both cells are finished, nothing is submitted.
    again = sweep(
        str(db), tmp_path, "--on", "ray", "--address", ray_address, "--seeds", "2", "--episodes", "3"
    )
    out, err = again.communicate(timeout=SWEEP_TIMEOUT_S)
    assert again.returncode == 0, err
    assert "sweep: 2 cells, 2 already finished, 0 to run" in out


# --- bad input: one line, exit 2, nothing stored ---------------------------------------------------


def assert_refused(returncode: int, stderr: str, message: str, folder: Path, before: dict[str, str]) -> None:
    lines = stderr.strip().splitlines()
    assert returncode == 2, stderr
    assert len(lines) == 1 and lines[0].startswith(f"error: {message}"), lines
    assert snapshot(folder) == before  # no database file, no artifact


def test_on_ray_without_ray_installed_is_one_line(tmp_path: Path) -> None:
    """A real failed import: `ray` on PYTHONPATH is a package whose import raises ImportError."""
    shadow = tmp_path / "shadow" / "ray"
    shadow.mkdir(parents=True)
    (shadow / "__init__.py").write_text('raise ImportError("no ray in this environment (test shadow)")\n')
    work = tmp_path / "work"
    work.mkdir()
    before = snapshot(work)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(shadow.parent), str(ROOT)])}
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "pnoise_cli",
            "sweep",
            "--on",
            "ray",
            "--db",
            str(work / "x.db"),
            "--seeds",
            "1",
        ],
        cwd=work,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    message = 'Ray is not installed: --on ray needs the ray extra (pip install -e ".[ray]")'
    assert_refused(proc.returncode, proc.stderr, message, work, before)
    assert "(no ray in this environment (test shadow))" in proc.stderr


@pytest.mark.parametrize(
    ("args", "env_address", "message"),
    [
        (
            ["--address", "127.0.0.1:1"],
            None,
            "cannot reach the Ray cluster at 127.0.0.1:1: Connection refused",
        ),
        ([], "127.0.0.1:1", "cannot reach the Ray cluster at 127.0.0.1:1: Connection refused"),
        (["--address", "nonsense"], None, "--address 'nonsense': expected host:port"),
    ],
    ids=["--address", "RAY_ADDRESS", "malformed"],
)
def test_an_unreachable_or_malformed_ray_address_is_one_line(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, args: list[str], env_address: str | None, message: str
) -> None:
    pytest.importorskip("ray")
    if env_address is None:
        monkeypatch.delenv("RAY_ADDRESS", raising=False)
    else:
        monkeypatch.setenv("RAY_ADDRESS", env_address)
    before = snapshot(tmp_path)
    result = invoke("sweep", "--on", "ray", *args, "--seeds", "1", "--db", str(tmp_path / "x.db"))
    assert_refused(result.exit_code, result.stderr, message, tmp_path, before)


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--address", "127.0.0.1:6379"], "--address is the Ray cluster's: give it with --on ray"),
        (["--on", "ray", "--jobs", "2"], "--jobs is for --on local: on Ray, the cluster's CPUs decide"),
    ],
    ids=["address-without-ray", "jobs-with-ray"],
)
def test_options_of_the_other_backend_are_refused(tmp_path: Path, args: list[str], message: str) -> None:
    before = snapshot(tmp_path)
    result = invoke("sweep", *args, "--seeds", "1", "--db", str(tmp_path / "x.db"))
    assert_refused(result.exit_code, result.stderr, message, tmp_path, before)


def test_an_sqlite_file_is_refused_on_a_multi_node_cluster() -> None:
    """The rule `--on ray` applies to the alive nodes Ray reports (a second real node cannot be
    made on one machine, so the rule is tested on its own; the CLI path with one node above)."""
    sqlite = "sqlite:////data/pnoise.db"
    check_database_for_cluster(sqlite, 1)  # one node: beside the file, as a local sweep
    with pytest.raises(UsageError) as refused:
        check_database_for_cluster(sqlite, 3, "/shared/pnoise-data")
    assert str(refused.value) == (
        "the database /data/pnoise.db is an SQLite file, and the Ray cluster has 3 nodes: workers on"
        " other nodes cannot share it safely; use a PostgreSQL server"
        " (--db postgresql+psycopg://user@host/name) that every node reaches"
    )
    server = "postgresql+psycopg://pnoise@db.internal/pnoise"
    with pytest.raises(UsageError) as no_folder:
        check_database_for_cluster(server, 2)
    assert str(no_folder.value) == (
        "PNOISE_DATA_DIR is not set, and the Ray cluster has 2 nodes: checkpoints and recordings must"
        " go to a folder every node mounts; set PNOISE_DATA_DIR to it"
    )
    check_database_for_cluster(server, 2, "/shared/pnoise-data")
    check_database_for_cluster(server, 1)
