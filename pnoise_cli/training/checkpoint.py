"""Checkpoints and their rows in the database: the policy a run saves to act again (``pnoise
eval``, ``checkpoint-<step>.pt``) and the whole state it saves to continue (``pnoise resume``,
``resume-<step>.pt``, of which only the newest ``RESUME_POINTS_KEPT`` are kept).

A checkpoint file exists only with its row: it is written to a temporary file, flushed to disk
(fsync), renamed into place, and only then registered; if writing or registering fails (a full
disk, a file-size limit, Ctrl-C) the file is removed again. A hard kill between the rename and
the row can still leave a file no row knows: ``pnoise verify`` lists such orphans, as it lists a
temporary file a kill left mid-write (``pnoise resume`` deletes both kinds in the folder of the
run it resumes). A resume checkpoint replaces the older ones only once it is registered, so a
kill at any moment leaves the previous one intact and registered.
"""

from __future__ import annotations

import hashlib
import io
import os
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any, TypeVar

import numpy as np
import torch
from sqlalchemy import select

from pnoise_cli.agents.base import Agent
from pnoise_cli.config.run_config import RunConfig
from pnoise_cli.errors import UsageError
from storage.db import Database
from storage.models import Checkpoint
from storage.run_store import RunStore
from storage.verify import MISSING, check_file

T = TypeVar("T")

#: Temporary files are named after the checkpoint they become, with this prefix (hidden).
TEMPORARY_PREFIX = "."
#: Resume checkpoints kept per run: the newest only (an Atari one holds a 1M-frame replay, GBs).
RESUME_POINTS_KEPT = 1
RESUME_PREFIX = "resume-"
#: numpy arrays at least this large go into a resume file as tensors: torch writes a tensor's
#: bytes straight from its memory into the file, where a pickled array would be copied whole into
#: memory (twice) first. Smaller ones stay arrays (a tensor record costs a zip entry).
ARRAY_AS_TENSOR_BYTES = 1 << 16
_ARRAY_KEY = "__pnoise_ndarray__"


def run_folder(db: Database, run_id: int) -> Path:
    folder = db.ensure_data_dir() / "runs" / str(run_id)
    folder.mkdir(parents=True, exist_ok=True)
    return folder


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
    path = run_folder(db, store.run_id) / f"checkpoint-{step:09d}.pt"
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


def save_resume_point(db: Database, store: RunStore, state: dict[str, Any], step: int, episode: int) -> Path:
    """``runs/<id>/resume-<step>.pt``: ``state`` (everything the run needs to continue, see
    ``Trainer.resume_state``), written straight into the file (no copy of a GB replay in memory),
    registered with its sha256 together with every buffered row; then the older resume files
    are deleted."""
    folder = run_folder(db, store.run_id)
    path = folder / f"{RESUME_PREFIX}{step:09d}.pt"
    sha256 = write_durably_with(path, lambda f: _save_streamed(state, f, path))
    try:
        dropped = store.add_resume_point(
            step=step, episode=episode, path=path, sha256=sha256, keep=RESUME_POINTS_KEPT
        )
    except BaseException:
        if not _registered(db, store.run_id, path):
            path.unlink(missing_ok=True)
        raise
    for relative in dropped:
        old = db.data_dir / relative
        if old.resolve() != path.resolve():  # the same step written again replaced it already
            old.unlink(missing_ok=True)
    return path


def load_resume_point(path: Path) -> dict[str, Any]:
    """The state ``save_resume_point`` wrote (the caller checked the file's sha256)."""
    # weights_only=False: the file holds numpy generator states and explorer objects' fields,
    # not only tensors; it is this run's own file, checked against the sha256 its row stores.
    state = torch.load(path, map_location=None, weights_only=False)
    return _arrays_back(state)


