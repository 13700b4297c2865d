"""`pnoise export --tensorboard`: real short runs (the chain, FetchReach) and one hand-made sparse
run with known success rates, written by ``write_tensorboard`` and read back with TensorBoard's
own reader (EventAccumulator); every value is checked against the database it came from."""

from __future__ import annotations

import json
import sys
from collections import defaultdict
from collections.abc import Iterator
from datetime import UTC
from pathlib import Path

import numpy as np
import pytest
from sqlalchemy import select
from sqlalchemy.orm import Session
from tensorboard.backend.event_processing import event_accumulator
from tensorboard.plugins.hparams import api_pb2 as hparams_api
from tensorboard.plugins.hparams import metadata as hparams_metadata
from typer.testing import CliRunner

from pnoise_cli.cli.app import app
from pnoise_cli.errors import UsageError
from pnoise_cli.export.tensorboard import MISSING_EXTRA, write_tensorboard
from storage.db import Database, open_database
from storage.models import Episode, Evaluation, Metric, Run
from tests.helpers import add_run

runner = CliRunner()

CHAIN, FETCH, SPARSE = 1, 2, 3
#: The hand-made sparse run's training-time evaluation blocks: step -> (return, solved) per episode.
SPARSE_BLOCKS = {100: [(1.0, True), (0.0, False)], 200: [(1.0, True), (2.0, True), (0.0, False)]}


def invoke(*args: str) -> None:
    result = runner.invoke(app, list(args), catch_exceptions=False)
    assert result.exit_code == 0, result.output


def f32(value: float) -> float:
    """``value`` as an event stores it (simple_value is a float32)."""
    return float(np.float32(value))


def episode(run: Run, phase: str, index: int, step: int, value: float, **columns: object) -> Episode:
    return Episode(
        run_id=run.id, phase=phase, index=index, global_step=step, return_=value, length=100, **columns
    )


def add_sparse_run(session: Session) -> int:
    """A sparse-family run with two evaluation blocks of known success rates (1/2, 2/3), a
    training episode without a distance, and a later `pnoise eval` episode, which the export must
    leave out of the blocks."""
    run = add_run(
        session,
        env_id="SparseMountainCar-v0",
        n=None,
        family="sparse",
        agent="ddpg",
        final=1.0,
        total_steps=300,
    )
    for index, step in enumerate((100, 200, 300)):
        distance = None if index == 0 else 0.1 * index
        session.add(episode(run, "train", index, step, float(index), sigma=0.2, distance=distance))
    blocks = [(step, *outcome) for step, block in SPARSE_BLOCKS.items() for outcome in block]
    for index, (step, episode_return, solved) in enumerate(blocks):
        session.add(episode(run, "eval", index, step, episode_return, solved=solved))
    evaluation = Evaluation(run_id=run.id, explorer="none", episodes=1, mean_return=5.0, median_return=5.0)
    session.add(evaluation)
    session.flush()
    session.add(episode(run, "eval", 0, 300, 5.0, solved=True, evaluation_id=evaluation.id))
    return run.id


