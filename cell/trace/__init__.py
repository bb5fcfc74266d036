"""The trace wing: what the cell remembers (parts, steps, alarms, pallets) on SQLite or PostgreSQL.

The face below is what the rest of the cell uses; the rooms behind it are ``db`` (:class:`TraceDB`, composed of
its jobs: ``store`` the connection and transactions, with ``outbox`` a spool's changes numbered for its
forwarder, ``records`` the typed rows, ``lots``, ``parts``, ``events`` and ``physical``), ``port`` (the calls
the runner makes, :class:`TracePort`), ``schema`` (the one SQLAlchemy model), ``engine`` (how a trace is opened;
where it lives and its schema version are in :mod:`cell.trace_target`, outside the wing, which loads SQLAlchemy), ``writer`` (the writer thread off the control loop, with ``calls`` the calls it takes,
one class a job), ``mark`` (the intent mark), ``sync`` (the plant spool and forwarder), ``legacy`` (schemas 1
and 2 as history), ``where`` (one cell's trace from its config), ``pgserver`` (a throwaway PostgreSQL for tests
and benchmarks) and ``migrations/`` (the Alembic revisions).
"""

from cell.trace.db import TraceDB, TraceError, open_reader
from cell.trace.engine import TraceTarget, parse_target
from cell.trace.port import TracePort
from cell.trace.where import CellTrace, for_command, resolve
from cell.trace.writer import TraceWriteFailed, TraceWriter

__all__ = [
    "CellTrace",
    "TraceDB",
    "TraceError",
    "TracePort",
    "TraceTarget",
    "TraceWriteFailed",
    "TraceWriter",
    "for_command",
    "open_reader",
    "parse_target",
    "resolve",
]
