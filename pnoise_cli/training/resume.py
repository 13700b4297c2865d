"""`pnoise resume`: continue a stopped run from its newest resume checkpoint, as if it had never
stopped.

A run may be resumed when it is interrupted or failed, or still "running" with a heartbeat as
stale as `pnoise reap` requires (its process is gone). Everything is checked before anything is
written: the run, its resume checkpoint (registered, present, its sha256 as stored, loadable),
the code version (another one only with ``force``), and the state restores into a Trainer
rebuilt from the run's stored config. Only then, in one transaction, the run is marked running
again and what it stored after the checkpoint is removed (``storage.reopen.reopen_run``);
the loop then goes on from the checkpoint's step without resetting its envs, keeping the run's
id, config hash and code version. A refusal is one line (``UsageError``) and changes nothing.
"""

from __future__ import annotations

import contextlib
import pickle
import zipfile
from dataclasses import dataclass
from datetime import timedelta
from pathlib import Path
from typing import Any, TypeVar

from pnoise_cli.checkpoint import (
    RESUME_PREFIX,
    checked_checkpoint_file,
    is_leftover,
    load_resume_point,
)
from pnoise_cli.config.run_config import RunConfig, hash_as_stored
from pnoise_cli.episodes.record_policy import RecordPolicy
from pnoise_cli.errors import UsageError
from pnoise_cli.registry import config_from_dict
from pnoise_cli.training import ending, provenance
from pnoise_cli.training.loop import Trainer
from pnoise_cli.training.resume_state import RESUME_FORMAT
from storage.db import Database
from storage.heartbeat import DEFAULT_OLDER_THAN_MINUTES
from storage.models import Checkpoint, Run
from storage.owner import Liveness, liveness
from storage.reap import cutoff_before, format_utc, stale_runs
from storage.reopen import ResumeClaim, ResumeConflict, reopen_run
from storage.run_queries import get_run, latest_checkpoint
from storage.run_store import RunStore

RESUMABLE = ("interrupted", "failed")


@dataclass
class ResumePlan:
    """A run found resumable, with its checkpoint's state loaded."""

    run: Run
    checkpoint: Checkpoint
    config: RunConfig
    state: dict[str, Any]
    code_version: str

    @property
    def forced(self) -> bool:
        """Resumed by other code than the run's own (``force``)."""
        return self.code_version != self.run.code_version


def plan_resume(
    db: Database, run_id: int, *, force: bool = False, older_than_minutes: float = DEFAULT_OLDER_THAN_MINUTES
) -> ResumePlan:
    """Check that run ``run_id`` can be resumed and load its newest resume checkpoint; raises a
    one-line ``UsageError`` saying why not. Reads only."""
    run = get_run(db, run_id)
    if run is None:
        raise UsageError(f"no run with id {run_id} in {db.url}")
    check_status(db, run, older_than_minutes)
    checkpoint = latest_checkpoint(db, run_id, "resume")
    if checkpoint is None:
        raise UsageError(
            f"run {run_id} ({run.status}) has no resume checkpoint: it stopped before its first one"
            " (every protocol.checkpoint_every_steps env steps, and when stopped by Ctrl-C or SIGTERM)"
        )
    code_version = provenance.code_version()
    if code_version != run.code_version and not force:
        raise UsageError(
            f"run {run_id} was made by code {run.code_version}, this is code {code_version}: its"
            " results would mix two versions; --force resumes it anyway (and stores that it did)"
        )
    path = checked_checkpoint_file(db, run_id, checkpoint, what="resume checkpoint")
    config = config_from_dict(run.config)
    # With the settings its config has since lost at the values the run stored: they were never
    # read, so the run goes on as it ran whatever they were (run_config.REMOVED_LATER).
    if hash_as_stored(config, run.config) != run.config_hash and not force:
        raise UsageError(
            f"run {run_id}'s stored config no longer resolves to its config hash with this code"
            " (a setting's default changed?); --force resumes it anyway"
        )
    state = load_state(run_id, path, checkpoint.step)
    return ResumePlan(run, checkpoint, config, state, code_version)


def check_status(db: Database, run: Run, older_than_minutes: float) -> None:
    """Interrupted, failed, or running with its process gone: dead on this host (asked at once),
    or, on another host, with a heartbeat older than reap's threshold. A run whose process is
    alive on this host is refused however silent it is: a paused process continues any moment
    (and fencing would stop it then, but a run someone is still running is not gone)."""
    if run.status in RESUMABLE:
        return
    if run.status == "finished":
        raise UsageError(f"run {run.id} finished: there is nothing to resume")
    state = liveness(run.owner_host, run.owner_pid, run.owner_started)
    if state in (Liveness.ALIVE, Liveness.PAUSED):
        how = "paused (stopped by a signal)" if state is Liveness.PAUSED else "alive"
        raise UsageError(
            f"run {run.id} is running in process {run.owner_pid} on this host, which is {how}:"
            f" stop it first (kill {run.owner_pid}); a paused process may continue at any moment"
        )
    cutoff = cutoff_before(timedelta(minutes=older_than_minutes))
    if not any(stale.id == run.id for stale in stale_runs(db, cutoff)):
        raise UsageError(
            f"run {run.id} is running (last heartbeat {format_utc(run.heartbeat)}, or its sweep claim"
            f" is alive): only a run whose heartbeat is older than {older_than_minutes:g} minutes"
            " counts as gone (--older-than)"
        )


