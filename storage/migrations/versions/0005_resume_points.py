"""Resumable runs: checkpoints get a ``kind`` (``policy``, what `pnoise eval` loads, or
``resume``, the whole state `pnoise resume` continues from), and runs a nullable ``resumes`` JSON
column listing each time the run was resumed (and whether by other code, with ``--force``).

Revision ID: pnoise_0005
Revises: pnoise_0004
Create Date: 2025-07-15
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "pnoise_0005"
down_revision: str | None = "pnoise_0004"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    # A server default: every existing checkpoint is a policy checkpoint, and ADD COLUMN with a
    # constant default is instant in SQLite and PostgreSQL (no table rewrite).
    op.add_column("checkpoints", sa.Column("kind", sa.String(16), nullable=False, server_default="policy"))
    # Nullable without a default: existing runs read NULL ("never resumed").
    op.add_column("runs", sa.Column("resumes", sa.JSON(), nullable=True))


def downgrade() -> None:
    # Resume checkpoints mean nothing to an older pnoise (its `eval` would load one as a policy).
    op.execute("DELETE FROM checkpoints WHERE kind = 'resume'")
    # Not batch mode for runs: on SQLite that copies the table and drops the old one, and with
    # foreign keys on the DROP would cascade to every episode. SQLite >= 3.35 drops a column in
    # place (as PostgreSQL does).
    op.drop_column("runs", "resumes")
    # Batch mode: SQLite before 3.35 cannot drop a column, Alembic copies the table instead.
    with op.batch_alter_table("checkpoints") as batch:
        batch.drop_column("kind")
