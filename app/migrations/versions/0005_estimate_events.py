"""A monotonic event number on stored estimates, for the pose event streams.

Every stored estimate gets ``event_seq`` from one counter row (``event_counter``), taken as the
last statement of the worker's store transaction: the row lock makes concurrent stores commit in
counter order (PostgreSQL), and SQLite has one writer anyway, so a reader that has seen number
E has seen every estimate numbered below E. The poller of each API process reads the estimates
numbered above the last it saw (``ix_estimates_event_seq``), whatever the number of clients or
the length of the drives. Existing estimates are numbered here.

Revision ID: 0005
Revises: 0004
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0005"
down_revision = "0004"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.add_column("estimates", sa.Column("event_seq", sa.BigInteger(), nullable=True))
    op.create_index("ix_estimates_event_seq", "estimates", ["event_seq"])
    op.create_table(
        "event_counter",
        sa.Column("name", sa.String(length=32), nullable=False),
        sa.Column("value", sa.BigInteger(), nullable=False),
        sa.PrimaryKeyConstraint("name"),
    )
    bind = op.get_bind()
    ids = [r[0] for r in bind.execute(sa.text("SELECT session_id FROM estimates ORDER BY 1"))]
    if ids:
        bind.execute(
            sa.text("UPDATE estimates SET event_seq = :n WHERE session_id = :sid"),
            [{"n": n, "sid": sid} for n, sid in enumerate(ids, start=1)],
        )
    bind.execute(
        sa.text("INSERT INTO event_counter (name, value) VALUES ('estimates', :n)"), {"n": len(ids)}
    )


def downgrade() -> None:
    op.drop_table("event_counter")
    op.drop_index("ix_estimates_event_seq", table_name="estimates")
    op.drop_column("estimates", "event_seq")
