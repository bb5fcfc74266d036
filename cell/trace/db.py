"""Traceability database: every part recorded exactly once, on SQLite (the cell's file) or PostgreSQL (a plant).

Tables (the model is :mod:`cell.trace.schema`; every row carries the cell id, the cell config's ``name``):

* ``lots``: one production order: recipe name + digest, classifier model version, target parts, start
  and end times, the PackML state it ended in, the ideal cycle time used for OEE.
* ``parts``: one row per washer, key ``"<lot>-<n>"`` (n from 1); where it was seen and picked
  (px, feeder mm, robot pose), its orientation and tooth measurements, the verdict
  (good / reject / lost / unknown), its defects, and where it went (pallet slot or reject bin).
* ``part_steps``: start/end time and outcome of every workflow step of a part.
* ``alarms``: raised and cleared alarms (PackML alarm data: code, category, message, times).
* ``state_changes``: one row per PackML state visit of a lot (state, step it left from, entry time,
  duration); the report's state times and OEE come from here.
* the physical state (pallets, slots, reject bin, gripper, write-ahead intents, operator actions).

A :class:`TraceDB` is one cell's view: it reads and writes the rows of its ``cell_id`` only, so many cells
share one server database. Durability: on SQLite a WAL journal with ``synchronous=FULL`` and one transaction per
API call (or per :meth:`TraceDB.transaction` block), so a crash loses at most the step in progress. After a
restart :meth:`TraceDB.reconcile` marks parts that were in flight as ``unknown`` for the operator to confirm.

``spool=True`` makes the DB a cell's local spool for a plant server: every row change is also appended, in the
same transaction, to an ``outbox`` that :mod:`cell.trace.sync` replays on the server in order.

Times are seconds since the epoch (``time.time``) unless the caller passes its own. JSON columns hold
UTF-8 JSON text. Single-threaded like the controller that owns it: one connection, one thread.
"""

from __future__ import annotations

from pathlib import Path

from cell.trace.legacy import SCHEMA_1 as _SCHEMA  # noqa: F401 - the schema-1 DDL, for tests of old files
from cell.trace.lots import LotRecords
from cell.trace.physical import PhysicalRecords
from cell.trace.records import (  # noqa: F401 - the rows and the error are part of this module's interface
    DEFAULT_CELL_ID,
    FINAL_STATUSES,
    PART_FIELDS,
    VERDICTS,
    Alarm,
    ImageRow,
    IntentRow,
    Lot,
    Part,
    PartStep,
    PhysicalState,
    StateChange,
    TraceError,
    summarize_parts,
)
from cell.trace.schema import SCHEMA_VERSION  # noqa: F401 - part of this module's interface


class TraceDB(LotRecords, PhysicalRecords):
    """One cell's trace, composed of its jobs: the connection and its transactions
    (:class:`~cell.trace.store.TraceStore`), the lots (:class:`~cell.trace.lots.LotRecords`), the parts and
    their steps (:class:`~cell.trace.parts.PartRecords`), the alarms, state visits, images and operator
    actions (:class:`~cell.trace.events.EventRecords`) and the physical state with its intents
    (:class:`~cell.trace.physical.PhysicalRecords`). Opening it: :class:`~cell.trace.store.TraceStore`."""


def open_reader(path: str | Path, cell_id: str = DEFAULT_CELL_ID) -> TraceDB:
    """The trace opened read-only, as the reports and the HMI's screens read it (a report reads every cell's
    rows through :meth:`TraceDB.reading`: the cell id it is opened for does not matter there)."""
    return TraceDB(path, readonly=True, cell_id=cell_id)
