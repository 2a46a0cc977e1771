"""Worker heartbeats (leases that recover in seconds) and id columns as long as the API allows.

Revision ID: 0003
Revises: 0002
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0003"
down_revision = "0002"
branch_labels = None
depends_on = None

# every column holding a session id (the API allows 128 characters; 0001 made them 64)
_SESSION_ID_TABLES = (
    "sessions",
    "batches",
    "keyframes",
    "frames",
    "ranges",
    "estimates",
    "trajectory_rows",
    "checkpoints",
)


def _resize(length: int) -> None:
    # SQLite does not enforce VARCHAR lengths: only PostgreSQL needs the change
    if op.get_bind().dialect.name != "postgresql":
        return
    for table in _SESSION_ID_TABLES:
        op.alter_column(table, "session_id", type_=sa.String(length=length))
    op.alter_column("sessions", "lease_owner", type_=sa.String(length=length))


def upgrade() -> None:
    op.create_table(
        "worker_beats",
        sa.Column("owner", sa.String(length=128), nullable=False),
        sa.Column("shard_index", sa.Integer(), nullable=True),
        sa.Column("shard_count", sa.Integer(), nullable=True),
        sa.Column("beat_at", sa.Float(), nullable=False),
        sa.PrimaryKeyConstraint("owner"),
    )
    _resize(128)


def downgrade() -> None:
    _resize(64)
    op.drop_table("worker_beats")
