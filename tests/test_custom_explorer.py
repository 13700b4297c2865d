"""A new explorer is its module, one registry line and a test: this file is all three. It
defines an explorer (config with ``check()``, class, spec), registers it, and trains with it
through the training loop and the CLI, touching no other file. What it reports in ``state()``
lands in the episodes' ``explorer_state`` column without any migration."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from sqlalchemy import select
from typer.testing import CliRunner

from pnoise_cli.agents.base import Agent
from pnoise_cli.cli.app import app
from pnoise_cli.errors import UsageError
from pnoise_cli.explorers.base import Explorer
from pnoise_cli.explorers.spec import ExplorerSpec
from pnoise_cli.registry import EXPLORERS, register_explorer, resolve_config, unregister_explorer
from pnoise_cli.training.loop import train
from storage.db import Database, open_database
from storage.models import Episode

# -- the explorer's module ------------------------------------------------------------------------


@dataclass
class CoinFlipConfig:
    """With probability ``p_random`` a uniformly random action, else the agent's own."""

    p_random: float = 0.5

    def check(self) -> None:
        if not 0 <= self.p_random <= 1:
            raise UsageError(
                f"--set explorer.p_random={self.p_random!r} is out of range: a probability, in [0, 1]"
            )


class CoinFlip(Explorer):
    def __init__(self, agent: Agent, rng: np.random.Generator, config: CoinFlipConfig) -> None:
        super().__init__(agent, rng)
        self.config = config
        self.random_actions = 0

    def select_action(self, obs: np.ndarray) -> Any:
        if self.rng.random() < self.config.p_random:
            self.random_actions += 1
            return self.agent.random_action(self.rng)
        return self.agent.behaviour_action(obs)

    def state(self) -> dict[str, float | None]:
        return {"random_actions": float(self.random_actions)}


SPEC: ExplorerSpec[CoinFlipConfig] = ExplorerSpec(
    name="coin-flip",
    summary="a random action with probability p_random (a test explorer)",
    action_kinds=("discrete",),
    config_type=CoinFlipConfig,
    factory=lambda agent, config, seeds: CoinFlip(agent, seeds.explorer, config),
)

# -- the test -------------------------------------------------------------------------------------


@pytest.fixture
def registered() -> Iterator[ExplorerSpec[CoinFlipConfig]]:
    register_explorer(SPEC)  # the one registry line (pnoise_cli/registry/explorers.py)
    try:
        yield SPEC
    finally:
        unregister_explorer(SPEC.name)
    assert SPEC.name not in EXPLORERS


def explorer_states(db: Database, phase: str = "train") -> list[dict[str, Any] | None]:
    with db.session() as session:
        query = select(Episode.explorer_state).where(Episode.phase == phase).order_by(Episode.index)
        return list(session.scalars(query))


def test_it_trains_through_the_loop(registered: ExplorerSpec[CoinFlipConfig], db: Database) -> None:
    config = resolve_config("dqn", "coin-flip", "Chain-v0", {"n": 5}, 0, {"p_random": 0.3}, episodes=6)
    assert config.explorer == CoinFlipConfig(p_random=0.3)
    result = train(config, db, show_progress=False)
    assert result.train_episodes == 6
    states = explorer_states(db)
    assert len(states) == 6 and all(s is not None and set(s) == {"random_actions"} for s in states)
    counts = [s["random_actions"] for s in states if s is not None]
    assert counts[0] == 0.0 and counts == sorted(counts) and counts[-1] > 0  # taken at each start


def test_it_trains_through_the_cli(registered: ExplorerSpec[CoinFlipConfig], tmp_path: Path) -> None:
    path = tmp_path / "pnoise.db"
    runner = CliRunner()
    args = ["train", "--explore", "coin-flip", "--env-kwarg", "n=5", "--episodes", "4", "--db", str(path)]
    result = runner.invoke(app, [*args, "--quiet"], catch_exceptions=False)
    assert result.exit_code == 0, result.output
    with open_database(str(path)) as database:
        states = explorer_states(database)
    assert len(states) == 4 and all(s is not None and "random_actions" in s for s in states)
    listed = runner.invoke(app, ["list"], catch_exceptions=False)
    assert "coin-flip" in listed.output


def test_its_check_is_one_line_and_exit_2(registered: ExplorerSpec[CoinFlipConfig], tmp_path: Path) -> None:
    args = ["train", "--explore", "coin-flip", "--set", "p_random=2", "--db", str(tmp_path / "pnoise.db")]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 2
    assert result.output.strip().splitlines() == [
        "error: --set explorer.p_random=2.0 is out of range: a probability, in [0, 1]"
    ]


def test_a_continuous_env_is_refused_by_its_action_kinds(registered: ExplorerSpec[CoinFlipConfig]) -> None:
    with pytest.raises(UsageError, match="coin-flip works on discrete actions"):
        resolve_config("ddpg", "coin-flip", "HalfCheetah-v5", {}, 0)
