"""One writer per run (issue 31, cases 1 and 2), with real processes and real signals.

Fencing: a `pnoise train` paused (SIGSTOP) past `--older-than` on what looks like another host,
its run taken over by `pnoise resume`, then continued (SIGCONT), stops at its next write with one
line and stores nothing more; the run then holds exactly the episodes of the same run left alone.

Dead owners on this host are seen at once (no heartbeat to age): a SIGKILLed run is resumable and
reapable right away, a claim whose sweep worker was SIGKILLed is taken over by the next sweep, and
a PID reused by another process does not keep a run alive. A paused process on this host is
alive: resume refuses it, naming the PID. A sweep that skips cells held by a silent process
says so and exits non-zero.
"""

from __future__ import annotations

import os
import signal
import sqlite3
import subprocess
import sys
import time
from datetime import timedelta
from pathlib import Path

import psutil
import pytest
from sqlalchemy import update

from storage.claims import CellClaim, beat, claim_cell, claims_owned_by
from storage.db import open_database
from storage.models import Claim, Run, utcnow
from storage.owner import Liveness, liveness, this_process
from storage.reap import cutoff_before, stale_runs
from storage.run_store import RunStore, RunTakenOver
from tests.helpers import read_only_query as query
from tests.helpers import sigkill_group_once, wait_for
from tests.test_resume_kill import ROOT, Beside, episodes, pnoise
from tests.test_storage import episode, run_fields

TRAIN = [
    *("--agent", "dqn", "--explore", "param", "--env", "Chain-v0", "--env-kwarg", "n=10", "--seed", "1"),
    *("--episodes", "300", "--set", "protocol.stop_when_solved=false"),
    *("--set", "protocol.checkpoint_every_steps=500"),
]
SWEEP = [
    *("--agent", "dqn", "--explore", "param", "--env", "Chain-v0", "--env-kwarg", "n=10", "--seeds", "1"),
    *("--episodes", "200", "--set", "protocol.stop_when_solved=false"),
    *("--set", "protocol.checkpoint_every_steps=500"),
]
RESUME_ROWS = "SELECT count(*) FROM checkpoints WHERE kind = 'resume'"


def start_train(db: Path) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "pnoise_cli", "train", *TRAIN, "--db", str(db), "-q"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=ROOT,
    )


def write_lock_free(db: Path) -> bool:
    """Whether no process holds the database's write lock (a paused writer may, mid-commit)."""
    conn = sqlite3.connect(str(db), timeout=0.2, isolation_level=None)
    try:
        conn.execute("BEGIN IMMEDIATE")
        conn.execute("ROLLBACK")
        return True
    except sqlite3.OperationalError:
        return False
    finally:
        conn.close()


def pause_outside_a_write(child: subprocess.Popen[str], db: Path) -> None:
    """SIGSTOP ``child`` at a moment it holds no write lock (else nobody could take over)."""
    for _ in range(100):
        child.send_signal(signal.SIGSTOP)
        time.sleep(0.05)
        if write_lock_free(db):
            return
        child.send_signal(signal.SIGCONT)
        time.sleep(0.05)
    raise AssertionError("the child kept holding the write lock")


def as_if_on_another_host_and_silent(db: Path, run_id: int = 1) -> None:
    """The run's owner on a machine this host cannot ask, silent for two hours (a VM frozen past
    --older-than): only the heartbeat tells, and it says gone."""
    with open_database(str(db), create=False) as database, database.session(write=True) as session:
        run = session.get(Run, run_id)
        assert run is not None
        run.owner_host = "frozen-vm"
        run.heartbeat -= timedelta(hours=2)


def stop(child: subprocess.Popen[str]) -> None:
    if child.poll() is None:
        child.send_signal(signal.SIGCONT)
        child.kill()
    child.communicate()


