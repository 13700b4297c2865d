"""Issue 28, "`--set` keys the cell does not use": a config holds only the settings its agent
reads, so `train --set` of another agent's setting is one line and exit 2 (it used to change the
config hash and nothing else); a sweep applies such a key to the cells that have it and says so;
and the runs stored while plain DQN's config carried Bootstrapped DQN's settings keep their
config and setting hashes, resume and evaluate (``run_config.REMOVED_LATER``)."""

from __future__ import annotations

import copy
import json
import signal
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from sqlalchemy import select
from typer.testing import CliRunner

from pnoise_cli.cli.app import app
from pnoise_cli.config.run_config import hash_config, setting_hash_of
from pnoise_cli.registry import resolve_config
from storage import migrate
from storage.db import open_database
from storage.models import Run
from tests.test_cli import invoke
from tests.test_resume import episodes, query, query_write, train_alone, train_until
from tests.test_setting_hash_migration import insert_at_0006
from tests.test_storage import HEAD_REVISION

#: What plain DQN's config held until Bootstrapped DQN's settings (and Atari's life loss) left it.
LEFT_DQN = ("heads", "mask_probability", "shared_layers", "terminal_on_life_loss")

#: A dqn + param run on Chain-v0(n=10), seed 3, as the code before this change stored it (its
#: RunConfig.to_dict, frozen), with the config hash and setting hash that code gave it.
OLD_DQN = json.loads(
    '{"agent": {"batch_size": 32, "buffer_size": 100000, "gamma": 0.999, "heads": 20, "hidden_sizes":'
    ' [16, 16], "layer_norm": true, "learning_rate": 0.001, "learning_starts_episodes": 5,'
    ' "learning_starts_steps": 0, "loss": "mse", "mask_probability": 0.5, "reward_clip": null,'
    ' "shared_layers": 1, "target_update_interval": 100, "terminal_on_life_loss": false,'
    ' "train_frequency": 1, "truncation_is_terminal": false}, "agent_name": "dqn", "env": {"id":'
    ' "Chain-v0", "kwargs": {"n": 10}}, "explorer": {"action_sigma": 0.2, "adapt_interval": 50,'
    ' "alpha": 1.01, "calibrate": false, "delta": null, "delta_eps": 0.1, "distance_batch_size": 32,'
    ' "eps": 0.0, "sigma_init": 0.01}, "explorer_name": "param", "protocol":'
    ' {"checkpoint_every_episodes": 0, "checkpoint_every_steps": 100000, "episodes": 2000,'
    ' "eval_episodes": 1, "eval_every_episodes": 1, "eval_every_steps": 0, "metrics_every_steps":'
    ' 1000, "solve_window": 100, "steps": null, "stop_when_solved": true, "threads": 1}, "seed": 3}'
)
OLD_DQN_HASH = "823fe5e81814051f0b147b13915c72aa36e59b4f674b1da791d057315d77e7b6"
OLD_DQN_SETTING = "673b82b668c5386fa8748bceb439b93153f41450c6c17ba69c9c08af66f8c286"
#: The same run made with `--set agent.heads=5`, which did nothing: the hashes that code gave it.
OLD_DQN_HEADS_5_HASH = "88b0daa42e35e32a25953ea69bc18c736e7055e2d1bf35a2dfb10f2fec8b16cd"
OLD_DQN_HEADS_5_SETTING = "316c3ddb4650f91730efe7198d93ae6bbbaf8fb202ef13ebfb4e7ca432f5334f"
#: bootstrapped-dqn + eps-greedy on Chain-v0(n=20), seed 3, as stored before (it lost only
#: terminal_on_life_loss), and dqn + param on Pong, seed 3 (AtariDQNConfig never held the heads).
OLD_BOOTSTRAPPED_HASH = "342436e145649eb611f90443669a982b5953db1b071235132a24477d5a0742ca"
OLD_BOOTSTRAPPED_SETTING = "354fd7b57edb83d778a1a04ee32518129a4b8dc8391e8a2628bf46ce7aa9e0af"
OLD_PONG_HASH = "f411bf95e0ea04e94929ba11bca45f428831491975e557881724caaec998745e"

runner = CliRunner()


@pytest.fixture(autouse=True)
def signal_handlers() -> Iterator[None]:
    """A stopped run leaves SIGINT and SIGTERM ignored: put pytest's handlers back."""
    saved = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    yield
    for signum, handler in saved.items():
        signal.signal(signum, handler)


