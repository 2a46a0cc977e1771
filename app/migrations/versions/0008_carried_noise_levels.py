"""Noise levels carried from a vehicle's drives to its next ones.

``vehicles.noise_json``: the sigma scales (range, VO translation, VO heading) that the newest
of the vehicle's calibrated solves found, with the session they came from and when;
``sessions.noise_json``: the levels a session was created with (the vehicle's at that
moment), so that its estimate stays a function of its own record and log.

Revision ID: 0008
Revises: 0007
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0008"
down_revision = "0007"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("vehicles") as batch:
        batch.add_column(sa.Column("noise_json", sa.Text(), nullable=True))
    with op.batch_alter_table("sessions") as batch:
        batch.add_column(sa.Column("noise_json", sa.Text(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("sessions") as batch:
        batch.drop_column("noise_json")
    with op.batch_alter_table("vehicles") as batch:
        batch.drop_column("noise_json")
