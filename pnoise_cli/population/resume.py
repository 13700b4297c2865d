"""A stopped run resumed as a population's member (`pnoise sweep --population K` run again after
a crash): the checks and the restore of `pnoise resume` (``training.resume``), with the member
built in place of the single run's Trainer, on the run's existing row.

A member's resume checkpoint is a single run's (``MemberTrainer.save_resume_point``), and a
member's state is its single run's, so a checkpoint either wrote restores into either; the
member then goes on from its restored observation and episode in progress
(``MemberTrainer.begin``), and stores what its single uninterrupted run stores. The population
builds its learner once every member is restored (it batches views of their parameters)."""

from __future__ import annotations

from typing import Any

from pnoise_cli.episodes.record_policy import RecordPolicy
from pnoise_cli.errors import UsageError
from pnoise_cli.population.member import MemberTrainer
from pnoise_cli.training.resume import ResumePlan, plan_resume, reopen, restored
from storage.db import Database
from storage.run_store import RunStore


def resumed_member(
    db: Database, run_id: int, position: int, population: dict[str, Any]
) -> tuple[MemberTrainer | None, str]:
    """Run ``run_id`` as the member at ``position``, in its resume checkpoint's state, its row
    marked running again (linked to the sweep's claim set with ``claim_for_next_run``); with the
    note for the sweep's line. (None, why) when it cannot be resumed: nothing was changed, and
    the cell starts over as a fresh member."""
    try:
        plan = plan_resume(db, run_id)
        member = restored_member(db, plan, position)
        reopen(db, plan, member, extra={"population": population_entry(population)})
    except UsageError as exc:
        return None, f"started over: run {run_id} could not be resumed: {exc}"
    return member, f"resumed run {run_id} from step {member.global_step}"


def restored_member(db: Database, plan: ResumePlan, position: int) -> MemberTrainer:
    """``training.resume.resumed_trainer`` for a member: built from the run's stored config on its
    row (at the epoch ``reopen`` gives it: it writes nothing before that succeeded), restored."""
    state = plan.state
    member = MemberTrainer(
        plan.config,
        db,
        RunStore(db, plan.run.id, epoch=plan.run.epoch + 1),
        position,
        record=RecordPolicy(**state["record"]),
        record_frames=bool(state["record_frames"]),
    )
    return restored(member, plan)


def population_entry(population: dict[str, Any]) -> dict[str, Any]:
    """What the run's ``resumes`` entry says of the population it resumed in: its size, the
    member's place, and its first member's run (None: this one)."""
    return {key: population[key] for key in ("size", "index", "first_run")}
