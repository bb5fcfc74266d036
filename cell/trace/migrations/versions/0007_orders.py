"""Schema 7: the production orders of a served cell (table ``orders``); nothing else changes.

Revision ID: 0007
"""

from alembic import op

from cell.trace.schema import orders

revision = "0007"
down_revision = "0006"
branch_labels = None
depends_on = None


def upgrade() -> None:
    orders.create(op.get_bind())
    op.execute("UPDATE meta SET value='7' WHERE key='schema_version'")


def downgrade() -> None:
    raise NotImplementedError("the trace is only migrated forward")
