"""Runs get a ``setting_hash`` (the config hash without the seed: the runs of one setting share
it, so compare and report group seeds by it) and a ``uuid`` (a stable unique id that survives
`pnoise export` and `pnoise import`, where ``id`` is only a row number of one database). Both are
backfilled for every stored run: the setting hash from the run's stored config, with the same
function new runs use, so an old run and a new one of the same setting share it.

Revision ID: pnoise_0007
Revises: pnoise_0006
Create Date: 2026-12-24
"""

from __future__ import annotations

from collections.abc import Sequence
from uuid import uuid4

import sqlalchemy as sa
from alembic import op

# The one rule of what a setting is (RESULT_NEUTRAL and ADDED_LATER keys left out, as in the
# config hash): a leaf module that imports nothing but pnoise_cli.errors. A frozen copy here
# would drift from the rule that new runs are hashed with.
from pnoise_cli.config.run_config import setting_hash_of

revision: str = "pnoise_0007"
down_revision: str | None = "pnoise_0006"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

#: Rows read and updated per round trip while backfilling.
BATCH = 1000


def upgrade() -> None:
    # Nullable, no default: ADD COLUMN is instant in SQLite and PostgreSQL (no table rewrite, and
    # on SQLite no copy of runs, whose DROP would cascade to every episode).
    op.add_column("runs", sa.Column("setting_hash", sa.String(64), nullable=True))
    op.add_column("runs", sa.Column("uuid", sa.String(32), nullable=True))
    runs = sa.table(
        "runs",
        sa.column("id", sa.Integer),
        sa.column("config", sa.JSON),
        sa.column("setting_hash", sa.String),
        sa.column("uuid", sa.String),
    )
    bind = op.get_bind()
    last = 0
    while True:
        rows = bind.execute(
            sa.select(runs.c.id, runs.c.config).where(runs.c.id > last).order_by(runs.c.id).limit(BATCH)
        ).all()
        if not rows:
            break
        bind.execute(
            runs.update().where(runs.c.id == sa.bindparam("run_id")),
            [
                {"run_id": i, "setting_hash": setting_hash_of(config), "uuid": uuid4().hex}
                for i, config in rows
            ],
        )
        last = rows[-1].id
    op.create_index("ix_runs_setting_hash", "runs", ["setting_hash"])
    op.create_index("ix_runs_uuid", "runs", ["uuid"], unique=True)


def downgrade() -> None:
    op.drop_index("ix_runs_uuid", table_name="runs")
    op.drop_index("ix_runs_setting_hash", table_name="runs")
    # Not batch mode: on SQLite that copies runs and drops the old table, whose DROP would cascade
    # to every episode. SQLite >= 3.35 drops a column in place (as PostgreSQL does).
    op.drop_column("runs", "uuid")
    op.drop_column("runs", "setting_hash")
