"""Population members survive crashes (issues #12, #13): each member takes a single run's resume
checkpoints, so a killed or stopped population's members are resumed as single runs by
``pnoise resume``, or together as one population by the same sweep run again
(``population/resume.py``), and store exactly the episodes of their uninterrupted single runs."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
import torch

from pnoise_cli.population.population import Population
from pnoise_cli.population.resume import resumed_member
from pnoise_cli.registry import resolve_config
from pnoise_cli.signals import sigterm_as_interrupt
from pnoise_cli.training.loop import Trainer
from pnoise_cli.training.provenance import code_version
from pnoise_cli.training.resume import start_resumed
from storage.db import open_database
from tests.helpers import read_only_query as query
from tests.helpers import sigkill_group_once
from tests.test_resume_kill import EPISODE_COLUMNS, OUTCOME_COLUMNS, Beside, age_heartbeat, pnoise

ROOT = Path(__file__).resolve().parent.parent

DDPG_SWEEP = [
    *("--agent", "ddpg", "--explore", "param,gaussian", "--env", "SparseMountainCar-v0", "--seeds", "1"),
    *("--steps", "4000", "--set", "protocol.eval_every_steps=1000", "--set", "protocol.eval_episodes=2"),
    *("--set", "protocol.checkpoint_every_steps=700", "--set", "protocol.metrics_every_steps=200"),
]


def age_claims(db: Path) -> None:
    """The killed sweep's cell claims, as if its heartbeat thread had stopped two hours ago."""
    from datetime import timedelta

    from sqlalchemy import select

    from storage.models import Claim

    with open_database(str(db), create=False) as database, database.session(write=True) as session:
        for claim in session.scalars(select(Claim)):
            claim.heartbeat -= timedelta(hours=2)


def episodes_by_hash(db: Path, where: str = "") -> dict[str, list[tuple[Any, ...]]]:
    """Each run's training episodes by its config hash (``where``: an SQL condition on the runs)."""
    runs = query(db, f"SELECT id, config_hash FROM runs {'WHERE ' + where if where else ''}")
    return {
        config_hash: query(
            db,
            f"SELECT {EPISODE_COLUMNS} FROM episodes WHERE run_id = {run_id} AND evaluation_id IS NULL"
            ' ORDER BY phase, "index"',
        )
        for run_id, config_hash in runs
    }


def losses_by_hash(db: Path) -> dict[str, list[tuple[Any, ...]]]:
    """The losses each run stored (they depend on every parameter, where a sparse task's
    episodes may not: SparseMountainCar's returns are 0 until the goal is first reached)."""
    runs = query(db, "SELECT id, config_hash FROM runs")
    return {
        config_hash: query(
            db,
            f"SELECT key, step, value FROM metrics WHERE run_id = {run_id} AND key LIKE '%loss'"
            " ORDER BY key, step",
        )
        for run_id, config_hash in runs
    }


def outcomes_by_hash(db: Path) -> dict[str, tuple[Any, ...]]:
    return {row[0]: row[1:] for row in query(db, f"SELECT config_hash, {OUTCOME_COLUMNS} FROM runs")}


def test_a_sigkilled_population_sweep_resumes_each_member_to_its_single_run(tmp_path: Path) -> None:
    alone, killed = tmp_path / "alone.db", tmp_path / "killed.db"
    with Beside("sweep", *DDPG_SWEEP, "--db", str(alone)) as reference:
        steps = kill_and_resume_a_population_sweep(killed)
        result = reference.finish(timeout=400)
    assert result.returncode == 0, result.stderr
    mine, theirs = episodes_by_hash(killed), episodes_by_hash(alone)
    assert len(mine) == 2 and all(mine.values())
    assert mine == theirs, f"killed after the members' resume checkpoints at steps {steps}"
    losses = losses_by_hash(killed)
    assert all(len(rows) >= 30 for rows in losses.values()) and losses == losses_by_hash(alone)
    assert outcomes_by_hash(killed) == outcomes_by_hash(alone)


