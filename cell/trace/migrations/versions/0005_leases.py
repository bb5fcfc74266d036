"""Schema 5: the lease of the controller that holds each cell (table ``leases``); nothing else changes.

Revision ID: 0005
"""

from alembic import op

from cell.trace.schema import leases

revision = "0005"
down_revision = "0004"
branch_labels = None
depends_on = None


def upgrade() -> None:
    leases.create(op.get_bind())
    op.execute("UPDATE meta SET value='5' WHERE key='schema_version'")


def downgrade() -> None:
    raise NotImplementedError("the trace is only migrated forward")
