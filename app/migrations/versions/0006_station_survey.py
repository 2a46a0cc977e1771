"""The fleet surveys its stations: unsurveyed and roughly surveyed stations, the sessions'
evidence about them, and the fleet's estimates.

``stations.x`` and ``stations.y`` may be null (an unsurveyed station: its ranges are stored
and become evidence), and ``stations.covariance_json`` holds a rough survey's 2x2 covariance
(m^2; null: the coordinates are exact). ``station_evidence`` keeps what each resolved session
measured of each station it did not take as known (one row per session and station, deleted
with the session), ``station_estimates`` the fleet's estimate of each station (a version
number, the estimate's JSON, when it was computed, and since when it is out of date), and
``sessions.surveyed_seq`` the log entry up to which a session's evidence was taken.

Revision ID: 0006
Revises: 0005
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0006"
down_revision = "0005"
branch_labels = None
depends_on = None


def upgrade() -> None:
    # SQLite cannot drop NOT NULL in place: the batch rebuilds the stations table (no foreign
    # key points at it, so nothing cascades); PostgreSQL alters the columns
    with op.batch_alter_table("stations") as batch:
        batch.alter_column("x", existing_type=sa.Float(), nullable=True)
        batch.alter_column("y", existing_type=sa.Float(), nullable=True)
        batch.add_column(sa.Column("covariance_json", sa.Text(), nullable=True))
    # ADD COLUMN with a default, not a table rebuild (see 0004)
    op.add_column(
        "sessions",
        sa.Column("surveyed_seq", sa.Integer(), nullable=False, server_default="0"),
    )
    op.create_table(
        "station_evidence",
        sa.Column("session_id", sa.String(length=200), nullable=False),
        sa.Column("station_id", sa.String(length=128), nullable=False),
        sa.Column("tenant", sa.String(length=64), nullable=False),
        sa.Column("evidence_json", sa.Text(), nullable=False),
        sa.Column("created_at", sa.Float(), nullable=False),
        sa.ForeignKeyConstraint(["session_id"], ["sessions.session_id"], ondelete="CASCADE"),
        sa.PrimaryKeyConstraint("session_id", "station_id"),
    )
    op.create_index(
        "ix_station_evidence_station", "station_evidence", ["tenant", "station_id", "created_at"]
    )
    op.create_table(
        "station_estimates",
        sa.Column("tenant", sa.String(length=64), nullable=False),
        sa.Column("station_id", sa.String(length=128), nullable=False),
        sa.Column("version", sa.Integer(), nullable=False, server_default="0"),
        sa.Column("estimate_json", sa.Text(), nullable=True),
        sa.Column("computed_at", sa.Float(), nullable=True),
        sa.Column("dirty_since", sa.Float(), nullable=True),
        sa.PrimaryKeyConstraint("tenant", "station_id"),
    )
    op.create_index("ix_station_estimates_dirty", "station_estimates", ["dirty_since"])


def downgrade() -> None:
    """Back to 0005: the evidence and estimates are dropped (derived state), and so are the
    unsurveyed stations (the old schema cannot hold a station without coordinates)."""
    op.drop_index("ix_station_estimates_dirty", table_name="station_estimates")
    op.drop_table("station_estimates")
    op.drop_index("ix_station_evidence_station", table_name="station_evidence")
    op.drop_table("station_evidence")
    op.drop_column("sessions", "surveyed_seq")
    op.execute("DELETE FROM stations WHERE x IS NULL OR y IS NULL")
    with op.batch_alter_table("stations") as batch:
        batch.drop_column("covariance_json")
        batch.alter_column("x", existing_type=sa.Float(), nullable=False)
        batch.alter_column("y", existing_type=sa.Float(), nullable=False)