def kill_and_resume_a_population_sweep(killed: Path) -> dict[int, int]:
    """The DDPG sweep as one population of 2 in a child process group, SIGKILLed once both
    members are past their second resume checkpoint, then each member resumed as a single run.
    Returns each run's newest resume step at the kill."""
    # Both members past their second resume checkpoint (700 and 1400 env steps), then a kill of
    # every process of the sweep at once, as a machine that dies.
    steps = kill_a_population_sweep(killed, DDPG_SWEEP, 1400, size=2)
    made_by = query(killed, "SELECT DISTINCT code_version FROM runs")[0][0]
    forced = ["--force"] if made_by != code_version() else []
    age_claims(killed)
    for run_id in sorted(steps):
        age_heartbeat(killed, run_id)
        resumed = pnoise("resume", str(run_id), "--db", str(killed), "-q", *forced, timeout=400)
        assert resumed.returncode == 0, resumed.stderr
    return steps


def stop_after(count: int, step: Any) -> Any:
    """``Population.step`` that sends this process a real SIGTERM at its ``count``-th call."""
    calls = {"n": 0}

    def stepping(self: Population, running: list[Any]) -> list[Any]:
        calls["n"] += 1
        if calls["n"] == count:
            os.kill(os.getpid(), signal.SIGTERM)  # caught by the population's deferred stop
        return step(self, running)

    return stepping


@pytest.mark.parametrize("device", [None, "cpu"])
def test_a_stopped_population_saves_each_member_and_resumes_it_as_a_single_run(
    tmp_path: Path, device: str | None
) -> None:
    """SIGTERM at a step boundary (the population's deferred stop): every running member saves a
    resume checkpoint and ends interrupted; each then resumes, as a single run, to the episodes of
    its uninterrupted single run. Chain DQN and Bootstrapped DQN members (on two lengths: a
    member's replay is then a view of wider rows) and DDPG members; and the same with the CPU as
    the population's device (``population/placement.py``: the resume checkpoints are taken from the
    members' rows, brought up to date first)."""
    cases = [
        [
            resolve_config("dqn", explorer, "Chain-v0", {"n": n}, seed, {"protocol.episodes": 60})
            for seed, (explorer, n) in enumerate([("param", 10), ("eps-greedy", 13)])
        ],
        # Bootstrapped DQN: its replay's masks are rows of the population's too.
        [
            resolve_config("bootstrapped-dqn", "none", "Chain-v0", {"n": n}, seed, {"protocol.episodes": 60})
            for seed, n in enumerate([10, 12])
        ],
        [
            resolve_config(
                "ddpg",
                explorer,
                "SparseMountainCar-v0",
                {},
                seed,
                {"protocol.steps": 1500, "protocol.eval_every_steps": 500},
            )
            for seed, explorer in enumerate(["param", "ou"])
        ],
    ]
    for i, configs in enumerate(cases):
        with open_database(str(tmp_path / f"alone-{i}.db")) as db:
            for config in configs:
                Trainer(config, db, show_progress=False).run()
        path = tmp_path / f"stopped-{i}.db"
        with open_database(str(path)) as db:
            population = Population(configs, db, device=None if device is None else torch.device(device))
            stepping = stop_after(300, Population.step)
            # As the CLI's main() does, so the test does not depend on how pytest's own process
            # was started (a shell's background job starts with SIGINT ignored).
            sigterm_as_interrupt()

            handlers = {signum: signal.getsignal(signum) for signum in (signal.SIGINT, signal.SIGTERM)}
            with pytest.MonkeyPatch.context() as patch:
                patch.setattr(Population, "step", stepping)
                with pytest.raises(KeyboardInterrupt):
                    population.run()
            # A stopped run leaves the signals ignored (its process is ending); this one goes on.
            for signum, handler in handlers.items():
                signal.signal(signum, handler)
            ids = [m.run_id for m in population.members]
            assert query(path, "SELECT DISTINCT status FROM runs") == [("interrupted",)]
            assert query(path, "SELECT count(*) FROM checkpoints WHERE kind = 'resume'") == [(len(configs),)]
            for run_id in ids:
                start_resumed(db, run_id, show_progress=False).run()
        alone = tmp_path / f"alone-{i}.db"
        assert episodes_by_hash(path) == episodes_by_hash(alone)
        assert losses_by_hash(path) == losses_by_hash(alone)
        assert all(losses_by_hash(path).values())
        assert outcomes_by_hash(path) == outcomes_by_hash(alone)


