"""The training loop end to end on real SQLite files: protocol, noise-free evaluation,
reproducibility from a seed, what is stored, and what survives an interruption."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from sqlalchemy import func, select

from pnoise_cli.episodes.record_policy import RecordPolicy
from pnoise_cli.training import ending
from pnoise_cli.training.loop import Trainer, train
from storage.models import Checkpoint, Episode, Recording, Run
from storage.recording import iter_steps, read_summary
from tests.conftest import chain_config


def episode_returns(db, run_id: int, phase: str) -> list[float]:
    with db.session() as s:
        return list(
            s.scalars(
                select(Episode.return_)
                .where(Episode.run_id == run_id, Episode.phase == phase)
                .order_by(Episode.index)
            )
        )


@pytest.mark.parametrize(
    ("agent", "explorer"),
    [("dqn", "param"), ("dqn", "eps-greedy"), ("bootstrapped-dqn", "none"), ("dqn", "boltzmann")],
)
def test_same_seed_same_returns(db, agent: str, explorer: str) -> None:
    runs = [
        train(chain_config(explorer, agent=agent, n=8, seed=3, episodes=25), db, show_progress=False)
        for _ in range(2)
    ]
    for phase in ("train", "eval"):
        first, second = (episode_returns(db, r.run_id, phase) for r in runs)
        assert len(first) == 25
        assert first == second


def test_different_seeds_differ(db) -> None:
    a = train(chain_config("eps-greedy", n=8, seed=0, episodes=25), db, show_progress=False)
    b = train(chain_config("eps-greedy", n=8, seed=1, episodes=25), db, show_progress=False)
    assert episode_returns(db, a.run_id, "train") != episode_returns(db, b.run_id, "train")


def test_one_eval_rollout_after_each_training_episode(db) -> None:
    result = train(chain_config("param", n=6, episodes=12), db, show_progress=False)
    with db.session() as s:
        rows = s.execute(
            select(Episode.phase, Episode.index, Episode.global_step)
            .where(Episode.run_id == result.run_id)
            .order_by(Episode.id)
        ).all()
    phases = [r.phase for r in rows]
    assert phases == ["train", "eval"] * 12
    # Each eval happens at the global step its training episode ended (horizon n + 9 = 15).
    assert [r.global_step for r in rows if r.phase == "eval"] == [15 * (i + 1) for i in range(12)]


def test_evaluation_acts_with_the_unperturbed_greedy_policy(db) -> None:
    trainer = Trainer(chain_config("param", n=10, episodes=3), db, show_progress=False)
    trainer.explorer.sigma = 5.0  # a wildly different behaviour policy
    trainer.explorer.on_env_episode_start(0, 0)
    seen = []
    original = trainer.agent.eval_action

    def spy(obs):
        action = original(obs)
        with torch.no_grad():
            greedy = int(trainer.agent.q_net(torch.as_tensor(obs).unsqueeze(0)).argmax())
        seen.append(action == greedy)
        return action

    trainer.agent.eval_action = spy
    before_sigma = trainer.explorer.sigma
    trainer.evaluate()
    assert seen and all(seen)
    assert trainer.explorer.sigma == before_sigma  # evaluation does not touch the explorer
    ending.close(trainer, "finished", None)


def test_stored_actions_are_the_perturbed_policys(db) -> None:
    trainer = Trainer(
        chain_config("param", n=10, episodes=1, **{"protocol.eval_every_episodes": 0}),
        db,
        show_progress=False,
    )
    explorer = trainer.explorer
    explorer.sigma = 3.0
    explorer.on_env_episode_start(0, 0)
    chosen: list[int] = []
    select_actions = explorer.select_actions

    def record(obs):
        actions = select_actions(obs)
        chosen.extend(int(a) for a in actions)
        return actions

    explorer.select_actions = record
    explorer.on_env_episode_start = lambda k, episode: None  # keep the perturbation drawn above
    perturbed = explorer.perturbed_policies[0]
    trainer.run()
    assert trainer.agent.replay.actions[: len(chosen)].tolist() == chosen
    obs = trainer.agent.replay.obs[: len(chosen)]
    with torch.no_grad():
        expected = perturbed(torch.from_numpy(obs)).argmax(1).tolist()
    assert chosen == expected


def test_stops_when_solved_and_records_episodes_to_solve(db) -> None:
    config = chain_config("param", n=4, episodes=400, **{"protocol.solve_window": 5})
    result = train(config, db, show_progress=False)
    assert result.solved
    evals = episode_returns(db, result.run_id, "eval")
    assert result.train_episodes == result.episodes_to_solve == len(evals)
    assert all(r == pytest.approx(12.0) for r in evals[-5:])
    with db.session() as s:
        run = s.get(Run, result.run_id)
        assert run.status == "finished" and run.solved and run.episodes_to_solve == result.episodes_to_solve
        assert run.final_eval_return == pytest.approx(12.0)


def test_keep_going_after_solved(db) -> None:
    config = chain_config(
        "param", n=4, episodes=60, **{"protocol.solve_window": 5, "protocol.stop_when_solved": False}
    )
    result = train(config, db, show_progress=False)
    assert result.train_episodes == 60


def test_run_stores_config_versions_and_checkpoint(db) -> None:
    config = chain_config("eps-greedy", n=6, episodes=5)
    result = train(config, db, show_progress=False, tag="t1")
    with db.session() as s:
        run = s.get(Run, result.run_id)
        assert run.config == config.to_dict() and run.config_hash == config.config_hash()
        assert run.tag == "t1" and run.env_key == "Chain-v0(n=6)" and run.env_family == "chain"
        assert run.code_version and "torch" in run.package_versions and run.host
        checkpoint = s.scalars(select(Checkpoint).where(Checkpoint.run_id == result.run_id)).one()
    state = torch.load(db.data_dir / checkpoint.path, weights_only=False)
    assert state["global_step"] == result.total_steps


def test_interrupted_run_is_marked_and_keeps_its_episodes(db) -> None:
    trainer = Trainer(chain_config("eps-greedy", n=6, episodes=1000), db, show_progress=False)
    original = trainer.start_episode

    def interrupt_after_ten(k: int) -> None:
        if trainer.train_episodes == 10:
            raise KeyboardInterrupt
        original(k)

    trainer.start_episode = interrupt_after_ten
    with pytest.raises(KeyboardInterrupt):
        trainer.run()
    with db.session() as s:
        run = s.get(Run, trainer.run_id)
        assert run.status == "interrupted" and run.ended is not None
        assert run.train_episodes == 10
        count = s.scalar(
            select(func.count()).where(Episode.run_id == trainer.run_id, Episode.phase == "train")
        )
        assert count == 10
        assert s.scalar(select(func.count()).where(Checkpoint.run_id == trainer.run_id)) == 1


def test_failed_run_is_marked_with_its_error(db) -> None:
    trainer = Trainer(chain_config("eps-greedy", n=6, episodes=1000), db, show_progress=False)
    original = trainer.evaluation

    def broken():
        if trainer.train_episodes == 3:
            raise RuntimeError("boom")
        return original()

    trainer.evaluation = broken  # the evaluation after the third training episode raises
    with pytest.raises(RuntimeError):
        trainer.run()
    with db.session() as s:
        run = s.get(Run, trainer.run_id)
        assert run.status == "failed" and "boom" in run.error
        assert s.scalar(select(func.count()).where(Episode.run_id == trainer.run_id)) == 2 * 2 + 1


@pytest.mark.parametrize("policy", ["all", "every:3", "first-last", "train:every:4"])
def test_recordings_match_the_stored_episodes(db, policy: str) -> None:
    record = RecordPolicy.parse(policy)
    result = train(chain_config("param", n=7, episodes=10), db, show_progress=False, record=record)
    with db.session() as s:
        recordings = s.scalars(
            select(Recording).where(Recording.run_id == result.run_id).order_by(Recording.id)
        ).all()
        episodes = {e.id: e for e in s.scalars(select(Episode).where(Episode.run_id == result.run_id))}
    expected = {"all": 10, "every:3": 4, "first-last": 2, "train:every:4": 3}[policy]
    assert len(recordings) == expected
    for rec in recordings:
        episode = episodes[rec.episode_id]
        assert (episode.phase, episode.index) == (rec.phase, rec.episode_index)
        summary = read_summary(db.data_dir / rec.path)
        assert (
            summary.message_counts["/episode/step"] == episode.length == rec.message_counts["/episode/step"]
        )
        steps = list(iter_steps(db.data_dir / rec.path))
        assert sum(step["reward"] for step in steps) == pytest.approx(episode.return_)
        assert steps[-1]["truncated"] and not any(step["truncated"] for step in steps[:-1])
        assert "pnoise.run" in summary.metadata
    if policy == "first-last":
        assert [r.episode_index for r in recordings] == [0, 9]


def test_param_noise_sigma_and_distance_are_stored(db) -> None:
    result = train(chain_config("param", n=10, episodes=40), db, show_progress=False)
    with db.session() as s:
        sigmas = list(
            s.scalars(select(Episode.sigma).where(Episode.run_id == result.run_id, Episode.phase == "train"))
        )
        distances = [
            d
            for d in s.scalars(select(Episode.distance).where(Episode.run_id == result.run_id))
            if d is not None
        ]
    assert sigmas[0] == pytest.approx(0.01) and len(set(sigmas)) > 1
    assert distances and np.all(np.array(distances) >= 0)
