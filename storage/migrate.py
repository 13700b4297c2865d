"""Alembic, driven from code: the migrations shipped in ``storage/migrations`` applied to a connection.

The configuration is built here rather than read from an ``alembic.ini`` so that opening a
database works from any working directory and from an installed package.
"""

from __future__ import annotations

from functools import cache
from pathlib import Path
from typing import Any

from alembic import command
from alembic.autogenerate import compare_metadata
from alembic.config import Config
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy.engine import Connection

from storage.models import Base

MIGRATIONS_DIR = Path(__file__).resolve().parent / "migrations"
VERSION_TABLE = "alembic_version"
# Every pnoise revision id starts with this, so a database from a newer pnoise is recognised as
# ours (and told to upgrade) rather than as some other application's alembic database.
REVISION_PREFIX = "pnoise_"
# Key of the PostgreSQL advisory lock held while migrating (any constant unique to pnoise).
ADVISORY_LOCK_KEY = 0x706E6F697365  # "pnoise" in ASCII


def alembic_config(connection: Connection | None = None) -> Config:
    """An Alembic config for the shipped migrations; env.py uses ``connection`` when given."""
    config = Config()
    # configparser interpolates "%": escape it in case the install path contains one.
    config.set_main_option("script_location", str(MIGRATIONS_DIR).replace("%", "%%"))
    if connection is not None:
        config.attributes["connection"] = connection
    return config


@cache
def known_revisions() -> frozenset[str]:
    """Revision ids this version of pnoise ships."""
    script = ScriptDirectory.from_config(alembic_config())
    return frozenset(rev.revision for rev in script.walk_revisions())


def is_pnoise_revision(revision: str) -> bool:
    return revision.startswith(REVISION_PREFIX)


def is_known_revision(revision: str) -> bool:
    return revision in known_revisions()


def current_revisions(conn: Connection) -> list[str]:
    """The revisions recorded in the database (empty when it has no version table)."""
    return list(MigrationContext.configure(conn).get_current_heads())


def migration_context(conn: Connection) -> MigrationContext:
    """A context configured like env.py's, for comparing the live schema with the models."""
    return MigrationContext.configure(
        conn, opts={"compare_type": True, "render_as_batch": conn.dialect.name == "sqlite"}
    )


def schema_differences(conn: Connection) -> list[Any]:
    """Alembic autogenerate's differences between the database and ``models.Base.metadata``."""
    return list(compare_metadata(migration_context(conn), Base.metadata))


def upgrade_head(conn: Connection) -> None:
    """Apply all pending migrations inside the caller's transaction on ``conn``."""
    command.upgrade(alembic_config(conn), "head")


def stamp_head(conn: Connection) -> None:
    """Record the newest revision without running migrations (for a schema already in place)."""
    command.stamp(alembic_config(conn), "head")