class ResumingPopulation(Population):
    """A population whose members at ``runs``' positions resume those runs (as the sweep's does,
    without claims); the notes the sweep would print, by position."""

    def __init__(self, configs: list[Any], db: Any, runs: dict[int, int], **kwargs: Any) -> None:
        self.runs = runs
        self.notes: dict[int, str] = {}
        super().__init__(configs, db, **kwargs)

    def create_member(self, config: Any, position: int, tag: Any, population: dict[str, Any]) -> Any:
        if position in self.runs:
            member, self.notes[position] = resumed_member(self.db, self.runs[position], position, population)
            if member is not None:
                return member
        return super().create_member(config, position, tag, population)


def stop_population(path: Path, configs: list[Any], count: int) -> list[int]:
    """Train ``configs`` as one population in this process, SIGTERMed at its ``count``-th step:
    every member saves its resume checkpoint and ends interrupted. Returns the run ids."""
    with open_database(str(path)) as db:
        population = Population(configs, db)
        sigterm_as_interrupt()
        handlers = {signum: signal.getsignal(signum) for signum in (signal.SIGINT, signal.SIGTERM)}
        with pytest.MonkeyPatch.context() as patch:
            patch.setattr(Population, "step", stop_after(count, Population.step))
            with pytest.raises(KeyboardInterrupt):
                population.run()
        for signum, handler in handlers.items():
            signal.signal(signum, handler)
        return [m.run_id for m in population.members]


def test_stopped_members_resume_together_as_one_population_beside_a_fresh_member(tmp_path: Path) -> None:
    """Each case's first two members stopped at step 300, then resumed as one population with a
    third, fresh, member (``population/resume.py``): every member stores its uninterrupted single
    run's episodes and losses; the resumed ones keep their run ids and say so. Chain DQN (two
    lengths: a resumed member's replay becomes a view of wider rows than it had), Bootstrapped
    DQN, and DDPG with parameter noise and OU."""
    cases = [
        [
            resolve_config("dqn", explorer, "Chain-v0", {"n": n}, seed, {"protocol.episodes": 60})
            for seed, (explorer, n) in enumerate([("param", 10), ("eps-greedy", 13), ("none", 14)])
        ],
        [
            resolve_config("bootstrapped-dqn", "none", "Chain-v0", {"n": n}, seed, {"protocol.episodes": 60})
            for seed, n in enumerate([10, 12, 11])
        ],
        [
            resolve_config(
                "ddpg",
                explorer,
                "SparseMountainCar-v0",
                {},
                seed,
                {"protocol.steps": 1500, "protocol.eval_every_steps": 500},
            )
            for seed, explorer in enumerate(["param", "ou", "gaussian"])
        ],
    ]
    for i, configs in enumerate(cases):
        alone = tmp_path / f"alone-{i}.db"
        with open_database(str(alone)) as db:
            for config in configs:
                Trainer(config, db, show_progress=False).run()
        path = tmp_path / f"stopped-{i}.db"
        ids = stop_population(path, configs[:2], 300)
        steps = dict(query(path, "SELECT run_id, step FROM checkpoints WHERE kind = 'resume'"))
        assert sorted(steps) == ids and all(step >= 300 for step in steps.values())
        with open_database(str(path)) as db:
            population = ResumingPopulation(configs, db, dict(enumerate(ids)))
            assert [m.run_id for m in population.members[:2]] == ids
            results = population.run()
        assert [r.status for r in results] == ["finished"] * 3
        assert population.notes == {p: f"resumed run {ids[p]} from step {steps[ids[p]]}" for p in (0, 1)}
        assert episodes_by_hash(path) == episodes_by_hash(alone)
        assert losses_by_hash(path) == losses_by_hash(alone) and all(losses_by_hash(path).values())
        assert outcomes_by_hash(path) == outcomes_by_hash(alone)
        resumes = [json.loads(r) for (r,) in query(path, "SELECT resumes FROM runs ORDER BY id")[:2]]
        assert [r[-1]["population"] for r in resumes] == [
            {"size": 3, "index": 0, "first_run": None},
            {"size": 3, "index": 1, "first_run": ids[0]},
        ]


