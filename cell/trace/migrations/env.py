"""Alembic environment of the trace DB: always run by the program (``cell db upgrade``, or a cell opening its own
older SQLite file) on a connection it hands over; there is no alembic.ini."""

from alembic import context

from cell.trace.schema import metadata

connection = context.config.attributes["connection"]
context.configure(connection=connection, target_metadata=metadata, render_as_batch=True)
with context.begin_transaction():
    context.run_migrations()
