"""Session ids scoped by tenant: the client's id in ``client_id``, unique per tenant.

Until now the client's session id was the primary key, one namespace for every tenant: another
tenant's create of the same id got a 409 (and learnt that it exists) or took an id the owner
would use. From here the key (``session_id``) is internal: ``<tenant>/<client id>`` for new
sessions, the old id for existing ones (kept as they are, every child row included), and the
API finds a session by ``(tenant, client_id)``.

Revision ID: 0004
Revises: 0003
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0004"
down_revision = "0003"
branch_labels = None
depends_on = None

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
    # an internal key holds the tenant (64), "/" and the client's id (128); SQLite does not
    # enforce VARCHAR lengths
    if op.get_bind().dialect.name != "postgresql":
        return
    for table in _SESSION_ID_TABLES:
        op.alter_column(table, "session_id", type_=sa.String(length=length))


def upgrade() -> None:
    _resize(200)
    # ADD COLUMN with a default, not a table rebuild: SQLite would drop the old sessions
    # table, and with foreign keys on, cascade that to every child row
    op.add_column(
        "sessions",
        sa.Column("client_id", sa.String(length=128), nullable=False, server_default=""),
    )
    op.execute("UPDATE sessions SET client_id = session_id")
    op.create_index("ux_sessions_tenant_client", "sessions", ["tenant", "client_id"], unique=True)


def downgrade() -> None:
    op.drop_index("ux_sessions_tenant_client", table_name="sessions")
    op.drop_column("sessions", "client_id")
    _resize(128)
