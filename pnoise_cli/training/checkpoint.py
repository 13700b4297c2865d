"""Checkpoints: what a run saves to act again (``pnoise eval``) and its row in the database.

A checkpoint file exists only with its row: it is written to a temporary file, flushed to disk
(fsync), renamed into place, and only then registered; if writing or registering fails (a full
disk, a file-size limit, Ctrl-C) the file is removed again. A hard kill between the rename and
the row can still leave a file no row knows: ``pnoise verify`` lists such orphans, as it lists a
temporary file a kill left mid-write.
"""

from __future__ import annotations

import io
import os
from pathlib import Path
from typing import Any

import torch
from sqlalchemy import select

from pnoise_cli.agents.base import Agent
from pnoise_cli.config.run_config import RunConfig
from storage.db import Database
from storage.models import Checkpoint
from storage.run_store import RunStore

#: Temporary files are named after the checkpoint they become, with this prefix (hidden).
TEMPORARY_PREFIX = "."


def save_checkpoint(
    db: Database,
    store: RunStore,
    agent: Agent,
    explorer: Any,
    config: RunConfig,
    step: int,
    episode: int,
) -> None:
    """``runs/<id>/checkpoint-<step>.pt``: the agent's and explorer's state, the counters and the
    config, registered with the run (with its sha256)."""
    folder = db.ensure_data_dir() / "runs" / str(store.run_id)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"checkpoint-{step:09d}.pt"
    # Serialized in memory first: torch.save to a file that hits a full disk raises a bare
    # RuntimeError ("unexpected pos ..."), where our own write raises OSError with the errno.
    buffer = io.BytesIO()
    torch.save(
        {
            "agent": agent.state_dict(),
            "explorer": explorer.state_dict(),
            "global_step": step,
            "episode": episode,
            "config": config.to_dict(),
        },
        buffer,
    )
    write_durably(path, buffer.getbuffer())
    try:
        store.add_checkpoint(step=step, episode=episode, path=path)
    except BaseException:
        if not _registered(db, store.run_id, path):
            path.unlink(missing_ok=True)
        raise


def write_durably(path: Path, data: memoryview | bytes) -> None:
    """Write ``data`` to ``path`` so that ``path`` is either absent or complete: into a temporary
    file beside it, fsync, rename over ``path``, fsync the folder (so the rename itself survives
    a power cut). On any failure the temporary file is removed and ``path`` is untouched."""
    temporary = path.with_name(f"{TEMPORARY_PREFIX}{path.name}.tmp-{os.getpid()}")
    try:
        with temporary.open("wb") as f:
            try:
                f.write(data)
                f.flush()
                os.fsync(f.fileno())
            except OSError as exc:
                if exc.filename is not None:
                    raise
                # A failed write() names no file: name the one it was for, for the error line.
                raise OSError(exc.errno, exc.strerror, str(path)) from exc
        os.replace(temporary, path)
    except BaseException:
        temporary.unlink(missing_ok=True)
        raise
    _fsync_folder(path.parent)


def _fsync_folder(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return  # e.g. a platform without directory descriptors: the rename is done, if not durable
    try:
        os.fsync(fd)
    except OSError:
        pass  # some filesystems refuse fsync on a folder; the file itself is on disk
    finally:
        os.close(fd)


def _registered(db: Database, run_id: int, path: Path) -> bool:
    """Whether a checkpoint row of the run names ``path`` (the insert may have committed before an
    interrupt). If the database cannot even be read, the row is taken as absent: the write that
    just failed is what would have made it."""
    try:
        relative = path.absolute().relative_to(db.data_dir.absolute()).as_posix()
    except ValueError:
        relative = str(path.absolute())
    query = select(Checkpoint.id).where(Checkpoint.run_id == run_id, Checkpoint.path == relative).limit(1)
    try:
        with db.session() as session:
            return session.scalar(query) is not None
    except Exception:
        return False
