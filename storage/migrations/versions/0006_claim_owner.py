"""Claims get a nullable ``owner``: a token naming one sweep cell's attempts (a Ray task and its
retries), so that a retry can take over the claim its killed attempt left active, while every
other sweep still skips the cell.

Revision ID: pnoise_0006
Revises: pnoise_0005
Create Date: 2025-07-20
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "pnoise_0006"
down_revision: str | None = "pnoise_0005"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    # Nullable without a default: existing claims read NULL (no owner: nobody takes them over),
    # and ADD COLUMN is instant in SQLite and PostgreSQL.
    op.add_column("claims", sa.Column("owner", sa.String(128), nullable=True))


def downgrade() -> None:
    # Not batch mode: on SQLite that copies the table, and the copy could lose the WHERE of the
    # partial unique index that keeps one held claim per cell. SQLite >= 3.35 drops a column in
    # place (as PostgreSQL does).
    op.drop_column("claims", "owner")
