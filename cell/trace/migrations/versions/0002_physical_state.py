"""Schema 2: the physical state (pallets, slots, cell state, write-ahead intents, operator actions).

Revision ID: 0002
"""

from alembic import op

from cell.trace.legacy import SCHEMA_2_ADDED

revision = "0002"
down_revision = "0001"
branch_labels = None
depends_on = None


def upgrade() -> None:
    for statement in filter(str.strip, SCHEMA_2_ADDED.split(";")):
        op.execute(statement)
    op.execute("UPDATE meta SET value='2' WHERE key='schema_version'")


def downgrade() -> None:
    raise NotImplementedError("the trace is only migrated forward")
