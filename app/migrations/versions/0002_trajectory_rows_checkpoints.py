"""Trajectory rows and estimator checkpoints instead of one trajectory document per estimate.

Revision ID: 0002
Revises: 0001
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0002"
down_revision = "0001"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "trajectory_rows",
        sa.Column("session_id", sa.String(length=64), nullable=False),
        sa.Column("t", sa.Float(), nullable=False),
        sa.Column("x", sa.Float(), nullable=True),
        sa.Column("y", sa.Float(), nullable=True),
        sa.Column("phi", sa.Float(), nullable=True),
        sa.Column("nav_x", sa.Float(), nullable=False),
        sa.Column("nav_y", sa.Float(), nullable=False),
        sa.Column("nav_phi", sa.Float(), nullable=False),
        sa.Column("covariance_json", sa.Text(), nullable=True),
        sa.Column("log_seq", sa.Integer(), nullable=False),
        sa.ForeignKeyConstraint(["session_id"], ["sessions.session_id"], ondelete="CASCADE"),
        sa.PrimaryKeyConstraint("session_id", "t"),
    )
    op.create_table(
        "checkpoints",
        sa.Column("session_id", sa.String(length=64), nullable=False),
        sa.Column("log_seq", sa.Integer(), nullable=False),
        sa.Column("created_at", sa.Float(), nullable=False),
        sa.Column("state_json", sa.Text(), nullable=False),
        sa.ForeignKeyConstraint(["session_id"], ["sessions.session_id"], ondelete="CASCADE"),
        sa.PrimaryKeyConstraint("session_id"),
    )
    # the worker reads a session's log entries after a sequence number (after its checkpoint,
    # or the entries new since its last pass): without these, a scan of the session's rows
    for table in ("keyframes", "ranges", "frames"):
        op.create_index(f"ix_{table}_session_seq", table, ["session_id", "seq"])
    op.create_index("ix_trajectory_rows_session_seq", "trajectory_rows", ["session_id", "log_seq"])
    # estimates are derived state: drop them (workers re-estimate every session from its log,
    # writing trajectory rows) together with the old whole-trajectory column
    op.execute("DELETE FROM estimates")
    op.execute("UPDATE sessions SET estimated_seq = 0, dirty_since = last_batch_at")
    with op.batch_alter_table("estimates", schema=None) as batch_op:
        batch_op.drop_column("trajectory_json")


def downgrade() -> None:
    with op.batch_alter_table("estimates", schema=None) as batch_op:
        batch_op.add_column(
            sa.Column("trajectory_json", sa.Text(), nullable=False, server_default="{}")
        )
    op.drop_index("ix_trajectory_rows_session_seq", table_name="trajectory_rows")
    for table in ("keyframes", "ranges", "frames"):
        op.drop_index(f"ix_{table}_session_seq", table_name=table)
    op.drop_table("checkpoints")
    op.drop_table("trajectory_rows")
