"""Cells claimed in the database: a ``claims`` table with a unique partial index on the cells
held (claims active or done), so that two sweeps cannot both train one cell; seeds become 64-bit
on PostgreSQL (BIGINT), as SQLite's INTEGER already is.

Revision ID: pnoise_0003
Revises: pnoise_0002
Create Date: 2025-07-01
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "pnoise_0003"
down_revision: str | None = "pnoise_0002"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

# The cells held: at most one claim per config hash in these states (models.Claim).
HELD = sa.text("state IN ('active', 'done')")


def upgrade() -> None:
    # A table of its own rather than a unique index on runs: existing databases can hold several
    # finished runs of one config (made before claims existed), which such an index would refuse,
    # and `pnoise train` may run a config again on purpose; only sweeps claim cells.
    op.create_table(
        "claims",
        sa.Column("id", sa.Integer(), primary_key=True, autoincrement=True),
        sa.Column("config_hash", sa.String(64), nullable=False),
        sa.Column("seed", sa.BigInteger().with_variant(sa.Integer(), "sqlite"), nullable=False),
        sa.Column("state", sa.String(16), nullable=False),
        sa.Column("run_id", sa.Integer(), sa.ForeignKey("runs.id", ondelete="SET NULL"), nullable=True),
        sa.Column("host", sa.String(256), nullable=False),
        sa.Column("pid", sa.Integer(), nullable=False),
        sa.Column("claimed", sa.DateTime(), nullable=False),
        sa.Column("heartbeat", sa.DateTime(), nullable=False),
        sa.Column("ended", sa.DateTime(), nullable=True),
    )
    op.create_index("ix_claims_run_id", "claims", ["run_id"])
    op.create_index(
        "uq_claims_held_cell",
        "claims",
        ["config_hash"],
        unique=True,
        sqlite_where=HELD,
        postgresql_where=HELD,
    )
    if op.get_bind().dialect.name == "postgresql":
        # Only PostgreSQL: on SQLite the column is already 64-bit, and changing its type there
        # would copy the runs table (batch mode), whose DROP with foreign keys on would cascade.
        op.alter_column("runs", "seed", type_=sa.BigInteger(), existing_type=sa.Integer())


def downgrade() -> None:
    if op.get_bind().dialect.name == "postgresql":
        op.alter_column("runs", "seed", type_=sa.Integer(), existing_type=sa.BigInteger())
    op.drop_index("uq_claims_held_cell", table_name="claims")
    op.drop_index("ix_claims_run_id", table_name="claims")
    op.drop_table("claims")
