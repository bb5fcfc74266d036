"""Schema 1: lots, parts, steps, alarms, PackML state visits (the cell's first trace file).

Revision ID: 0001
"""

from alembic import op

from cell.trace.legacy import SCHEMA_1

revision = "0001"
down_revision = None
branch_labels = None
depends_on = None


def upgrade() -> None:
    for statement in filter(str.strip, SCHEMA_1.split(";")):
        op.execute(statement)
    op.execute("INSERT INTO meta(key, value) VALUES ('schema_version', '1')")


def downgrade() -> None:
    raise NotImplementedError("schema 1 is the first")