def test_a_paused_run_taken_over_stops_at_its_next_write_and_the_run_equals_one_left_alone(
    tmp_path: Path,
) -> None:
    alone, raced = tmp_path / "alone.db", tmp_path / "raced.db"
    with Beside("train", *TRAIN, "--db", str(alone), "-q") as reference:
        child = start_train(raced)
        try:
            wait_for(lambda: query(raced, RESUME_ROWS)[0][0] >= 1, 180, "no resume checkpoint", poll=0.02)
            pause_outside_a_write(child, raced)
            as_if_on_another_host_and_silent(raced)
            resume = subprocess.Popen(
                [
                    sys.executable,
                    "-m",
                    "pnoise_cli",
                    "resume",
                    "1",
                    "--db",
                    str(raced),
                    "--older-than",
                    "1",
                    "-q",
                ],
                stdout=subprocess.PIPE,
                stderr=subprocess.PIPE,
                text=True,
                cwd=ROOT,
            )
            wait_for(lambda: query(raced, "SELECT resumes FROM runs")[0][0] is not None, 120, "no take-over")
            child.send_signal(signal.SIGCONT)
            _, err = child.communicate(timeout=120)
            _, resumed_err = resume.communicate(timeout=240)
        finally:
            stop(child)
        result = reference.finish()
    assert result.returncode == 0, result.stderr
    assert resume.returncode == 0, resumed_err
    assert child.returncode == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    assert lines[0].startswith("error: run 1 was taken over by "), lines[0]
    assert lines[0].endswith("this process stops and writes nothing more"), lines[0]
    stored = episodes(raced)
    assert stored == episodes(alone)
    ((rows, indexes),) = query(
        raced, "SELECT count(*), count(DISTINCT \"index\") FROM episodes WHERE phase = 'train'"
    )
    assert rows == indexes == 300
    # One policy checkpoint per step, and nothing in the run's folder that no row names.
    steps = query(raced, "SELECT step FROM checkpoints WHERE kind = 'policy'")
    assert len(steps) == len(set(steps))
    checked = pnoise("verify", "--db", str(raced))
    assert checked.returncode == 0, checked.stdout + checked.stderr
    ((epoch, status),) = query(raced, "SELECT epoch, status FROM runs")
    assert (epoch, status) == (1, "finished")


def test_a_paused_run_on_this_host_is_alive_and_a_killed_one_is_gone_at_once(tmp_path: Path) -> None:
    db = tmp_path / "p.db"
    child = start_train(db)
    try:
        wait_for(lambda: query(db, RESUME_ROWS)[0][0] >= 1, 180, "no resume checkpoint", poll=0.02)
        pause_outside_a_write(child, db)
        # However old its heartbeat, a process here that is only stopped is not gone.
        with open_database(str(db), create=False) as database, database.session(write=True) as session:
            run = session.get(Run, 1)
            assert run is not None
            run.heartbeat -= timedelta(hours=2)
        refused = pnoise("resume", "1", "--db", str(db), "-q")
        assert refused.returncode == 2
        assert refused.stderr.strip().count("\n") == 0 and "Traceback" not in refused.stderr
        assert f"process {child.pid} on this host" in refused.stderr and "paused" in refused.stderr
        reaped = pnoise("reap", "--db", str(db))
        assert reaped.returncode == 0 and "no running run" in reaped.stdout, reaped.stdout
        child.send_signal(signal.SIGKILL)
        child.communicate(timeout=30)
    finally:
        stop(child)
    # Dead on this host: seen at once, whatever the heartbeat says (it is made fresh here).
    with open_database(str(db), create=False) as database, database.session(write=True) as session:
        run = session.get(Run, 1)
        assert run is not None
        run.heartbeat = utcnow()
    listed = pnoise("reap", "--dry-run", "--db", str(db))
    assert listed.returncode == 0
    assert f"its process ({this_process().host} pid {child.pid}) is gone" in listed.stdout, listed.stdout
    verified = pnoise("verify", "--db", str(db))
    assert verified.returncode != 0 and "is gone" in verified.stdout, verified.stdout
    resumed = pnoise("resume", "1", "--db", str(db), "-q")
    assert resumed.returncode == 0, resumed.stderr
    assert query(db, "SELECT status, epoch FROM runs") == [("finished", 1)]


def test_a_reused_pid_does_not_keep_a_run_alive(tmp_path: Path) -> None:
    """The run's owner PID now belongs to another process (a ``sleep``), started later than the
    owner did: the owner is dead. With the sleep's own start time, it is alive."""
    sleeper = subprocess.Popen(["sleep", "60"])
    try:
        started = psutil.Process(sleeper.pid).create_time()
        here = this_process().host
        assert liveness(here, sleeper.pid, started) is Liveness.ALIVE
        assert liveness(here, sleeper.pid, started - 1000) is Liveness.DEAD
        assert liveness("elsewhere", sleeper.pid, started - 1000) is Liveness.UNKNOWN
        path = tmp_path / "r.db"
        with open_database(str(path)) as db:
            store = RunStore.create(db, **run_fields())
            reused = {"owner_pid": sleeper.pid, "owner_started": started - 1000}
            db.write(lambda s: s.execute(update(Run).where(Run.id == store.run_id).values(reused)))
            gone = stale_runs(db, cutoff_before(timedelta(minutes=30)))
            assert [(r.id, r.owner_dead) for r in gone] == [(store.run_id, True)]
            real = {"owner_started": started}
            db.write(lambda s: s.execute(update(Run).where(Run.id == store.run_id).values(real)))
            assert stale_runs(db, cutoff_before(timedelta(minutes=30))) == []
        sleeper.send_signal(signal.SIGSTOP)
        wait_for(lambda: liveness(here, sleeper.pid, started) is Liveness.PAUSED, 10, "the sleep paused")
    finally:
        sleeper.kill()
        sleeper.wait()
    assert liveness(this_process().host, sleeper.pid, started) is Liveness.DEAD


