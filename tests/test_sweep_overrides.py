"""`pnoise sweep --set` on a grid whose cells have different settings: each key goes to the cells
that have it, the others keep the config (and hash) they would have without it, and a key no
cell has, or a value that does not parse, is one error line before anything runs."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from pnoise_cli.config.sweep_overrides import describe
from pnoise_cli.registry import default_config, resolve_config
from tests.test_cli import invoke, query

ATARI_MIXED = ["sweep", "--agent", "dqn-policy-head", "--explore", "param-eps,eps-greedy", "--env", "Pong"]
CHAIN_MIXED = [
    "sweep",
    "--agent",
    "dqn",
    "--explore",
    "param-eps,eps-greedy",
    "--env-kwarg",
    "n=4",
    "--seeds",
    "1",
    "--episodes",
    "2",
]


def test_a_key_of_some_cells_applies_to_those_and_says_so(tmp_path: Path) -> None:
    db = tmp_path / "sweep.db"
    result = invoke(*ATARI_MIXED, "--set", "anneal_length=250000", "--dry-run", "--db", str(db))
    assert result.exit_code == 0, result.output
    assert result.stderr.strip().splitlines() == [
        "--set anneal_length applies to 3 of 6 cells (explorer eps-greedy)"
    ]
    assert "sweep: 6 cells, 0 already finished, 6 to run" in result.stdout


def test_a_key_every_cell_has_prints_no_note(tmp_path: Path) -> None:
    result = invoke(*ATARI_MIXED, "--set", "gamma=0.98", "--dry-run", "--db", str(tmp_path / "s.db"))
    assert result.exit_code == 0, result.output
    assert result.stderr == ""


def test_only_the_cells_with_the_key_get_it_and_the_others_keep_their_hash(tmp_path: Path) -> None:
    db = tmp_path / "sweep.db"
    result = invoke(*CHAIN_MIXED, "--set", "anneal_length=7", "--set", "eps=0.05", "--db", str(db))
    assert result.exit_code == 0, result.output
    assert result.stderr.count("applies to 1 of 2 cells") == 2
    stored = {
        explorer: (json.loads(config), config_hash)
        for explorer, config, config_hash in query(db, "SELECT explorer, config, config_hash FROM runs")
    }
    eps_greedy, eps_greedy_hash = stored["eps-greedy"]
    param_eps, param_eps_hash = stored["param-eps"]
    assert eps_greedy["explorer"]["anneal_length"] == 7
    assert param_eps["explorer"]["eps"] == 0.05
    # Each cell is exactly what a sweep with only its own key would have made.
    alone = {
        "eps-greedy": resolve_config("dqn", "eps-greedy", "Chain-v0", {"n": 4}, 0, {"anneal_length": 7}, 2),
        "param-eps": resolve_config("dqn", "param-eps", "Chain-v0", {"n": 4}, 0, {"eps": 0.05}, 2),
    }
    assert (
        eps_greedy == alone["eps-greedy"].to_dict() and eps_greedy_hash == alone["eps-greedy"].config_hash()
    )
    assert param_eps == alone["param-eps"].to_dict() and param_eps_hash == alone["param-eps"].config_hash()

    # So a sweep of one explorer with only the keys it has finds its cell finished.
    again = invoke(
        *CHAIN_MIXED[:4],
        "eps-greedy",
        *CHAIN_MIXED[5:],
        "--set",
        "anneal_length=7",
        "--dry-run",
        "--db",
        str(db),
    )
    assert "sweep: 1 cells, 1 already finished, 0 to run" in again.stdout
    param_only = invoke(
        *CHAIN_MIXED[:4], "param-eps", *CHAIN_MIXED[5:], "--set", "eps=0.05", "--dry-run", "--db", str(db)
    )
    assert "sweep: 1 cells, 1 already finished, 0 to run" in param_only.stdout


BAD_SETS = [
    (
        "anneal_lenght=250000",
        "--set anneal_lenght: no cell of the sweep has this setting; settings are: agent.",
    ),
    ("explorer.heads=3", "--set explorer.heads: no cell of the sweep has this setting"),
    ("nope.anneal_length=3", "--set nope.anneal_length: unknown section 'nope'"),
    ("batch_size=soon", "--set batch_size: expected an integer, got 'soon'"),
    ("eps=often", "--set eps: expected a number, got 'often'"),
    ("gamma=2", "--set agent.gamma=2.0 is out of range"),
    # One setting twice: which value was meant? (The sweep's cells get both keys, so each cell refuses.)
    ("anneal_length=5", "--set anneal_length is given twice ('anneal_length=250000' and 'anneal_length=5')"),
    (
        "explorer.anneal_length=5",
        "--set anneal_length and --set explorer.anneal_length both set explorer.anneal_length; give it once",
    ),
]


@pytest.mark.parametrize(("assignment", "message"), BAD_SETS, ids=[a for a, _ in BAD_SETS])
def test_a_key_no_cell_has_or_a_bad_value_is_one_line_and_runs_nothing(
    tmp_path: Path, assignment: str, message: str
) -> None:
    db = tmp_path / "sweep.db"
    result = invoke(*ATARI_MIXED, "--set", "anneal_length=250000", "--set", assignment, "--db", str(db))
    assert result.exit_code == 2, result.output
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    assert lines[0].startswith("error: ") and message in lines[0]
    assert result.stdout == ""
    assert not db.exists()


def test_train_still_refuses_a_key_its_config_lacks(tmp_path: Path) -> None:
    result = invoke("train", "--explore", "param", "--set", "anneal_length=5", "--db", str(tmp_path / "t.db"))
    assert result.exit_code == 2
    assert result.stderr.startswith(
        "error: --set anneal_length: param does not use this setting (eps-greedy does); settings are: "
    )


def test_cells_are_named_by_the_axis_that_sets_them_apart() -> None:
    cells = [
        default_config(agent, explorer, env, {}, 0)
        for agent, explorer, env in [
            ("dqn", "param", "Chain-v0"),
            ("dqn", "eps-greedy", "Chain-v0"),
            ("bootstrapped-dqn", "eps-greedy", "Chain-v0"),
            ("dqn", "eps-greedy", "Pong"),
        ]
    ]
    assert describe(cells, {3}) == "env Pong"
    assert describe(cells, {1, 2, 3}) == "explorer eps-greedy"
    assert describe(cells, {2}) == "agent bootstrapped-dqn"
    assert describe(cells, {1}) == "dqn + eps-greedy on Chain-v0"
    assert describe(cells, {0, 2}) == "dqn + param on Chain-v0; bootstrapped-dqn + eps-greedy on Chain-v0"
