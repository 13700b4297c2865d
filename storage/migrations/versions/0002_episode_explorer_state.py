"""Episodes get an ``explorer_state`` JSON column: each explorer's per-episode numbers, so that a
new explorer needs no migration of its own.

Revision ID: pnoise_0002
Revises: pnoise_0001
Create Date: 2025-06-01
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "pnoise_0002"
down_revision: str | None = "pnoise_0001"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    # Nullable and without a default: existing rows read NULL ("not recorded"), and adding it is
    # a plain ALTER TABLE ... ADD COLUMN in SQLite and PostgreSQL, instant on a large table.
    op.add_column("episodes", sa.Column("explorer_state", sa.JSON(), nullable=True))


def downgrade() -> None:
    # Batch mode: SQLite before 3.35 cannot drop a column, Alembic copies the table instead.
    with op.batch_alter_table("episodes") as batch:
        batch.drop_column("explorer_state")
