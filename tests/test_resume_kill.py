"""Deterministic resume after a real SIGKILL (issue #12): ``pnoise train`` in a child process is
killed from outside at a random moment after its first resume checkpoint, its heartbeat is aged
as if its process had died two hours ago, and ``pnoise resume`` continues it; the run then
stores exactly the episodes (phase, index, global step, return, length, solved, epsilon, sigma,
distance, explorer state) and the same outcome as the same run left alone. One case per agent
family of the issue, each with adaptive parameter noise: DQN on the chain, DDPG on a sparse task,
HER on FetchReach with its 16 envs, DQN on Atari with a tiny replay.
"""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import time
from datetime import timedelta
from pathlib import Path

import pytest

from pnoise_cli.training.provenance import code_version
from storage.db import open_database
from storage.models import Run
from tests.helpers import read_only_query as query
from tests.helpers import wait_for

ROOT = Path(__file__).resolve().parent.parent

EPISODE_COLUMNS = (
    'phase, "index", global_step, "return", length, solved, epsilon, sigma, distance, explorer_state'
)
OUTCOME_COLUMNS = "status, total_steps, train_episodes, solved, episodes_to_solve, final_eval_return"

CASES = {
    "dqn-chain": [
        *("--agent", "dqn", "--explore", "param", "--env", "Chain-v0", "--env-kwarg", "n=10"),
        *("--episodes", "400", "--set", "protocol.stop_when_solved=false"),
        *("--set", "protocol.checkpoint_every_steps=500"),
    ],
    "ddpg-sparse": [
        *("--agent", "ddpg", "--explore", "param", "--env", "SparseMountainCar-v0", "--steps", "4000"),
        *("--set", "protocol.eval_every_steps=1000", "--set", "protocol.eval_episodes=2"),
        *("--set", "protocol.checkpoint_every_steps=700"),
    ],
    "her-fetch-16-envs": [
        *("--agent", "her", "--explore", "param", "--env", "FetchReach-v4", "--steps", "4000"),
        *("--set", "protocol.eval_every_steps=1600", "--set", "protocol.eval_episodes=2"),
        *("--set", "protocol.checkpoint_every_steps=800"),
    ],
    "dqn-atari": [
        *("--agent", "dqn", "--explore", "param", "--env", "Breakout", "--env-kwarg", "fire=1"),
        *("--steps", "800", "--set", "agent.buffer_size=2000", "--set", "agent.learning_starts_steps=100"),
        *("--set", "protocol.eval_every_steps=0", "--set", "protocol.checkpoint_every_steps=200"),
    ],
}


def pnoise(*args: str, timeout: float = 240) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "pnoise_cli", *args], capture_output=True, text=True, timeout=timeout, cwd=ROOT
    )


class Beside:
    """A pnoise command in a child process while the test goes on: the uninterrupted reference
    run trains beside the one that is killed and resumed (each in its own database), so on two
    cores a fault test takes the time of one run instead of two. ``finish`` waits for it."""

    def __init__(self, *args: str) -> None:
        self.args = args
        self.child = subprocess.Popen(
            [sys.executable, "-m", "pnoise_cli", *args],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            cwd=ROOT,
            start_new_session=True,  # a sweep's workers too: one group, killed as one on failure
        )

    def finish(self, timeout: float = 240) -> subprocess.CompletedProcess[str]:
        try:
            out, err = self.child.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.kill()
            out, err = self.child.communicate()
        return subprocess.CompletedProcess(self.child.args, self.child.returncode, out, err)

    def __enter__(self) -> Beside:
        return self

    def __exit__(self, *exc: object) -> None:
        if self.child.poll() is None:  # the test failed before finish: leave no process behind
            self.kill()
            self.child.communicate()

    def kill(self) -> None:
        os.killpg(self.child.pid, signal.SIGKILL)


def episodes(db: Path) -> list[tuple]:
    return query(
        db, f'SELECT {EPISODE_COLUMNS} FROM episodes WHERE evaluation_id IS NULL ORDER BY phase, "index"'
    )


def age_heartbeat(db: Path, run_id: int) -> None:
    """As if the killed process had died two hours ago (stored as SQLAlchemy writes it: resume
    matches the heartbeat it read exactly)."""
    with open_database(str(db), create=False) as database, database.session(write=True) as session:
        run = session.get(Run, run_id)
        assert run is not None
        run.heartbeat -= timedelta(hours=2)