def with_heads(config: dict[str, Any], heads: int) -> dict[str, Any]:
    changed = copy.deepcopy(config)
    changed["agent"]["heads"] = heads
    return changed


# -- configs ------------------------------------------------------------------------------------


def test_each_agent_config_holds_only_the_settings_its_agent_reads() -> None:
    dqn = resolve_config("dqn", "param", "Chain-v0", {"n": 10}, 0).to_dict()["agent"]
    bootstrapped = resolve_config("bootstrapped-dqn", "none", "Chain-v0", {"n": 10}, 0).to_dict()["agent"]
    atari = resolve_config("dqn", "param", "Pong", {}, 0).to_dict()["agent"]
    assert not set(LEFT_DQN) & set(dqn)
    assert {"heads", "mask_probability", "shared_layers"} <= set(bootstrapped)
    assert "terminal_on_life_loss" not in bootstrapped  # no chain episode loses a life
    assert atari["terminal_on_life_loss"] is True and "heads" not in atari
    # Otherwise plain DQN's settings are Bootstrapped DQN's, with the same defaults.
    assert {k: v for k, v in bootstrapped.items() if k in dqn} == dqn


# -- train --------------------------------------------------------------------------------------

REFUSED = [
    (["--set", "agent.heads=5"], "--set agent.heads: dqn does not use this setting (bootstrapped-dqn does)"),
    (
        ["--set", "shared_layers=0"],
        "--set shared_layers: dqn does not use this setting (bootstrapped-dqn does)",
    ),
    (
        ["--set", "agent.terminal_on_life_loss=true"],
        "--set agent.terminal_on_life_loss: dqn on Chain-v0 does not use this setting"
        " (dqn on atari envs, dqn-policy-head do)",
    ),
    (
        ["--agent", "bootstrapped-dqn", "--explore", "none", "--set", "agent.terminal_on_life_loss=true"],
        "--set agent.terminal_on_life_loss: bootstrapped-dqn does not use this setting"
        " (dqn on atari envs, dqn-policy-head do)",
    ),
    (
        ["--explore", "param", "--set", "explorer.temperature=2"],
        "--set explorer.temperature: param does not use this setting (boltzmann does)",
    ),
]


@pytest.mark.parametrize(("args", "message"), REFUSED)
def test_train_refuses_a_setting_its_cell_does_not_use_in_one_line(
    tmp_path: Path, args: list[str], message: str
) -> None:
    db = tmp_path / "t.db"
    result = invoke("train", *args, "--env-kwarg", "n=4", "--episodes", "1", "--db", str(db), "--quiet")
    assert result.exit_code == 2, result.output
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"error: {message}; settings are: agent."), lines
    assert not result.stdout.strip() and "Traceback" not in result.output
    assert not db.exists() or query(db, "SELECT count(*) FROM runs") == [(0,)]


def test_train_takes_heads_on_bootstrapped_dqn_where_it_refuses_them_on_dqn(tmp_path: Path) -> None:
    db = tmp_path / "t.db"
    args = ("--explore", "none", "--env-kwarg", "n=4", "--episodes", "1", "--set", "agent.heads=5")
    assert invoke("train", "--agent", "dqn", *args, "--db", str(db), "--quiet").exit_code == 2
    result = invoke("train", "--agent", "bootstrapped-dqn", *args, "--db", str(db), "--quiet")
    assert result.exit_code == 0, result.output
    ((agent, config),) = query(db, "SELECT agent, config FROM runs")
    assert agent == "bootstrapped-dqn" and json.loads(config)["agent"]["heads"] == 5


# -- sweep --------------------------------------------------------------------------------------


def test_a_sweep_sets_heads_on_its_bootstrapped_cells_only_and_says_so(tmp_path: Path) -> None:
    db = tmp_path / "s.db"
    result = invoke(
        *("sweep", "--agent", "dqn,bootstrapped-dqn", "--explore", "eps-greedy", "--env-kwarg", "n=4"),
        *("--seeds", "1", "--episodes", "2", "--set", "agent.heads=5", "--db", str(db)),
    )
    assert result.exit_code == 0, result.output
    notes = [line for line in result.stderr.splitlines() if line.startswith("--set")]  # not the progress
    assert notes == ["--set agent.heads applies to 1 of 2 cells (agent bootstrapped-dqn)"]
    stored = {
        agent: (json.loads(config), h)
        for agent, config, h in query(db, "SELECT agent, config, config_hash FROM runs")
    }
    assert stored["bootstrapped-dqn"][0]["agent"]["heads"] == 5
    dqn, dqn_hash = stored["dqn"]
    assert "heads" not in dqn["agent"]
    assert dqn_hash == resolve_config("dqn", "eps-greedy", "Chain-v0", {"n": 4}, 0, episodes=2).config_hash()