def sweep_child(db: Path) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "pnoise_cli", "sweep", *SWEEP, "--db", str(db)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=ROOT,
        start_new_session=True,
    )


def kill_sweep_while_it_trains(db: Path) -> None:
    """SIGKILL a sweep and its worker (one process group) once its cell's run has a resume
    checkpoint: its claim stays active, heartbeating no more, its worker PID gone."""
    child = sweep_child(db)
    sigkill_group_once(child, lambda: query(db, RESUME_ROWS)[0][0] >= 1, 180, "no resume checkpoint")
    # The worker is the group's other process; wait until it is gone too.
    wait_for(lambda: not _group_alive(child.pid), 30, "the worker gone")
    assert query(db, "SELECT state FROM claims") == [("active",)]


def _group_alive(pgid: int) -> bool:
    for process in psutil.process_iter(["pid"]):
        try:
            if os.getpgid(process.pid) == pgid and process.status() != psutil.STATUS_ZOMBIE:
                return True
        except (ProcessLookupError, psutil.Error):
            continue
    return False


def test_a_sweep_takes_over_the_claim_of_a_dead_worker_on_this_host_at_once(tmp_path: Path) -> None:
    db = tmp_path / "s.db"
    kill_sweep_while_it_trains(db)
    again = pnoise("sweep", *SWEEP, "--db", str(db))
    assert again.returncode == 0, again.stdout + again.stderr
    said = again.stdout + again.stderr  # the cells' lines are on stderr, with the progress
    assert "skipped" not in said and "resumed run 1 from step" in said, said
    assert query(db, "SELECT id, status FROM runs") == [(1, "finished")]
    assert query(db, "SELECT state, epoch FROM claims") == [("done", 1)]
    ((rows, indexes),) = query(
        db, "SELECT count(*), count(DISTINCT \"index\") FROM episodes WHERE phase = 'train'"
    )
    assert rows == indexes == 200