def kill_after_first_resume_point(db: Path, args: list[str], delay: float) -> int:
    """Train in a child process; SIGKILL it ``delay`` seconds after its first resume checkpoint
    is registered. Returns the step of the newest resume checkpoint at the kill."""
    child = subprocess.Popen(
        [sys.executable, "-m", "pnoise_cli", "train", *args, "--db", str(db), "-q"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        cwd=ROOT,
    )
    try:
        resume_rows = "SELECT count(*) FROM checkpoints WHERE kind = 'resume'"
        wait_for(lambda: query(db, resume_rows)[0][0] >= 1, 180, "no resume checkpoint", poll=0.02)
        time.sleep(delay)
        child.send_signal(signal.SIGKILL)
        child.communicate(timeout=30)
    finally:
        if child.poll() is None:
            child.kill()
            child.communicate()
    assert child.returncode == -signal.SIGKILL, "the run ended before the kill: give it a longer budget"
    ((step,),) = query(db, "SELECT max(step) FROM checkpoints WHERE kind = 'resume'")
    return int(step)


def resume_killed_run(db: Path) -> tuple[subprocess.CompletedProcess[str], str, bool]:
    """Run 1's heartbeat aged as if its process had died, then ``pnoise resume 1``. Returns the
    resume's result, the code version that made the run and whether ``--force`` was needed."""
    age_heartbeat(db, 1)
    ((made_by,),) = query(db, "SELECT code_version FROM runs")
    # Others may commit to this checkout meanwhile: then the resume needs --force (and says so).
    forced = made_by != code_version()
    resumed = pnoise("resume", "1", "--db", str(db), "-q", *(["--force"] if forced else []))
    return resumed, made_by, forced


@pytest.mark.parametrize("case", list(CASES))
def test_a_sigkilled_run_resumes_to_the_episodes_of_an_uninterrupted_one(tmp_path: Path, case: str) -> None:
    args = CASES[case]
    alone, killed = tmp_path / "alone.db", tmp_path / "killed.db"
    with Beside("train", *args, "--db", str(alone), "-q") as reference:
        delay = random.uniform(0.0, 1.5)
        step = kill_after_first_resume_point(killed, args, delay)
        assert query(killed, "SELECT status FROM runs") == [("running",)]
        resumed, made_by, forced = resume_killed_run(killed)
        result = reference.finish()
    assert result.returncode == 0, result.stderr
    assert resumed.returncode == 0, resumed.stderr
    assert resumed.stdout.strip() == "1"
    note = f"{case}: killed {delay:.2f} s after the first resume checkpoint, resumed from step {step}"
    assert episodes(killed) == episodes(alone), note
    assert episodes(alone), note
    assert query(killed, f"SELECT {OUTCOME_COLUMNS} FROM runs") == query(
        alone, f"SELECT {OUTCOME_COLUMNS} FROM runs"
    )
    # Same id, hash and code version; the resume is on record, and a finished run keeps no
    # resume checkpoint (it cannot be resumed), only its policy checkpoint.
    assert query(killed, "SELECT id, config_hash FROM runs") == query(
        alone, "SELECT id, config_hash FROM runs"
    )
    ((resumes, kept_version),) = query(killed, "SELECT resumes, code_version FROM runs")
    assert kept_version == made_by
    assert f'"step": {step}' in resumes and f'"forced": {str(forced).lower()}' in resumes, resumes
    assert query(killed, "SELECT kind FROM checkpoints WHERE kind = 'resume'") == []
    data = killed.with_name("killed-data") / "runs" / "1"
    assert not list(data.glob("resume-*")) and not list(data.glob(".*tmp-*"))


def kill_during_a_checkpoint_write(db: Path, args: list[str], folder: Path) -> Path:
    """Train in a child process; SIGKILL it while a resume checkpoint's temporary file exists
    in ``folder`` (after the first checkpoint is registered). Returns that file's path."""
    child = subprocess.Popen(
        [sys.executable, "-m", "pnoise_cli", "train", *args, "--db", str(db), "-q"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        cwd=ROOT,
    )
    caught: list[Path] = []
    try:
        resume_rows = "SELECT count(*) FROM checkpoints WHERE kind = 'resume'"
        wait_for(lambda: query(db, resume_rows)[0][0] >= 1, 180, "no resume checkpoint", poll=0.02)
        deadline = time.monotonic() + 120
        while not caught and child.poll() is None and time.monotonic() < deadline:
            caught = [p for p in folder.glob(".resume-*") if "tmp" in p.name]
            if caught:
                child.send_signal(signal.SIGKILL)
                break
            time.sleep(0.001)
        child.communicate(timeout=30)
    finally:
        if child.poll() is None:
            child.kill()
            child.communicate()
    assert caught, "no checkpoint write was caught in progress"
    assert child.returncode == -signal.SIGKILL
    return caught[0]


def test_a_kill_during_a_checkpoint_write_resumes_from_the_previous_one(tmp_path: Path) -> None:
    """A real SIGKILL while a resume checkpoint is being written (its temporary file exists: the
    Atari case's checkpoints hold the Nature CNN's networks and Adam state, tens of MB, so a
    write lasts long enough to be caught): the previous checkpoint is intact and the newest
    registered one, the run resumes from it to the uninterrupted run's episodes, and the
    half-written file is gone."""
    args = [*CASES["dqn-atari"][:-1], "protocol.checkpoint_every_steps=100"]
    alone, killed = tmp_path / "alone.db", tmp_path / "killed.db"
    folder = killed.with_name("killed-data") / "runs" / "1"
    with Beside("train", *args, "--db", str(alone), "-q") as reference:
        caught = kill_during_a_checkpoint_write(killed, args, folder)
        ((newest,),) = query(killed, "SELECT max(step) FROM checkpoints WHERE kind = 'resume'")
        in_progress = caught.name
        assert f"{newest:09d}" not in in_progress  # the write that was cut is not the registered one
        resumed, _, _ = resume_killed_run(killed)
        result = reference.finish()
    assert result.returncode == 0, result.stderr
    assert resumed.returncode == 0, resumed.stderr
    assert f'"step": {newest}' in query(killed, "SELECT resumes FROM runs")[0][0]
    assert episodes(killed) == episodes(alone), f"killed writing {in_progress}, resumed from step {newest}"
    assert not list(folder.glob(".*tmp-*")) and not list(folder.glob("resume-*"))
