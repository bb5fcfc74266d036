"""Schema 8: an order keeps the approved recipe version it names and who cancelled it (columns
``orders.recipe_version`` and ``orders.cancelled_by``); nothing else changes.

Revision ID: 0008
"""

import sqlalchemy as sa
from alembic import op

revision = "0008"
down_revision = "0007"
branch_labels = None
depends_on = None

NEW_COLUMNS = (("recipe_version", sa.Integer), ("cancelled_by", sa.Text))


def upgrade() -> None:
    # 0007 creates ``orders`` from the current model, which has these columns already: add only what is missing
    have = {c["name"] for c in sa.inspect(op.get_bind()).get_columns("orders")}
    for name, kind in NEW_COLUMNS:
        if name not in have:
            op.add_column("orders", sa.Column(name, kind))
    op.execute("UPDATE meta SET value='8' WHERE key='schema_version'")


def downgrade() -> None:
    raise NotImplementedError("the trace is only migrated forward")
