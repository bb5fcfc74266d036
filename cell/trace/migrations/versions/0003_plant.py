"""Schema 3: the shared model for a plant of cells: a cell id in every row and key, sync marks, report indexes.

Every table of schema 2 is renamed aside, created anew from the model and refilled with its rows, which get
the cell id of the cell that upgrades (``cell db upgrade --cell NAME``; a cell opening its own older file gives
its config's name). The same steps run on SQLite and PostgreSQL.

Revision ID: 0003
"""

import sqlalchemy as sa
from alembic import context, op

from cell.trace.schema import SCHEMA_3_CELL_TABLES as CELL_TABLES
from cell.trace.schema import sync_marks

revision = "0003"
down_revision = "0002"
branch_labels = None
depends_on = None


def upgrade() -> None:
    cell_id = context.config.attributes.get("cell_id") or "cell"
    bind = op.get_bind()
    for table in CELL_TABLES:
        op.rename_table(table.name, f"{table.name}_v2")
    # Schema 4 left these tables as they were (it only adds images): the model's tables are schema 3's.
    for table in (*CELL_TABLES, sync_marks):
        table.create(bind)
    for table in CELL_TABLES:
        cols = ", ".join(c.name for c in table.columns if c.name != "cell_id")
        bind.execute(
            sa.text(f"INSERT INTO {table.name} (cell_id, {cols}) SELECT :cell, {cols} FROM {table.name}_v2"),
            {"cell": cell_id},
        )
    for table in reversed(CELL_TABLES):
        op.drop_table(f"{table.name}_v2")
    op.execute("UPDATE meta SET value='3' WHERE key='schema_version'")


def downgrade() -> None:
    raise NotImplementedError("the trace is only migrated forward")
