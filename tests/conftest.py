"""Shared fixtures: small real configs, real SQLite databases in a temporary folder, and a fresh
schema on the real PostgreSQL server .ci/run starts (PNOISE_TEST_POSTGRES_URL)."""

from __future__ import annotations

import os
import signal
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest
import torch
from sqlalchemy import create_engine, make_url, text

from pnoise_cli.config.run_config import RunConfig
from pnoise_cli.registry import resolve_config
from storage.db import Database, open_database
from tests.markers import (
    SERVICE_FIXTURES,
    SERVICE_MODULES,
    SERVICES,
    SLOW_FIXTURES,
    SLOW_MODULES,
    SLOW_TESTS,
    require_marker,
)

POSTGRES_URL_ENV = "PNOISE_TEST_POSTGRES_URL"

# Small networks run fastest, and reproducibly, on one thread (as training does).
torch.set_num_threads(1)


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Mark the slow tests and those that need a service, from tests/markers.py's lists."""
    registered = {line.split(":")[0].strip() for line in config.getini("markers")}
    missing = ({"slow", "services"} | set(SERVICES)) - registered
    if missing:
        raise pytest.UsageError(f"markers {sorted(missing)} are not registered in pyproject.toml")
    for item in items:
        module = item.path.name
        function = getattr(item, "originalname", item.name)
        slow_fixtures = SLOW_FIXTURES.get(module, frozenset()) & set(getattr(item, "fixturenames", ()))
        if module in SLOW_MODULES or function in SLOW_TESTS.get(module, ()) or slow_fixtures:
            item.add_marker(pytest.mark.slow)
        services = {
            SERVICE_FIXTURES[name] for name in getattr(item, "fixturenames", ()) if name in SERVICE_FIXTURES
        }
        services |= {SERVICE_MODULES[module]} if module in SERVICE_MODULES else set()
        services |= {service for service in SERVICES if item.get_closest_marker(service)}
        for service in sorted(services):
            item.add_marker(getattr(pytest.mark, service))
        if services:
            item.add_marker(pytest.mark.services)
        # The README's test command runs on two pytest-xdist workers with --dist loadgroup. A
        # module's tests stay on one worker, so a module fixture that trains runs trains them once;
        # the tests that use the Ray head share one group, so two workers never queue sweeps on
        # its 2 CPUs at once (a Ray test waits on its cells within a timeout).
        item.add_marker(pytest.mark.xdist_group("ray" if "ray" in services else module))


#: SIGINT and SIGTERM as pytest's process had them at start.
SESSION_STOP_SIGNALS = {signum: signal.getsignal(signum) for signum in (signal.SIGINT, signal.SIGTERM)}


@pytest.fixture(autouse=True)
def stop_signals_as_the_session_had() -> None:
    """Each test starts with the SIGINT and SIGTERM handlers pytest's process started with. A run
    stopped in this process leaves both ignored on purpose (pnoise_cli.training.stopping: its
    process is ending, and nothing may cut short the writes that mark it interrupted); a later
    test that signals itself would otherwise find its SIGTERM ignored. Set before the test rather
    than restored after it, so a module-scoped fixture that stops a run (set up before this
    fixture) cannot leave them ignored for the rest of the session."""
    for signum, handler in SESSION_STOP_SIGNALS.items():
        signal.signal(signum, handler)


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


@pytest.fixture
def postgres_server_url(request: pytest.FixtureRequest) -> str:
    """The URL of the server PNOISE_TEST_POSTGRES_URL names, as given; the test is skipped without it."""
    require_marker(request, "postgres")
    url = os.environ.get(POSTGRES_URL_ENV)
    if not url:
        pytest.skip(
            f"set {POSTGRES_URL_ENV} (e.g. postgresql+psycopg://postgres@127.0.0.1:54329/pnoise_test)"
        )
    return url


@pytest.fixture
def postgres_url(postgres_server_url: str) -> Iterator[str]:
    """A fresh schema on the server named by PNOISE_TEST_POSTGRES_URL, dropped afterwards."""
    url = postgres_server_url
    schema = f"pnoise_test_{uuid.uuid4().hex[:12]}"
    admin = create_engine(url)
    with admin.begin() as conn:
        conn.execute(text(f'CREATE SCHEMA "{schema}"'))
    # Every connection of the database under test works in the new schema only.
    yield (
        make_url(url)
        .update_query_dict({"options": f"-csearch_path={schema}"})
        .render_as_string(hide_password=False)
    )
    with admin.begin() as conn:
        conn.execute(text(f'DROP SCHEMA "{schema}" CASCADE'))
    admin.dispose()
