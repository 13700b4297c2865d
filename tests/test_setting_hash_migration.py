"""Revision pnoise_0007: runs get a ``setting_hash`` (the config hash without the seed) and a
``uuid``, both backfilled for stored runs. An old run's setting hash is the one a new run of the
same setting gets, whatever its seed; on SQLite and, where a server is given, PostgreSQL."""

from __future__ import annotations

import json
from pathlib import Path

from alembic import command
from sqlalchemy import create_engine, select, text

from pnoise_cli.config.run_config import setting_hash_of
from pnoise_cli.registry import resolve_config
from storage import migrate
from storage.db import open_database
from storage.models import Run
from tests.test_storage import HEAD_REVISION


def stored_configs() -> list[dict]:
    """Three stored chain configs: seeds 0 and 1 of one setting, and seed 0 of another (n=20)."""
    return [
        resolve_config("dqn", "param", "Chain-v0", {"n": n}, seed=seed).to_dict()
        for n, seed in ((10, 0), (10, 1), (20, 0))
    ]


def insert_at_0006(url: str, configs: list[dict]) -> None:
    engine = create_engine(url)
    with engine.begin() as conn:
        command.upgrade(migrate.alembic_config(conn), "pnoise_0006")
        for config in configs:
            conn.execute(
                text(
                    "INSERT INTO runs (agent, explorer, env_id, env_family, env_kwargs, env_key, seed,"
                    " config, config_hash, status, started, heartbeat, code_version, package_versions,"
                    " host, total_steps, train_episodes, solved) VALUES ('dqn', 'param', 'Chain-v0',"
                    " 'chain', '{}', 'Chain-v0', :seed, :config, :hash, 'finished', '2025-01-01',"
                    " '2025-01-01', 'old', '{}', 'h', 10, 1, false)"
                ),
                {"seed": config["seed"], "config": json.dumps(config), "hash": str(config["seed"]) * 64},
            )
    engine.dispose()


def check_backfill(url: str) -> None:
    configs = stored_configs()
    insert_at_0006(url, configs)
    with open_database(url) as database:
        with database.engine.connect() as conn:
            assert migrate.current_revisions(conn) == [HEAD_REVISION]
            assert migrate.schema_differences(conn) == []
        with database.session() as session:
            runs = session.scalars(select(Run).order_by(Run.id)).all()
            hashes = [run.setting_hash for run in runs]
            uuids = [run.uuid for run in runs]
    assert hashes == [setting_hash_of(config) for config in configs]
    assert hashes[0] == hashes[1] != hashes[2]  # the seed is left out, n is not
    # The backfill's rule is a new run's: a fresh config of the setting, any seed, hashes the same.
    assert hashes[0] == resolve_config("dqn", "param", "Chain-v0", {"n": 10}, seed=7).setting_hash()
    assert len(set(uuids)) == 3 and all(len(u) == 32 for u in uuids)


def test_backfill_on_sqlite(tmp_path: Path) -> None:
    check_backfill(f"sqlite:///{tmp_path / 'old.db'}")


def test_backfill_on_postgresql(postgres_url: str) -> None:
    check_backfill(postgres_url)


def test_downgrade_drops_both_columns(tmp_path: Path) -> None:
    path = tmp_path / "new.db"
    open_database(str(path)).close()
    engine = create_engine(f"sqlite:///{path}")
    with engine.begin() as conn:
        command.downgrade(migrate.alembic_config(conn), "pnoise_0006")
        columns = {row[1] for row in conn.execute(text("PRAGMA table_info(runs)"))}
    engine.dispose()
    assert "setting_hash" not in columns and "uuid" not in columns