def test_a_sweep_that_skips_cells_held_by_a_silent_process_says_so_and_fails(tmp_path: Path) -> None:
    db = tmp_path / "h.db"
    kill_sweep_while_it_trains(db)
    # As if the worker ran on another host: nobody here can ask it; its claim went silent.
    with open_database(str(db), create=False) as database:
        silent = {"host": "other-host", "heartbeat": utcnow() - timedelta(minutes=10)}
        database.write(lambda s: s.execute(update(Claim).values(silent)))
        database.write(lambda s: s.execute(update(Run).values(owner_host="other-host")))
    skipped = pnoise("sweep", *SWEEP, "--db", str(db))
    assert skipped.returncode == 2, skipped.stdout + skipped.stderr
    assert "skipped 1 cell held by others: 1 on other hosts, silent for over a minute" in skipped.stdout
    errors = [line for line in skipped.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and "pnoise reap" in errors[0] and "Traceback" not in skipped.stderr, (
        skipped.stderr
    )
    # Heartbeating on the other host: skipped, said, and not a failure.
    with open_database(str(db), create=False) as database:
        database.write(lambda s: s.execute(update(Claim).values(heartbeat=utcnow())))
    alive = pnoise("sweep", *SWEEP, "--db", str(db))
    assert alive.returncode == 0, alive.stdout + alive.stderr
    assert "skipped 1 cell held by others: 1 on other hosts, heartbeating" in alive.stdout
    assert query(db, "SELECT count(*) FROM runs") == [(1,)]


def test_a_retried_attempt_takes_the_claim_and_the_run_and_the_first_attempt_is_fenced(
    tmp_path: Path,
) -> None:
    """A sweep cell's retry (Ray retries a task whose worker looks dead) while the first attempt
    was only cut off: the retry's take-over moves the claim's and the run's epochs, so the first
    attempt's next beat changes nothing and its next write raises, storing nothing."""
    with open_database(str(tmp_path / "t.db")) as db, claims_owned_by("cell-7"):
        first = claim_cell(db, "0" * 64, 0, host="node-a", pid=101)
        assert isinstance(first, CellClaim)
        store = RunStore.create(db, **run_fields())
        db.write(lambda s: s.execute(update(Claim).values(run_id=store.run_id)))
        store.add_episode(**episode(0))
        store.flush()
        retry = claim_cell(db, "0" * 64, 0, host="node-b", pid=202)
        assert isinstance(retry, CellClaim) and retry.id == first.id and retry.epoch == first.epoch + 1
        assert beat(db, retry) and not beat(db, first)
        store.add_episode(**episode(1))
        with pytest.raises(
            RunTakenOver, match=r"^run 1 was taken over by node-b pid 202 at .* \(it is failed now\)"
        ):
            store.flush()
        with pytest.raises(RunTakenOver):
            store.finish("finished")
        run = RunStore.get_run(db, store.run_id)
    assert run is not None and (run.status, run.epoch, run.owner_host) == ("failed", 1, "node-b")
    assert query(tmp_path / "t.db", 'SELECT "index" FROM episodes') == [(0,)]


def test_verify_finds_episode_indexes_stored_twice(tmp_path: Path) -> None:
    """What two writers of one run left before fencing: `verify` names it and fails."""
    path = tmp_path / "d.db"
    with open_database(str(path)) as db:
        store = RunStore.create(db, **run_fields())
        for i in (0, 1, 2, 1, 2):
            store.add_episode(**episode(i))
        store.finish("finished")
    checked = pnoise("verify", "--db", str(path))
    assert checked.returncode != 0
    assert "2 training episode indexes (1..2) stored more than once (2 extra rows)" in checked.stdout, (
        checked.stdout
    )


FULL_SWEEP = [
    *("--explore", "param,eps-greedy", "--env-kwarg", "n=10,12", "--seeds", "1", "--episodes", "300"),
    *("--set", "protocol.checkpoint_every_steps=500", "--set", "protocol.stop_when_solved=false"),
    *("--jobs", "2"),
]


def test_a_sweep_under_a_file_size_limit_fails_in_disk_full_lines_and_the_next_sweep_trains_every_cell(
    tmp_path: Path,
) -> None:
    """Case 2 as the issue ran it: `(ulimit -f 400; pnoise sweep ...)` then the same sweep again.
    Where the limit strikes varies (an episode row, a claim, a checkpoint file), so what is
    asserted holds for all of them: every failed cell is the disk-full line (a claim too, not
    the driver's OperationalError), no claim is left to a gone worker, and the next sweep trains
    every cell (resuming what was started) with exit 0 and a database `verify` passes."""
    import resource

    from storage.verify import verify_database

    db = tmp_path / "f.db"
    limit = 400 * 1024

    def file_size_limit() -> None:  # in the child, before exec: as bash's ulimit -f 400
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    limited = subprocess.run(
        [sys.executable, "-m", "pnoise_cli", "sweep", "--db", str(db), *FULL_SWEEP],
        capture_output=True,
        text=True,
        timeout=600,
        cwd=ROOT,
        preexec_fn=file_size_limit,
    )
    output = limited.stdout + limited.stderr
    assert "Traceback" not in output and "OperationalError" not in output, output
    failed = [line for line in output.splitlines() if line.startswith("failed: ")]
    assert limited.returncode == (2 if failed else 0), output
    for line in failed:
        assert "the disk is full (or a file-size limit was hit)" in line, line

    again = subprocess.run(
        [sys.executable, "-m", "pnoise_cli", "sweep", "--db", str(db), *FULL_SWEEP],
        capture_output=True,
        text=True,
        timeout=600,
        cwd=ROOT,
    )
    assert again.returncode == 0, again.stdout + again.stderr
    assert "skipped" not in again.stdout + again.stderr
    assert query(db, "SELECT status, count(*) FROM runs GROUP BY status") == [("finished", 4)]
    assert query(db, "SELECT count(*) FROM claims WHERE state = 'active'") == [(0,)]
    ((rows, indexes),) = query(
        db, "SELECT count(*), count(DISTINCT run_id || '-' || \"index\") FROM episodes WHERE phase = 'train'"
    )
    assert rows == indexes  # no episode stored twice, whatever was resumed
    with open_database(str(db), create=False) as database:
        assert verify_database(database) == []
