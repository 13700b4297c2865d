"""Alembic environment for pnoise.

``storage.migrate`` passes an open connection in ``config.attributes["connection"]`` and owns its
transaction. From the command line (``alembic -c storage/alembic.ini ...``) the URL comes from
``-x db=...``, else ``sqlalchemy.url`` in the ini, else ``PNOISE_DB`` / ``./pnoise.db``.
"""

from __future__ import annotations

from logging.config import fileConfig

from alembic import context
from sqlalchemy import create_engine
from sqlalchemy.engine import Connection

from storage.db import resolve_url
from storage.models import Base

config = context.config
if config.config_file_name is not None:  # command-line use only; pnoise keeps its own logging
    fileConfig(config.config_file_name)
target_metadata = Base.metadata


def _url() -> str:
    # resolve_url: a plain path means an SQLite file, as with `pnoise --db`.
    given = context.get_x_argument(as_dictionary=True).get("db") or config.get_main_option("sqlalchemy.url")
    return resolve_url(given)


def _configure(connection: Connection) -> None:
    context.configure(
        connection=connection,
        target_metadata=target_metadata,
        compare_type=True,
        # SQLite cannot ALTER most things: later migrations rewrite tables in "batch" mode.
        render_as_batch=connection.dialect.name == "sqlite",
    )


def run_migrations_offline() -> None:
    url = _url()
    context.configure(
        url=url,
        target_metadata=target_metadata,
        literal_binds=True,
        render_as_batch=url.startswith("sqlite"),
    )
    with context.begin_transaction():
        context.run_migrations()


def run_migrations_online() -> None:
    connection = config.attributes.get("connection")
    if connection is not None:
        _configure(connection)
        with context.begin_transaction():
            context.run_migrations()
        return
    engine = create_engine(_url())
    try:
        with engine.connect() as connection:
            _configure(connection)
            with context.begin_transaction():
                context.run_migrations()
    finally:
        engine.dispose()


if context.is_offline_mode():
    run_migrations_offline()
else:
    run_migrations_online()