# -- settings a config holds but its run never reads ------------------------------------------

UNREAD = [
    (
        ["--agent", "ddpg", "--explore", "param", "--env", "SparseMountainCar-v0", "--set", "delta_eps=0.2"],
        "--set delta_eps: param on SparseMountainCar-v0 (continuous actions) does not use this setting:"
        " on continuous actions delta is action_sigma (thesis 4.3.2)",
    ),
    (
        ["--explore", "param", "--env-kwarg", "n=4", "--set", "explorer.action_sigma=0.3"],
        "--set explorer.action_sigma: param on Chain-v0 (discrete actions) does not use this setting:"
        " on discrete actions delta comes from delta_eps (eq. 4.11)",
    ),
    (
        ["--explore", "param", "--env-kwarg", "n=4", "--set", "delta=0.1", "--set", "delta_eps=0.3"],
        "--set delta_eps: param on Chain-v0 (discrete actions) does not use this setting: delta is set,"
        " so it is not derived",
    ),
]


@pytest.mark.parametrize(("args", "message"), UNREAD)
def test_train_refuses_a_setting_its_run_never_reads(tmp_path: Path, args: list[str], message: str) -> None:
    """Param noise's config holds delta_eps (discrete actions, eq. 4.11) and action_sigma
    (continuous, 4.3.2) on every env; setting the one its run never reads changed the hash only."""
    db = tmp_path / "t.db"
    result = invoke("train", *args, "--episodes", "1", "--db", str(db), "--quiet")
    assert result.exit_code == 2, result.output
    assert result.stderr.strip().splitlines() == [f"error: {message}"]
    assert not db.exists() or query(db, "SELECT count(*) FROM runs") == [(0,)]


def test_a_sweep_sets_delta_eps_on_its_discrete_cells_only(tmp_path: Path) -> None:
    db = tmp_path / "s.db"
    result = invoke(
        *("sweep", "--agent", "dqn,ddpg", "--explore", "param", "--env", "Chain-v0,SparseMountainCar-v0"),
        *("--seeds", "1", "--steps", "30", "--set", "delta_eps=0.2", "--db", str(db)),
    )
    assert result.exit_code == 0, result.output
    notes = [line for line in result.stderr.splitlines() if line.startswith("--set")]
    assert notes == ["--set delta_eps applies to 1 of 2 cells (agent dqn)"]
    stored = {agent: json.loads(config) for agent, config in query(db, "SELECT agent, config FROM runs")}
    assert stored["dqn"]["explorer"]["delta_eps"] == 0.2
    assert stored["ddpg"]["explorer"]["delta_eps"] == 0.1  # the default, so its hash is as without it


# -- hashes of stored runs ----------------------------------------------------------------------


def test_runs_stored_with_the_bootstrapped_keys_keep_their_config_and_setting_hashes() -> None:
    new = resolve_config("dqn", "param", "Chain-v0", {"n": 10}, 3)
    assert not set(LEFT_DQN) & set(new.to_dict()["agent"])
    # The stored column, a re-hash of the stored config and a new run of the setting agree.
    assert new.config_hash() == hash_config(OLD_DQN) == OLD_DQN_HASH
    assert new.setting_hash() == setting_hash_of(OLD_DQN) == OLD_DQN_SETTING
    assert resolve_config("dqn", "param", "Chain-v0", {"n": 10}, 8).setting_hash() == OLD_DQN_SETTING
    # A run that set agent.heads=5 on dqn (which did nothing) keeps its own hashes, no new run's.
    heads_5 = with_heads(OLD_DQN, 5)
    assert (hash_config(heads_5), setting_hash_of(heads_5)) == (OLD_DQN_HEADS_5_HASH, OLD_DQN_HEADS_5_SETTING)
    assert new.setting_hash() != OLD_DQN_HEADS_5_SETTING
    # Bootstrapped DQN lost terminal_on_life_loss only; DQN on Atari never had the heads.
    bootstrapped = resolve_config("bootstrapped-dqn", "eps-greedy", "Chain-v0", {"n": 20}, 3)
    assert "terminal_on_life_loss" not in bootstrapped.to_dict()["agent"]
    assert (bootstrapped.config_hash(), bootstrapped.setting_hash()) == (
        OLD_BOOTSTRAPPED_HASH,
        OLD_BOOTSTRAPPED_SETTING,
    )
    assert resolve_config("dqn", "param", "Pong", {}, 3).config_hash() == OLD_PONG_HASH


