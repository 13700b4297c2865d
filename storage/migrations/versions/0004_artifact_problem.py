"""Checkpoints and recordings get a nullable ``problem`` column: what ``pnoise verify --repair``
found wrong with the file (missing, truncated, another sha256), so that a damaged artifact is
marked in its row while the row, and the results that refer to it, stay.

Revision ID: pnoise_0004
Revises: pnoise_0003
Create Date: 2025-06-20
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "pnoise_0004"
down_revision: str | None = "pnoise_0003"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

TABLES = ("checkpoints", "recordings")


def upgrade() -> None:
    # Nullable without a default: existing rows read NULL ("no problem recorded"), and the column
    # is a plain ALTER TABLE ... ADD COLUMN in SQLite and PostgreSQL, instant on a large table.
    for table in TABLES:
        op.add_column(table, sa.Column("problem", sa.Text(), nullable=True))


def downgrade() -> None:
    # Batch mode: SQLite before 3.35 cannot drop a column, Alembic copies the table instead.
    for table in TABLES:
        with op.batch_alter_table(table) as batch:
            batch.drop_column("problem")
