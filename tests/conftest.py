"""Shared fixtures: small real configs and real SQLite databases in a temporary folder."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from pnoise_cli.config.run_config import RunConfig
from pnoise_cli.registry import resolve_config
from storage.db import Database, open_database

# Small networks run fastest, and reproducibly, on one thread (as training does).
torch.set_num_threads(1)


@pytest.fixture
def db(tmp_path: Path) -> Database:
    database = open_database(str(tmp_path / "pnoise.db"))
    yield database
    database.close()


def chain_config(
    explorer: str = "param",
    agent: str = "dqn",
    n: int = 10,
    seed: int = 0,
    episodes: int = 30,
    **overrides: object,
) -> RunConfig:
    return resolve_config(agent, explorer, "Chain-v0", {"n": n}, seed, dict(overrides), episodes)
