"""Helpers the tests share: runs inserted by hand into a real SQLite database, for the tests of
what reads them back (compare, aggregate, report: each test sets the columns its arithmetic
needs, the rest are filler), and reading a database a child process writes (the fault, sweep
and resume tests)."""

from __future__ import annotations

import os
import signal
import sqlite3
import subprocess
import time
from collections.abc import Callable, Mapping
from itertools import count
from pathlib import Path
from typing import Any

from sqlalchemy.orm import Session

from pnoise_cli.config.run_config import setting_hash_of
from storage.models import Run

# Every run its own seed, so that no two share a config hash.
_seeds = count()


def env_key_of(env_id: str, kwargs: Mapping[str, Any]) -> str:
    """The key the registry gives the env: ``Chain-v0(n=10)``, or the bare id without kwargs."""
    return env_id + ("(" + ",".join(f"{k}={v}" for k, v in sorted(kwargs.items())) + ")" if kwargs else "")


def add_run(
    session: Session,
    *,
    env_id: str = "Chain-v0",
    n: int | None = 10,
    family: str = "chain",
    agent: str = "dqn",
    explorer: str = "param",
    final: float | None = 12.0,
    code_version: str = "v1",
    status: str = "finished",
    config: Mapping[str, Any] | None = None,
    **columns: Any,
) -> Run:
    """A run row of ``env_id`` (a chain of ``n`` states; ``n=None``: no env kwargs) whose final
    evaluation return is ``final``. The stored config has the env and the seed plus ``config``;
    ``columns`` are further Run columns (tag, train_episodes, solved, ...)."""
    kwargs = {"n": n} if n is not None else {}
    seed = next(_seeds)
    stored = {"env": {"id": env_id, "kwargs": kwargs}, "seed": seed, **(config or {})}
    run = Run(
        agent=agent,
        explorer=explorer,
        env_id=env_id,
        env_family=family,
        env_kwargs=kwargs,
        env_key=env_key_of(env_id, kwargs),
        seed=seed,
        config=stored,
        config_hash=f"{seed:064d}",
        setting_hash=setting_hash_of(stored),
        status=status,
        code_version=code_version,
        host="test",
        final_eval_return=final,
        **columns,
    )
    session.add(run)
    session.flush()
    return run


def read_only_query(db: Path, sql: str) -> list[tuple]:
    """``sql``'s rows, read through a read-only connection (the test never writes the file a
    child process is writing)."""
    conn = sqlite3.connect(f"{db.as_uri()}?mode=ro", uri=True)
    try:
        return conn.execute(sql).fetchall()
    finally:
        conn.close()


def wait_for(condition: Callable[[], bool], timeout: float, what: str, poll: float = 0.05) -> None:
    """Poll ``condition`` every ``poll`` seconds until it holds; AssertionError "``what`` within
    ``timeout`` s" if it never does. An OperationalError counts as "not yet": the file may exist
    before its tables do, or a writer may hold the lock."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            if condition():
                return
        except sqlite3.OperationalError:
            pass
        time.sleep(poll)
    raise AssertionError(f"{what} within {timeout} s")


def sigkill_group_once(
    child: subprocess.Popen, condition: Callable[[], bool], timeout: float, what: str
) -> None:
    """SIGKILL ``child``'s whole process group (started with ``start_new_session``) once
    ``condition`` holds (``wait_for``), and reap it; the group is killed on any failure too, so
    no sweep outlives its test."""
    try:
        wait_for(condition, timeout, what, poll=0.02)
        os.killpg(child.pid, signal.SIGKILL)
        child.communicate(timeout=30)
    finally:
        if child.poll() is None:
            os.killpg(child.pid, signal.SIGKILL)
            child.communicate()