def load_state(run_id: int, path: Path, step: int) -> dict[str, Any]:
    """The checkpoint's state: a file whose sha256 matched can still fail to load (another
    torch), and that is one line too."""
    try:
        state = load_resume_point(path)
    except (pickle.UnpicklingError, EOFError, RuntimeError, ValueError, OSError, zipfile.BadZipFile) as exc:
        reason = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise UsageError(f"cannot load run {run_id}'s resume checkpoint {path}: {reason}") from exc
    if not isinstance(state, dict) or state.get("format") != RESUME_FORMAT or state.get("step") != step:
        raise UsageError(f"run {run_id}'s resume checkpoint {path} is not a resume state of step {step}")
    return state


def resumed_trainer(db: Database, plan: ResumePlan, *, show_progress: bool) -> Trainer:
    """The run's Trainer rebuilt from its stored config on its existing row, in the checkpoint's
    state; the database is not changed yet."""
    state = plan.state
    record = RecordPolicy(**state["record"])
    trainer = Trainer(
        plan.config,
        db,
        record=record,
        record_frames=bool(state["record_frames"]),
        show_progress=show_progress,
        # The epoch reopen_run gives the run: this store writes nothing before it succeeded.
        store=RunStore(db, plan.run.id, epoch=plan.run.epoch + 1),
    )
    return restored(trainer, plan)


T = TypeVar("T", bound=Trainer)


def restored(trainer: T, plan: ResumePlan) -> T:
    """``trainer``, freshly built from the run's stored config (a single run's, or a population
    member's), put in the checkpoint's state; a state that does not fit is one line, and the
    trainer's envs are closed."""
    try:
        trainer.restore_state(plan.state)
    except Exception as exc:
        with contextlib.suppress(Exception):
            trainer.envs.close()
            trainer.eval_env.close()
        raise UsageError(
            f"cannot restore run {plan.run.id} from {plan.checkpoint.path}: {type(exc).__name__}: {exc}"
        ) from exc
    plan.state.clear()  # restored: a GB replay need not stay in memory twice
    return trainer


def reopen(db: Database, plan: ResumePlan, trainer: Trainer, extra: dict[str, Any] | None = None) -> None:
    """Mark the run running from the checkpoint (one transaction, see ``reopen_run``), then delete
    the files of the rows removed and what dead writers left in the run's folder. ``extra``: more
    to say in the run's ``resumes`` entry (the population a member resumed in)."""
    run = plan.run
    claim = ResumeClaim(
        status=run.status,
        heartbeat=run.heartbeat,
        epoch=run.epoch,
        step=plan.checkpoint.step,
        progress=ending.outcome(trainer),
        entry={
            "step": plan.checkpoint.step,
            "from_status": run.status,
            "host": provenance.host(),
            "code_version": plan.code_version,
            "forced": plan.forced,
            **(extra or {}),
        },
    )
    try:
        removed = reopen_run(db, run.id, claim, keep_recording=trainer.record.wants)
    except ResumeConflict as exc:
        with contextlib.suppress(Exception):
            trainer.envs.close()
            trainer.eval_env.close()
        raise UsageError(str(exc)) from None
    for relative in removed:
        (db.data_dir / relative).unlink(missing_ok=True)
    remove_leftovers(db, run.id, keep=db.data_dir / plan.checkpoint.path)


def remove_leftovers(db: Database, run_id: int, keep: Path) -> None:
    """Temporary files of writes a kill cut short, and resume files that never got their row (a
    kill between rename and registration), in the run's folder: nobody else writes there now."""
    folder = db.data_dir / "runs" / str(run_id)
    if not folder.is_dir():
        return
    for path in folder.iterdir():
        stray = path.name.startswith(RESUME_PREFIX) and path.resolve() != keep.resolve()
        if is_leftover(path.name) or stray:
            path.unlink(missing_ok=True)


def start_resumed(
    db: Database,
    run_id: int,
    *,
    force: bool = False,
    older_than_minutes: float = DEFAULT_OLDER_THAN_MINUTES,
    show_progress: bool = True,
) -> Trainer:
    """The resumed run's Trainer, its row marked running again; ``run()`` trains it on."""
    plan = plan_resume(db, run_id, force=force, older_than_minutes=older_than_minutes)
    trainer = resumed_trainer(db, plan, show_progress=show_progress)
    reopen(db, plan, trainer)
    return trainer
