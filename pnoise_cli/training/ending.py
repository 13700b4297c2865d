"""How a training run ends, whichever way it ends (``Trainer.run``, a population's member): what
it stores through its ``RunRecord`` (the pending rows, the final checkpoint, the 'last'
recording, the outcome), its envs closed, and what it reports (``TrainResult``)."""

from __future__ import annotations

import contextlib
from typing import Any, Protocol

import gymnasium as gym
from gymnasium.vector import AsyncVectorEnv, SyncVectorEnv

from pnoise_cli.registry import close_envs
from pnoise_cli.registry.solve import SolveRule
from pnoise_cli.registry.success import reports_success
from pnoise_cli.training.result import TrainResult
from pnoise_cli.training.run_record import RunRecord


class EndingRun(Protocol):
    """What the end of a run reads of it (``Trainer`` is one): named here, not imported from the
    loop, so that the loop imports this module and not the reverse."""

    envs: SyncVectorEnv | AsyncVectorEnv
    eval_env: gym.Env
    rule: SolveRule | None
    run_record: RunRecord
    global_step: int
    train_episodes: int
    final_eval_return: float | None
    final_eval_successes: tuple[int, int] | None

    @property
    def run_id(self) -> int: ...

    @property
    def solved(self) -> bool: ...

    @property
    def episodes_to_solve(self) -> int | None: ...

    def checkpoint(self) -> None: ...


def close(run: EndingRun, status: str, error: str | None, fault: BaseException | None = None) -> str:
    """Store what the run has, whatever the way it ended: pending rows, the final checkpoint,
    the 'last' recording, the outcome; returns the status stored.

    ``fault``: the exception that ended the loop, if one did (the caller re-raises it). Saving
    the final checkpoint or recording can fail as well (a full disk): the run is then marked
    failed with that error, which is raised. A fault that is a write without room raises
    ``StorageFull`` (one line) instead, once the outcome is stored or could not be."""
    try:
        end = run.run_record.end(status, error, lambda: outcome(run), lambda: final_checkpoint(run))
    finally:
        close_envs(run.envs, run.eval_env)
    return run.run_record.settle(end, fault)


def final_checkpoint(run: EndingRun) -> None:
    """Whatever it learned, even before its first episode ended; once per step."""
    if run.global_step and run.run_record.checkpointed_step != run.global_step:
        run.checkpoint()


def abandon(run: EndingRun) -> None:
    """Another process took the run over (fencing, ``RunTakenOver``): stop without storing
    anything, not even the end (the run is the new owner's); the file the refused write was to
    register is already removed (``RunStore._register``)."""
    with contextlib.suppress(Exception):
        close_envs(run.envs)
    with contextlib.suppress(Exception):
        close_envs(run.eval_env)


def outcome(run: EndingRun) -> dict[str, Any]:
    """The counters stored with the run's row (its end, each heartbeat, a resume's claim)."""
    return {
        "total_steps": run.global_step,
        "train_episodes": run.train_episodes,
        "solved": run.solved,
        "episodes_to_solve": run.episodes_to_solve,
        "final_eval_return": run.final_eval_return,
    }


def result_of(run: EndingRun, status: str) -> TrainResult:
    """What the run reports once ``status`` is stored."""
    return TrainResult(
        run_id=run.run_id,
        status=status,
        train_episodes=run.train_episodes,
        total_steps=run.global_step,
        solved=run.solved,
        episodes_to_solve=run.episodes_to_solve,
        final_eval_return=run.final_eval_return,
        final_eval_successes=run.final_eval_successes if reports_success(run.rule) else None,
    )