class _HashingWriter:
    """The file torch.save writes into: hashes what passes (the sha256 the row stores, without
    reading a GB file again) and keeps the OSError of a failed write, which torch turns into a
    bare RuntimeError ("unexpected pos ...") that says nothing of a full disk."""

    def __init__(self, f: IO[bytes]) -> None:
        self.f = f
        self.digest = hashlib.sha256()
        self.error: OSError | None = None

    def write(self, data: Any) -> int:
        try:
            written = self.f.write(data)
        except OSError as exc:
            self.error = exc
            raise
        self.digest.update(data)
        return written

    def flush(self) -> None:
        self.f.flush()


def _save_streamed(state: dict[str, Any], f: IO[bytes], path: Path) -> str:
    writer = _HashingWriter(f)
    try:
        torch.save(_arrays_as_tensors(state), writer)  # type: ignore[arg-type]
    except (RuntimeError, OSError):
        # torch passes the write's OSError on, or turns it into a RuntimeError (versions differ).
        if writer.error is None:
            raise
        error = writer.error
        raise OSError(error.errno, error.strerror, str(path)) from error
    return writer.digest.hexdigest()


def _arrays_as_tensors(value: Any) -> Any:
    """``value`` with every large numeric numpy array wrapped as a tensor sharing its memory."""
    if isinstance(value, np.ndarray) and value.nbytes >= ARRAY_AS_TENSOR_BYTES and value.dtype.kind in "biuf":
        array = value if all(s >= 0 for s in value.strides) else np.ascontiguousarray(value)
        return {_ARRAY_KEY: torch.from_numpy(array)}
    if isinstance(value, dict):
        return {key: _arrays_as_tensors(item) for key, item in value.items()}
    if isinstance(value, list):
        return [_arrays_as_tensors(item) for item in value]
    if isinstance(value, tuple) and type(value) is tuple:
        return tuple(_arrays_as_tensors(item) for item in value)
    return value


def _arrays_back(value: Any) -> Any:
    if isinstance(value, dict):
        if set(value) == {_ARRAY_KEY}:
            return value[_ARRAY_KEY].numpy()
        return {key: _arrays_back(item) for key, item in value.items()}
    if isinstance(value, list):
        return [_arrays_back(item) for item in value]
    if isinstance(value, tuple) and type(value) is tuple:
        return tuple(_arrays_back(item) for item in value)
    return value


def checked_checkpoint_file(
    db: Database, run_id: int, checkpoint: Checkpoint, what: str = "checkpoint file"
) -> Path:
    """The checkpoint's file, once its bytes match the sha256 its row stores: a truncated or
    overwritten file would otherwise reach torch.load and end in an UnpicklingError traceback.
    ``what`` names it in the error line (a policy checkpoint, a resume checkpoint)."""
    path = db.data_dir / checkpoint.path
    problem = check_file(path, checkpoint.sha256)
    if problem is None:
        return path
    if problem.kind == MISSING:
        raise UsageError(f"run {run_id}'s {what} {path} is missing; run `pnoise verify`")
    raise UsageError(f"run {run_id}'s {what} {path} is corrupt ({problem.detail}); run `pnoise verify`")


def write_durably(path: Path, data: memoryview | bytes) -> None:
    """Write ``data`` to ``path`` so that ``path`` is either absent or complete (see
    ``write_durably_with``)."""
    write_durably_with(path, lambda f: f.write(data))


def write_durably_with(path: Path, write: Callable[[IO[bytes]], T]) -> T:
    """Call ``write(file)`` so that ``path`` is either absent or complete: into a temporary file
    beside it, fsync, rename over ``path``, fsync the folder (so the rename itself survives a
    power cut). On any failure the temporary file is removed and ``path`` is untouched. Returns
    what ``write`` returned."""
    temporary = path.with_name(f"{TEMPORARY_PREFIX}{path.name}.tmp-{os.getpid()}")
    try:
        with temporary.open("wb") as f:
            try:
                result = write(f)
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
    return result


def is_leftover(name: str) -> bool:
    """A file name ``write_durably`` gives a temporary file (a kill mid-write leaves it)."""
    return name.startswith(TEMPORARY_PREFIX) and ".tmp-" in name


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
