"""Time-paced resume checkpoints (``protocol.checkpoint_every_minutes``): due once that much wall
time has passed since the newest one (or the run's start), whatever the step count; one clock for
a population's members, so they take them at one step boundary; left out of the config hash; and
a run resumed from one stores exactly what the uninterrupted run stores.

The clock is ``checkpoint_pacing.now``: the tests replace it by one that moves on a fixed amount
at every reading, so "a minute" passes after a known number of step boundaries."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pyarrow.parquet as pq
import pytest

from pnoise_cli.config.run_config import ProtocolConfig, hash_as_stored, hash_config
from pnoise_cli.errors import UsageError
from pnoise_cli.population.population import Population
from pnoise_cli.registry import config_from_dict, resolve_config
from pnoise_cli.training import checkpoint_pacing
from pnoise_cli.training.checkpoint_pacing import CheckpointPacing, ResumeClock
from pnoise_cli.training.loop import Trainer
from pnoise_cli.training.run_record import RunRecord
from storage.db import open_database
from tests.test_resume import RECORD, episodes, query, recordings, resume_in_process, train_alone
from tests.test_unused_settings import OLD_DQN, OLD_DQN_HASH

ROOT = Path(__file__).resolve().parent.parent


class FakeClock:
    """``checkpoint_pacing.now``, moving on ``tick`` seconds at every reading."""

    def __init__(self, tick: float = 1.0) -> None:
        self.t = 1000.0
        self.tick = tick

    def __call__(self) -> float:
        self.t += self.tick
        return self.t


@pytest.fixture
def clock(monkeypatch: pytest.MonkeyPatch) -> Iterator[FakeClock]:
    fake = FakeClock()
    monkeypatch.setattr(checkpoint_pacing, "now", fake)
    yield fake


def protocol(**values: Any) -> ProtocolConfig:
    return ProtocolConfig(**{"checkpoint_every_steps": 0, **values})


# -- the rule -----------------------------------------------------------------------------------


def test_a_resume_checkpoint_is_due_after_the_minutes_whatever_the_steps(clock: FakeClock) -> None:
    clock.tick = 0.0
    pacing = CheckpointPacing(protocol(checkpoint_every_minutes=2))
    pacing.start()
    clock.t += 119
    assert not pacing.resume_point_due(5)
    clock.t += 1
    assert pacing.resume_point_due(6)
    assert pacing.resume_point_due(7)  # due until one is saved
    pacing.resume_point_saved(7, clock.t)
    assert not pacing.resume_point_due(8)
    clock.t += 100
    assert not pacing.resume_point_due(9)  # counted from the newest checkpoint
    clock.t += 20
    assert pacing.resume_point_due(10)


def test_a_checkpoint_by_steps_restarts_a_single_runs_clock_and_zero_minutes_is_off(clock: FakeClock) -> None:
    clock.tick = 0.0
    pacing = CheckpointPacing(protocol(checkpoint_every_steps=100, checkpoint_every_minutes=1))
    pacing.start()
    clock.t += 50
    assert pacing.resume_point_due(100)
    pacing.resume_point_saved(100, clock.t)
    clock.t += 50
    assert not pacing.resume_point_due(150)  # 100 s since the start, 50 since the newest
    clock.t += 10
    assert pacing.resume_point_due(160)
    off = CheckpointPacing(protocol(checkpoint_every_minutes=0))
    off.start()
    clock.t += 1e6
    assert not off.resume_point_due(10**6)


def test_the_time_rule_keeps_to_the_share_of_training_time(clock: FakeClock) -> None:
    """A checkpoint that took 10 s delays the next by time to 490 s after it, not 60 s."""
    clock.tick = 0.0
    pacing = CheckpointPacing(protocol(checkpoint_every_minutes=1))
    pacing.start()
    clock.t += 60
    assert pacing.resume_point_due(1)
    started = clock.t
    clock.t += 10
    pacing.resume_point_saved(1, started)
    clock.t += 100
    assert not pacing.resume_point_due(2)
    clock.t += 390
    assert pacing.resume_point_due(3)


def test_a_shared_clock_makes_members_due_in_one_round_and_caps_the_rounds_cost(clock: FakeClock) -> None:
    clock.tick = 0.0
    shared = ResumeClock.share([0.0, 1.0, 2.0])
    assert shared.every == 60
    members = [CheckpointPacing(protocol(checkpoint_every_minutes=m)) for m in (0.0, 1.0, 2.0)]
    for pacing in members:
        pacing.share_clock(shared)
        pacing.start()
    clock.t += 60
    assert [p.resume_point_due(499) for p in members] == [False] * 3  # the population advances it
    shared.advance()
    # Each member saves in turn at this boundary, 0.8 s each: the later ones are due all the
    # same (one round), and the one with 0 minutes takes none by time.
    due = []
    for pacing in members:
        due.append(pacing.resume_point_due(500))
        if due[-1]:
            started = clock.t
            clock.t += 0.8
            pacing.resume_point_saved(500, started)
    assert due == [False, True, True]
    # The round took 1.6 s together (each alone was cheap): the next round waits 1.6 / 0.02 s.
    clock.t += 60
    shared.advance()
    assert [p.resume_point_due(900) for p in members] == [False, False, False]
    clock.t += 20
    shared.advance()
    assert [p.resume_point_due(1000) for p in members] == [False, True, True]


# -- the config hash ----------------------------------------------------------------------------


def test_checkpoint_every_minutes_is_not_in_the_config_hash() -> None:
    """Neither its default nor another value changes a config's hash: the hash of a run stored
    before the setting existed (frozen) and that of every committed result bundle's runs stay,
    runs stored before it (without the key) and after (with it) alike."""
    for minutes in (10.0, 0.0, 3):
        config = resolve_config(
            "dqn", "param", "Chain-v0", {"n": 10}, 3, {"protocol.checkpoint_every_minutes": minutes}
        )
        assert config.to_dict()["protocol"]["checkpoint_every_minutes"] == minutes  # stored with the run
        assert config.config_hash() == hash_config(OLD_DQN) == OLD_DQN_HASH
    bundles = sorted((ROOT / "docs" / "results" / "data").rglob("runs.parquet"))
    assert bundles
    kinds: set[bool] = set()  # runs stored without the key (before it) and with it
    for bundle in bundles:
        rows = pq.read_table(bundle, columns=["config", "config_hash"]).to_pylist()
        for row in [r for r in rows if "checkpoint_every_minutes" in r["config"]][:20] + rows[:20]:
            stored = json.loads(row["config"])
            kinds.add("checkpoint_every_minutes" in stored["protocol"])
            config = config_from_dict(stored)
            assert hash_as_stored(config, stored) == row["config_hash"], bundle
            config.protocol.checkpoint_every_minutes = 1.5
            assert hash_as_stored(config, stored) == row["config_hash"], bundle
    assert kinds == {False, True}


def test_a_negative_or_infinite_minutes_value_is_refused_in_one_line() -> None:
    for value, why in ((-1, "it must be >= 0"), (float("inf"), "expected a number")):
        with pytest.raises(UsageError, match=rf"protocol\.checkpoint_every_minutes.*{why}"):
            resolve_config(
                "dqn", "param", "Chain-v0", {"n": 10}, 0, {"protocol.checkpoint_every_minutes": value}
            )


# -- exact resume from a time-paced checkpoint --------------------------------------------------

STOP_AT = 700


def timed_config() -> Any:
    """tests.test_resume's run with resume checkpoints by time only, one "minute" (60 readings
    of the fake clock) apart."""
    overrides = {
        "protocol.checkpoint_every_steps": 0,
        "protocol.checkpoint_every_minutes": 1,
        "protocol.stop_when_solved": False,
    }
    return resolve_config("dqn", "param", "Chain-v0", {"n": 10}, 0, overrides, 200)


def test_a_run_resumed_from_a_time_paced_checkpoint_stores_what_the_uninterrupted_run_stores(
    tmp_path: Path, clock: FakeClock
) -> None:
    alone = tmp_path / "alone.db"
    train_alone(alone)
    path = tmp_path / "failed.db"
    saved: list[int] = []
    with open_database(str(path)) as db:
        trainer = Trainer(timed_config(), db, record=RECORD, show_progress=False)
        save, at_boundary = trainer.run_record.save_resume_point, trainer.at_boundary

        def saving(state: dict[str, Any], step: int, episodes: int) -> None:
            saved.append(step)
            save(state, step, episodes)

        def fail_there(obs: Any) -> None:
            if trainer.global_step >= STOP_AT:
                raise RuntimeError("injected")  # a crash: no checkpoint at the stop
            at_boundary(obs)

        trainer.run_record.save_resume_point = saving  # type: ignore[method-assign]
        trainer.at_boundary = fail_there  # type: ignore[method-assign]
        with pytest.raises(RuntimeError):
            trainer.run()
    # By time alone (the step rule is off): several, the newest short of the failure.
    assert len(saved) >= 3 and saved[-1] < STOP_AT
    assert query(path, "SELECT step FROM checkpoints WHERE kind = 'resume'") == [(saved[-1],)]
    resume_in_process(path)
    assert episodes(path) == episodes(alone)
    # The same episodes recorded (their files hold the run's config, which differs in its
    # checkpoint settings).
    assert [r[:2] for r in recordings(path)] == [r[:2] for r in recordings(alone)]
    ((resumes,),) = query(path, "SELECT resumes FROM runs")
    assert f'"step": {saved[-1]}' in resumes


def test_a_populations_members_take_their_time_paced_checkpoints_at_one_boundary(
    tmp_path: Path, clock: FakeClock, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Three chain members of different lengths, each its own pacing, one clock: every round
    saves every member at the same step."""
    overrides = {"protocol.checkpoint_every_steps": 0, "protocol.checkpoint_every_minutes": 1}
    configs = [
        resolve_config("dqn", explorer, "Chain-v0", {"n": n}, seed, {**overrides, "protocol.episodes": 40})
        for seed, (explorer, n) in enumerate([("param", 10), ("eps-greedy", 12), ("none", 10)])
    ]
    saved: dict[int, list[int]] = {}
    save = RunRecord.save_resume_point

    def saving(self: RunRecord, state: dict[str, Any], step: int, episodes: int) -> None:
        saved.setdefault(self.run_id, []).append(step)
        save(self, state, step, episodes)

    monkeypatch.setattr(RunRecord, "save_resume_point", saving)
    with open_database(str(tmp_path / "pop.db")) as db:
        results = Population(configs, db).run()
    assert [r.status for r in results] == ["finished"] * 3
    rounds = [steps for _, steps in sorted(saved.items())]
    assert len(rounds) == 3 and len(rounds[0]) >= 3
    # Members run out of budget at different steps: compare the rounds all three were in.
    shortest = min(len(r) for r in rounds)
    assert all(r[:shortest] == rounds[0][:shortest] for r in rounds), rounds
