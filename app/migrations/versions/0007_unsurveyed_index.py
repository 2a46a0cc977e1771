"""An index for the fleet station survey's candidates.

The survey job asks for the sessions with log entries their station evidence does not reflect
(``surveyed_seq < log_seq``), longest quiet first (``coalesce(last_batch_at, created_at)``).
A partial index on exactly those sessions, ordered by that time, answers it without reading
every session of the fleet: its size is the sessions waiting for the survey, not all of them.

Revision ID: 0007
Revises: 0006
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0007"
down_revision = "0006"
branch_labels = None
depends_on = None

_WAITING = "surveyed_seq < log_seq"


def upgrade() -> None:
    op.create_index(
        "ix_sessions_unsurveyed",
        "sessions",
        [sa.text("coalesce(last_batch_at, created_at)")],
        postgresql_where=sa.text(_WAITING),
        sqlite_where=sa.text(_WAITING),
    )


def downgrade() -> None:
    op.drop_index("ix_sessions_unsurveyed", table_name="sessions")