def check_backfill(url: str) -> None:
    """Migration 0007 backfills an old row's setting hash from its stored config: a new run of
    the setting gets the same one, unless the row set a removed setting to another value."""
    insert_at_0006(url, [OLD_DQN, with_heads(OLD_DQN, 5) | {"seed": 4}])
    with open_database(url) as database, database.engine.connect() as conn:
        assert migrate.current_revisions(conn) == [HEAD_REVISION]
    with open_database(url) as database, database.session() as session:
        backfilled = session.scalars(select(Run.setting_hash).order_by(Run.id)).all()
    new = resolve_config("dqn", "param", "Chain-v0", {"n": 10}, 9)
    assert "heads" not in new.to_dict()["agent"]
    assert backfilled == [new.setting_hash(), OLD_DQN_HEADS_5_SETTING]


def test_the_backfilled_setting_hash_of_an_old_dqn_row_is_a_new_runs_on_sqlite(tmp_path: Path) -> None:
    check_backfill(f"sqlite:///{tmp_path / 'old.db'}")


def test_the_backfilled_setting_hash_of_an_old_dqn_row_is_a_new_runs_on_postgresql(postgres_url: str) -> None:
    check_backfill(postgres_url)


# -- resume and eval of an old run --------------------------------------------------------------


@pytest.fixture(scope="module")
def alone(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The run uninterrupted (tests.test_resume's dqn + param on Chain-v0(n=10))."""
    path = tmp_path_factory.mktemp("alone") / "alone.db"
    train_alone(path)
    return path


def store_as_before(path: Path, heads: int) -> dict[str, Any]:
    """Rewrite stopped run 1 as the code before this change stored it: its config with the
    settings plain DQN no longer has (heads at ``heads``), and the hashes that code gave it."""
    ((text, config_hash, setting_hash),) = query(path, "SELECT config, config_hash, setting_hash FROM runs")
    config = json.loads(text)
    assert not set(LEFT_DQN) & set(config["agent"])  # what a new run stores
    old_agent = {"heads": heads, "mask_probability": 0.5, "shared_layers": 1, "terminal_on_life_loss": False}
    old = {**config, "agent": {**config["agent"], **old_agent}}
    if heads == 20:  # at the defaults the old layout hashes as the new one
        assert (hash_config(old), setting_hash_of(old)) == (config_hash, setting_hash)
    query_write(
        path,
        "UPDATE runs SET config = ?, config_hash = ?, setting_hash = ?",
        json.dumps(old),
        hash_config(old),
        setting_hash_of(old),
    )
    return old


@pytest.mark.parametrize("heads", [20, 5])
def test_an_old_stopped_dqn_run_resumes_to_the_uninterrupted_run_and_evaluates(
    tmp_path: Path, alone: Path, heads: int
) -> None:
    """Its stored config has the removed settings (at the defaults, or agent.heads=5, which plain
    DQN never read): resume rebuilds the run without them, accepts its stored hash and goes on
    exactly as the uninterrupted run; the run keeps its config and hash; eval runs it."""
    path = tmp_path / "old.db"
    train_until(path, None)
    old = store_as_before(path, heads)
    result = runner.invoke(app, ["resume", "1", "--db", str(path), "-q"])
    assert result.exit_code == 0, result.output
    ((status, text, config_hash),) = query(path, "SELECT status, config, config_hash FROM runs")
    assert status == "finished" and json.loads(text) == old and config_hash == hash_config(old)
    assert episodes(path) == episodes(alone)
    evaluated = runner.invoke(app, ["eval", "1", "--episodes", "2", "--db", str(path)])
    assert evaluated.exit_code == 0, evaluated.output
    assert query(path, "SELECT count(*) FROM evaluations") == [(1,)]