CHAIN_SWEEP = [
    *("--agent", "dqn", "--explore", "param,eps-greedy,none", "--env", "Chain-v0", "--env-kwarg", "n=10"),
    *("--seeds", "1", "--episodes", "700", "--set", "protocol.stop_when_solved=false"),
    *("--set", "protocol.checkpoint_every_steps=500"),
]


def finished_episodes(db: Path) -> dict[str, list[tuple[Any, ...]]]:
    """``episodes_by_hash`` of the finished runs only (a cell started over has a failed run too)."""
    return episodes_by_hash(db, "status = 'finished'")


def kill_a_population_sweep(db: Path, args: list[str], at_step: int, size: int = 3) -> dict[int, int]:
    """``pnoise sweep args --population size`` SIGKILLed, every process of it at once (one process
    group), once each of its ``size`` members has a resume checkpoint at ``at_step`` or later; each
    run's newest resume step."""
    child = subprocess.Popen(
        [sys.executable, "-m", "pnoise_cli", "sweep", *args, "--population", str(size), "--db", str(db)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        cwd=ROOT,
        start_new_session=True,
    )
    every = f"SELECT count(DISTINCT run_id) FROM checkpoints WHERE kind = 'resume' AND step >= {at_step}"
    sigkill_group_once(child, lambda: query(db, every)[0][0] == size, 300, "no resume checkpoints")
    assert child.returncode == -signal.SIGKILL, "the sweep ended before the kill: give it a longer budget"
    assert query(db, "SELECT DISTINCT status FROM runs") == [("running",)]
    return dict(query(db, "SELECT run_id, max(step) FROM checkpoints WHERE kind = 'resume' GROUP BY run_id"))


def test_a_sigkilled_population_sweep_run_again_resumes_its_members_as_one_population(tmp_path: Path) -> None:
    """The same sweep run again after a SIGKILL resumes the killed members together, in one
    population, on their runs (same ids), each to the episodes of its cell trained alone; a member
    whose resume checkpoint is damaged starts over as a fresh member of that population. Run with
    ``--restart`` instead, every cell starts over."""
    alone, killed = tmp_path / "alone.db", tmp_path / "killed.db"
    with Beside("sweep", *CHAIN_SWEEP, "--db", str(alone)) as reference:
        steps = kill_a_population_sweep(killed, CHAIN_SWEEP, 1000)
        first, second, third = sorted(steps)
        copy = tmp_path / "copy.db"
        for part in tmp_path.glob("killed.db*"):  # with its write-ahead log
            shutil.copy(part, tmp_path / part.name.replace("killed", "copy"))
        shutil.copytree(tmp_path / "killed-data", tmp_path / "copy-data")
        ((damaged,),) = query(
            killed, f"SELECT path FROM checkpoints WHERE kind = 'resume' AND run_id = {third}"
        )
        (tmp_path / "killed-data" / damaged).write_bytes(b"not a checkpoint")
        again = pnoise("sweep", *CHAIN_SWEEP, "--population", "3", "--db", str(killed), timeout=400)
        restarted = pnoise(
            "sweep", *CHAIN_SWEEP, "--population", "3", "--restart", "--db", str(copy), timeout=400
        )
        result = reference.finish(timeout=400)
    assert result.returncode == 0, result.stderr
    assert again.returncode == 0, again.stderr
    said = again.stdout + again.stderr  # (the cells' lines go to stderr)
    for run_id in (first, second):
        assert f"resumed run {run_id} from step {steps[run_id]}" in said, said
    assert f"started over: run {third} could not be resumed" in said, said
    rows = query(killed, "SELECT id, status, resumes, package_versions, ended FROM runs ORDER BY id")
    assert [(r[0], r[1]) for r in rows] == [
        (first, "finished"),
        (second, "finished"),
        (third, "failed"),
        (4, "finished"),
    ]
    # One population: the resumed members' resume entries and the fresh member's row say so (3
    # members, the first resumed run first), and both resumed before either ended.
    entries = [json.loads(rows[k][2])[-1] for k in (0, 1)]
    assert [e["population"] for e in entries] == [
        {"size": 3, "index": 0, "first_run": None},
        {"size": 3, "index": 1, "first_run": first},
    ]
    fresh = json.loads(rows[3][3])["population"]
    assert (fresh["size"], fresh["index"], fresh["first_run"]) == (3, 2, first)
    assert max(e["at"] for e in entries) <= min(str(rows[k][4]).replace(" ", "T") for k in (0, 1))
    assert finished_episodes(killed) == finished_episodes(alone)
    assert len(finished_episodes(killed)) == 3 and all(finished_episodes(killed).values())
    # --restart: three new runs from step 0, nothing resumed; the killed runs stay as they were.
    assert restarted.returncode == 0, restarted.stderr
    assert "resumed" not in restarted.stdout + restarted.stderr, restarted.stderr
    statuses = query(copy, "SELECT id, status, resumes FROM runs ORDER BY id")
    assert [s[1] for s in statuses] == ["failed"] * 3 + ["finished"] * 3
    assert all(s[2] is None for s in statuses)
    assert finished_episodes(copy) == finished_episodes(alone)


def test_a_single_runs_resume_checkpoint_resumes_it_as_a_member(tmp_path: Path) -> None:
    """A cell stopped as a single run (a sweep without ``--population``) resumes as a member of
    a population run next: its agent is given the population's hook back (the single run saved
    it without one), and it stores its uninterrupted run's episodes, as does its fresh partner."""
    configs = [
        resolve_config("dqn", explorer, "Chain-v0", {"n": n}, seed, {"protocol.episodes": 60})
        for seed, (explorer, n) in enumerate([("param", 10), ("eps-greedy", 12)])
    ]
    alone = tmp_path / "alone.db"
    with open_database(str(alone)) as db:
        for config in configs:
            Trainer(config, db, show_progress=False).run()
    path = tmp_path / "stopped.db"
    with open_database(str(path)) as db:
        # The first stopped at step 400; the second at its very last boundary (a stop saves a
        # resume checkpoint even with no budget left): resumed, it ends finished at once.
        stopped = [stop_single_run(db, configs[0], lambda t: t.global_step >= 400)]
        stopped.append(stop_single_run(db, configs[1], lambda t: not t.budget_left()))
        assert stopped[0].budget_left() and not stopped[1].budget_left()
        population = ResumingPopulation(configs, db, {0: stopped[0].run_id, 1: stopped[1].run_id})
        assert all(m.agent.deferred is m.hook for m in population.members)
        results = population.run()
    assert [r.status for r in results] == ["finished"] * 2
    assert population.notes == {
        p: f"resumed run {t.run_id} from step {t.global_step}" for p, t in enumerate(stopped)
    }
    assert episodes_by_hash(path) == episodes_by_hash(alone)
    assert losses_by_hash(path) == losses_by_hash(alone)
    assert outcomes_by_hash(path) == outcomes_by_hash(alone)


def stop_single_run(db: Any, config: Any, when: Any) -> Trainer:
    """``config`` trained as a single run, stopped (as by a signal) at the first boundary where
    ``when(trainer)`` holds."""
    trainer = Trainer(config, db, show_progress=False)
    at_boundary = trainer.at_boundary

    def stop_there(obs: Any) -> None:
        trainer.stop.requested = when(trainer)
        at_boundary(obs)

    trainer.at_boundary = stop_there  # type: ignore[method-assign]
    handlers = {signum: signal.getsignal(signum) for signum in (signal.SIGINT, signal.SIGTERM)}
    with pytest.raises(KeyboardInterrupt):
        trainer.run()
    for signum, handler in handlers.items():
        signal.signal(signum, handler)
    return trainer