@pytest.fixture(scope="module")
def db_path(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Run 1: DQN + param on the chain (30 episodes, metrics every 50 steps, a loss among them);
    run 2: HER + param on FetchReach (400 steps, 2 envs, an evaluation block every 100 steps);
    run 3: the hand-made sparse run."""
    path = tmp_path_factory.mktemp("tensorboard") / "runs.db"
    invoke("train", "--episodes", "30", "--set", "protocol.metrics_every_steps=50", "--db", str(path), "-q")
    fetch = ["--agent", "her", "--env", "FetchReach-v4", "--steps", "400", "--set", "agent.num_envs=2"]
    blocks = ["--set", "protocol.eval_every_steps=100", "--set", "protocol.eval_episodes=3"]
    invoke("train", *fetch, *blocks, "--set", "protocol.metrics_every_steps=50", "--db", str(path), "-q")
    with open_database(str(path)) as database:
        assert database.write(add_sparse_run) == SPARSE
    return path


@pytest.fixture(scope="module")
def database(db_path: Path) -> Iterator[Database]:
    with open_database(str(db_path)) as opened:
        yield opened


@pytest.fixture(scope="module")
def folders(database: Database, tmp_path_factory: pytest.TempPathFactory) -> dict[int, Path]:
    out = tmp_path_factory.mktemp("out")
    with database.session() as session:
        written = write_tensorboard(session, [CHAIN, FETCH, SPARSE], out)
    return dict(zip((CHAIN, FETCH, SPARSE), written, strict=True))


def read(folder: Path) -> event_accumulator.EventAccumulator:
    """Every event of the folder (size guidance 0: keep all, no reservoir sampling)."""
    accumulator = event_accumulator.EventAccumulator(
        str(folder), size_guidance={event_accumulator.SCALARS: 0, event_accumulator.TENSORS: 0}
    )
    accumulator.Reload()
    return accumulator


def points(folder: Path, tag: str) -> list[tuple[int, float]]:
    return [(event.step, event.value) for event in read(folder).Scalars(tag)]


def assert_close(actual: list[tuple[int, float]], expected: list[tuple[int, float]]) -> None:
    """The same steps, and values equal up to the last bits of a float32 (means taken in SQL and
    in numpy may round apart)."""
    assert [step for step, _ in actual] == [step for step, _ in expected]
    assert [value for _, value in actual] == pytest.approx([value for _, value in expected], rel=1e-6)


def run_of(database: Database, run_id: int) -> Run:
    with database.session() as session:
        run = session.get(Run, run_id)
        assert run is not None
        return run


def episodes_of(database: Database, run_id: int, phase: str) -> list[Episode]:
    """The run's episodes of ``phase`` (evaluations: training-time ones only), as the export
    orders them."""
    with database.session() as session:
        query = select(Episode).where(Episode.run_id == run_id, Episode.phase == phase)
        if phase == "eval":
            query = query.where(Episode.evaluation_id.is_(None))
        return list(session.scalars(query.order_by(Episode.global_step, Episode.index)))


def block_means(database: Database, run_id: int, value: str) -> list[tuple[int, float]]:
    """The mean of ``value`` ("return" or "success") of each training-time evaluation block."""
    blocks: dict[int, list[float]] = defaultdict(list)
    for episode in episodes_of(database, run_id, "eval"):
        blocks[episode.global_step].append(episode.return_ if value == "return" else float(episode.solved))
    return [(step, f32(np.mean(values))) for step, values in sorted(blocks.items())]


def test_one_folder_per_run_named_by_the_run(folders: dict[int, Path], database: Database) -> None:
    assert [path.name for path in folders.values()] == [
        "run-1-dqn-param-Chain-v0_n=10-seed0",
        "run-2-her-param-FetchReach-v4-seed0",
        f"run-3-ddpg-param-SparseMountainCar-v0-seed{run_of(database, SPARSE).seed}",
    ]
    for folder in folders.values():
        assert len(list(folder.glob("events.out.tfevents.*"))) == 1
        assert [p.name for p in folder.iterdir()] == [next(folder.glob("events.out.tfevents.*")).name]


def test_the_scalar_tags_of_each_run(folders: dict[int, Path], database: Database) -> None:
    common = {"train/return", "eval/return", "explorer/sigma", "explorer/distance", "hparams/solved"}
    common |= {"hparams/final_eval_return"}
    chain = set(read(folders[CHAIN]).Tags()["scalars"])
    assert chain >= common | {"metrics/loss", "metrics/steps_per_second", "metrics/sigma", "metrics/distance"}
    assert not {"eval/success", "hparams/final_success", "explorer/epsilon"} & chain  # chain: no success
    fetch = set(read(folders[FETCH]).Tags()["scalars"])
    assert fetch >= common | {
        "eval/success",
        "hparams/final_success",
        "metrics/actor_loss",
        "metrics/critic_loss",
    }
    with database.session() as session:
        keys = set(session.scalars(select(Metric.key).where(Metric.run_id == FETCH)))
    assert {f"metrics/{key}" for key in keys} == {tag for tag in fetch if tag.startswith("metrics/")}


@pytest.mark.parametrize("run_id", [CHAIN, FETCH, SPARSE])
def test_training_returns_are_the_stored_episodes(
    run_id: int, folders: dict[int, Path], database: Database
) -> None:
    stored = episodes_of(database, run_id, "train")
    assert len(stored) > 0
    assert points(folders[run_id], "train/return") == [(e.global_step, f32(e.return_)) for e in stored]
    # Wall times are the episodes' own (when each ended), so the same database exports the same.
    wall_times = [event.wall_time for event in read(folders[run_id]).Scalars("train/return")]
    assert wall_times == [e.created.replace(tzinfo=UTC).timestamp() for e in stored]


@pytest.mark.parametrize("run_id", [CHAIN, FETCH, SPARSE])
def test_explorer_columns_where_not_null(run_id: int, folders: dict[int, Path], database: Database) -> None:
    stored = episodes_of(database, run_id, "train")
    for column in ("sigma", "distance"):
        expected = [
            (e.global_step, f32(getattr(e, column))) for e in stored if getattr(e, column) is not None
        ]
        assert expected, column
        assert points(folders[run_id], f"explorer/{column}") == expected
    if run_id == SPARSE:
        assert len(points(folders[SPARSE], "explorer/distance")) == 2  # its NULL distance is left out


@pytest.mark.parametrize("run_id", [CHAIN, FETCH, SPARSE])
def test_evaluation_block_means(run_id: int, folders: dict[int, Path], database: Database) -> None:
    assert_close(points(folders[run_id], "eval/return"), block_means(database, run_id, "return"))


def test_success_rates_of_the_blocks(folders: dict[int, Path], database: Database) -> None:
    # The hand-made run: 1 of 2 and 2 of 3; its `pnoise eval` episode (solved, at step 300) is no block.
    assert points(folders[SPARSE], "eval/success") == [(100, 0.5), (200, f32(2 / 3))]
    assert points(folders[SPARSE], "eval/return") == [(100, 0.5), (200, 1.0)]
    assert points(folders[SPARSE], "hparams/final_success") == [(300, f32(2 / 3))]
    # The real Fetch run: the database's blocks, and the rates the training loop stored itself.
    fetch = points(folders[FETCH], "eval/success")
    assert len(fetch) == 4
    assert_close(fetch, block_means(database, FETCH, "success"))
    assert fetch == points(folders[FETCH], "metrics/eval_success_rate")


@pytest.mark.parametrize("run_id", [CHAIN, FETCH])
def test_every_metric_row(run_id: int, folders: dict[int, Path], database: Database) -> None:
    with database.session() as session:
        rows = session.execute(
            select(Metric.key, Metric.step, Metric.value)
            .where(Metric.run_id == run_id)
            .order_by(Metric.key, Metric.step, Metric.id)
        ).all()
    by_key: dict[str, list[tuple[int, float]]] = defaultdict(list)
    for key, step, value in rows:
        by_key[key].append((step, f32(value)))
    assert "loss" in by_key or "critic_loss" in by_key
    for key, expected in by_key.items():
        assert points(folders[run_id], f"metrics/{key}") == expected, key


@pytest.mark.parametrize("run_id", [CHAIN, FETCH, SPARSE])
def test_outcome_points_at_the_last_step(run_id: int, folders: dict[int, Path], database: Database) -> None:
    run = run_of(database, run_id)
    assert run.final_eval_return is not None
    assert points(folders[run_id], "hparams/final_eval_return") == [
        (run.total_steps, f32(run.final_eval_return))
    ]
    assert points(folders[run_id], "hparams/solved") == [(run.total_steps, float(run.solved))]


def flattened(config: dict, prefix: str = "") -> Iterator[tuple[str, object]]:
    for key, value in config.items():
        if isinstance(value, dict):
            yield from flattened(value, f"{prefix}{key}.")
        else:
            yield f"{prefix}{key}", value


@pytest.mark.parametrize("run_id", [CHAIN, FETCH])
def test_the_config_as_hparams(run_id: int, folders: dict[int, Path], database: Database) -> None:
    content = read(folders[run_id]).PluginTagToContent(hparams_metadata.PLUGIN_NAME)
    assert set(content) == {hparams_metadata.SESSION_START_INFO_TAG, hparams_metadata.SESSION_END_INFO_TAG}
    start = hparams_metadata.parse_session_start_info_plugin_data(
        content[hparams_metadata.SESSION_START_INFO_TAG]
    )
    end = hparams_metadata.parse_session_end_info_plugin_data(content[hparams_metadata.SESSION_END_INFO_TAG])
    assert end.status == hparams_api.Status.Value("STATUS_SUCCESS")
    hparams = dict(start.hparams)
    config = dict(flattened(run_of(database, run_id).config))
    assert set(hparams) == {key for key, value in config.items() if value is not None}  # hparams have no null
    for key, value in config.items():
        if value is None:
            continue
        stored = hparams[key]
        if isinstance(value, bool):
            assert stored.WhichOneof("kind") == "bool_value" and stored.bool_value == value, key
        elif isinstance(value, int | float):
            assert stored.number_value == value, key
        elif isinstance(value, str):
            assert stored.string_value == value, key
        else:  # lists: JSON text
            assert stored.string_value == json.dumps(value), key
    if run_id == CHAIN:
        assert hparams["agent.learning_rate"].number_value == 0.001
        assert hparams["agent.hidden_sizes"].string_value == "[16, 16]"
        assert hparams["agent.layer_norm"].bool_value is True
        assert hparams["env.kwargs.n"].number_value == 10


def test_the_same_database_gives_the_same_files(
    database: Database, folders: dict[int, Path], tmp_path: Path
) -> None:
    with database.session() as session:
        again = write_tensorboard(session, [CHAIN, FETCH, SPARSE], tmp_path)
        # Into the same folder twice: the earlier event file is replaced, never added to.
        assert write_tensorboard(session, [CHAIN, CHAIN], tmp_path) == [again[0]]
    for first, second in zip(folders.values(), again, strict=True):
        assert first.name == second.name
        files = [sorted(folder.iterdir()) for folder in (first, second)]
        assert [p.name for p in files[0]] == [p.name for p in files[1]]
        assert [p.read_bytes() for p in files[0]] == [p.read_bytes() for p in files[1]]


def test_an_unknown_run_is_refused_before_anything_is_written(database: Database, tmp_path: Path) -> None:
    with (
        database.session() as session,
        pytest.raises(UsageError, match=r"^no run with id 99 in the database$"),
    ):
        write_tensorboard(session, [CHAIN, 99], tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_without_tensorboard_one_line_names_the_extra(
    database: Database, db_path: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # A None entry in sys.modules makes an import raise ImportError, as an uninstalled package.
    for name in [name for name in sys.modules if name == "tensorboard" or name.startswith("tensorboard.")]:
        monkeypatch.setitem(sys.modules, name, None)
    monkeypatch.setitem(sys.modules, "tensorboard", None)
    with database.session() as session, pytest.raises(UsageError) as raised:
        write_tensorboard(session, [CHAIN], tmp_path / "out")
    assert str(raised.value) == MISSING_EXTRA
    assert str(raised.value) == (
        "pnoise export --tensorboard needs the tensorboard extra: pip install 'pnoise[tensorboard]'"
    )
    # The command: that line alone, exit code 2, nothing written.
    result = runner.invoke(app, ["export", "--tensorboard", str(tmp_path / "out"), "--db", str(db_path)])
    assert result.exit_code == 2
    assert result.stderr.strip().splitlines() == [f"error: {MISSING_EXTRA}"]
    assert result.stdout == ""
    assert not (tmp_path / "out").exists()


def test_the_export_command_writes_the_folders(
    db_path: Path, folders: dict[int, Path], tmp_path: Path
) -> None:
    board = tmp_path / "board"
    result = runner.invoke(app, ["export", "--tensorboard", str(board), "--db", str(db_path)])
    assert result.exit_code == 0, result.output
    assert (
        result.stdout.strip()
        == f"wrote the TensorBoard files of 3 runs to {board} (tensorboard --logdir {board})"
    )
    assert sorted(p.name for p in board.iterdir()) == sorted(p.name for p in folders.values())
    for folder in folders.values():  # the files write_tensorboard wrote, byte for byte
        (expected,) = folder.glob("events.out.tfevents.*")
        assert (board / folder.name / expected.name).read_bytes() == expected.read_bytes()
    # compare's filters choose the runs.
    chain_only = tmp_path / "chain"
    result = runner.invoke(
        app, ["export", "--tensorboard", str(chain_only), "--env", "Chain-v0", "--db", str(db_path)]
    )
    assert result.exit_code == 0, result.output
    assert [p.name for p in chain_only.iterdir()] == [folders[CHAIN].name]
