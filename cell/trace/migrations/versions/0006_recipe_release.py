"""Schema 6: the recipe versions and their qualifications and approvals (tables ``recipe_versions`` and
``recipe_events``, :mod:`cell.recipe_release`); nothing else changes.

Revision ID: 0006
"""

from alembic import op

from cell.trace.schema import recipe_events, recipe_versions

revision = "0006"
down_revision = "0005"
branch_labels = None
depends_on = None


def upgrade() -> None:
    recipe_versions.create(op.get_bind())
    recipe_events.create(op.get_bind())  # with its index
    op.execute("UPDATE meta SET value='6' WHERE key='schema_version'")


def downgrade() -> None:
    raise NotImplementedError("the trace is only migrated forward")
