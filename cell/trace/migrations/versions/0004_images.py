"""Schema 4: the production images kept by the cell's image ring (table ``images``); nothing else changes.

Revision ID: 0004
"""

from alembic import op

from cell.trace.schema import images

revision = "0004"
down_revision = "0003"
branch_labels = None
depends_on = None


def upgrade() -> None:
    images.create(op.get_bind())  # with its index
    op.execute("UPDATE meta SET value='4' WHERE key='schema_version'")


def downgrade() -> None:
    raise NotImplementedError("the trace is only migrated forward")
