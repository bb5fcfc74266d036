"""The intent mark: a second, independent record of how far the trace got, checked before a run moves anything.

Beside a SQLite trace ``cell.db`` lives ``cell.db.mark``, two 512-byte slots written alternately with
``pwrite`` after every durable commit of the trace writer (an intent, its settle, a pallet exchange): the
last intent (id, kind, part, outcome), the pallet in place and its size and how many of its slots are
occupied. The DB's commit is synced before its mark is written, so after any crash or power cut the DB is at
least as far as its mark (a power cut may leave the mark behind: that passes). The mark is ``fdatasync``'d
only where the commit before it was not synced (a journal-only trace; see ``cell bench cell``). A DB *behind* its mark lost commits another way (a WAL deleted or truncated, a backup
restored over it, the file replaced): its pallet map and reject bin cannot be trusted, and the cell stops
before any motion until the operator confirms them (``cell lot recover``).

A slot is ``length (4 bytes) | crc32 (4 bytes) | JSON``; a torn write spoils one slot only, and the valid slot
with the higher ``seq`` wins.
"""

from __future__ import annotations

import contextlib
import json
import os
import struct
import time
import zlib
from pathlib import Path
from typing import Any

import sqlalchemy as sa

from cell.errors import InputError
from cell.trace import schema as ts
from cell.trace.records import Mark  # noqa: F401 - the mark's record, part of this module's interface

SLOT_BYTES = 512
#: a mark's JSON (one encoder for every write: ``json.dumps`` with options makes one per call)
_ENCODER = json.JSONEncoder(separators=(",", ":"))
_HEAD = struct.Struct("<II")
#: Alarm code of a trace found behind its mark (or failing SQLite's integrity check) at start.
LOST_ALARM = "TRACE_LOST"


class TraceLost(InputError):
    """The trace is behind its mark or damaged: nothing may move until the operator confirms the physical
    state (``cell lot recover``)."""


def mark_path(db_path: str | Path) -> Path:
    return Path(f"{db_path}.mark")


def _mark_reads() -> tuple[sa.Select, sa.Select]:
    """The mark's reads: the last intent and the pallet in place in one row (NULLs where there is none), each
    found by its key (the highest id: SQLite materializes nothing); and the occupied slots of a pallet (a scan
    of its slots)."""
    i, p, s = ts.intents, ts.pallets, ts.pallet_slots
    cell = sa.bindparam("cell_id", type_=sa.Text)
    last_id = sa.select(sa.func.max(i.c.id)).where(i.c.cell_id == cell).scalar_subquery().correlate(None)
    in_place = (
        sa.select(sa.func.max(p.c.pallet_id))
        .where(p.c.cell_id == cell, p.c.t_removed.is_(None))
        .scalar_subquery()
        .correlate(None)
    )
    one = sa.select(sa.literal_column("1").label("one")).subquery("one")
    found = one.outerjoin(i, sa.and_(i.c.cell_id == cell, i.c.id == last_id)).outerjoin(
        p, sa.and_(p.c.cell_id == cell, p.c.pallet_id == in_place)
    )
    head = sa.select(i.c.id, i.c.kind, i.c.part_id, i.c.outcome, p.c.pallet_id, p.c.rows, p.c.cols)
    occupied = sa.select(sa.func.count()).where(
        s.c.cell_id == cell,
        s.c.pallet_id == sa.bindparam("pallet_id", type_=sa.Integer),
        s.c.state == "occupied",
    )
    return head.select_from(found), occupied


#: The mark's reads, compiled once per DB.
_LAST_AND_PALLET, _OCCUPIED = _mark_reads()


def db_mark(db) -> Mark:
    """The mark of what the open :class:`cell.trace.db.TraceDB` ``db`` holds now, read from its tables."""
    cell = db.cell_id
    with db.reading():
        intent_id, kind, part_id, outcome, pallet, rows, cols = db.prepared_rows(
            _LAST_AND_PALLET, cell_id=cell
        )[0]
        occupied = int(db.prepared_rows(_OCCUPIED, cell_id=cell, pallet_id=pallet)[0][0] or 0)
    return Mark(
        intent_id=intent_id or 0,
        kind=kind,
        part_id=part_id,
        outcome=outcome,
        pallet_id=pallet,
        occupied=occupied,
        rows=rows,
        cols=cols,
    )


def known_mark(db) -> Mark:
    """:func:`db_mark` in the writer's transaction, without reading the tables where the connection knows the
    answer: its own writes kept it since it last read it (a part's intents and settles,
    :mod:`cell.trace.physical`) and SQLite's ``data_version`` says no other connection committed meanwhile. Any
    other write to the intents, pallets or slots, a rollback or another connection's commit: read again."""
    version = db.data_version()
    mark = db.known_mark(version)
    if mark is None:
        mark = db_mark(db)
        db.know_mark(mark, version)
    return mark


class MarkFile:
    """The mark file of one trace, kept open by the writer thread. ``sync=False`` skips the ``fdatasync`` (the
    benchmark's comparison only)."""

    def __init__(self, path: str | Path, *, sync: bool = True) -> None:
        self.path = Path(path)
        self.sync = sync
        self.syncs = 0
        flags = os.O_RDWR | os.O_CREAT | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0)
        self._fd = os.open(self.path, flags, 0o644)
        try:
            current = read_mark(self.path)
        except TraceLost:  # only the operator's confirmation writes over a damaged mark (confirm)
            current = None
        self.seq = current.seq if current is not None else 0

    def write(self, mark: Mark) -> None:
        self.put(self.frame(mark))

    def frame(self, mark: Mark) -> bytes:
        """The slot ``mark`` is written as next (the writer frames it before its commit, while what it needs is
        at hand; the first work after a synced commit costs several times as much CPU)."""
        fields = vars(mark) | {"seq": self.seq + 1, "t": time.time()}  # flat values: no deep copy (asdict)
        body = _ENCODER.encode(fields).encode()
        if len(body) > SLOT_BYTES - _HEAD.size:
            body = json.dumps(  # a very long part id: the id and the counts are what the check needs
                fields | {"part_id": None}, separators=(",", ":")
            ).encode()
        return (_HEAD.pack(len(body), zlib.crc32(body)) + body).ljust(SLOT_BYTES, b"\0")

    def put(self, slot: bytes) -> None:
        """Write a slot :meth:`frame` made (the next one: framed after the last ``put``)."""
        self.seq += 1
        os.pwrite(self._fd, slot, (self.seq % 2) * SLOT_BYTES)
        if self.sync:
            os.fdatasync(self._fd)
            self.syncs += 1

    def close(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1


def read_mark(path: str | Path) -> Mark | None:
    """The newest valid slot of the mark at ``path``; None when there is no mark file. A file with no valid
    slot is itself a finding (:class:`TraceLost`)."""
    path = Path(path)
    if not path.exists():
        return None
    raw = path.read_bytes()[: 2 * SLOT_BYTES]
    best: Mark | None = None
    for k in (0, 1):
        chunk = raw[k * SLOT_BYTES : (k + 1) * SLOT_BYTES]
        if len(chunk) < _HEAD.size:
            continue
        n, crc = _HEAD.unpack_from(chunk)
        body = chunk[_HEAD.size : _HEAD.size + n]
        if n == 0 or len(body) != n or zlib.crc32(body) != crc:
            continue
        fields: dict[str, Any] = json.loads(body)
        mark = Mark(**{k: v for k, v in fields.items() if k in Mark.__dataclass_fields__})
        if best is None or mark.seq > best.seq:
            best = mark
    if best is None and raw.strip(b"\0"):
        raise TraceLost(str(path), "the trace's mark is unreadable (both slots damaged)")
    return best


def behind(db, mark: Mark) -> str | None:
    """Why the trace ``db`` is behind ``mark`` (None when it holds everything the mark says)."""
    if mark.intent_id:
        i = ts.intents
        with db.reading() as conn:
            row = conn.execute(
                sa.select(i.c.kind, i.c.part_id, i.c.outcome).where(
                    i.c.cell_id == db.cell_id, i.c.id == mark.intent_id
                )
            ).first()
        last = db_mark(db)
        if row is None:
            return (
                f"its last intent is {last.intent_id}, its mark says intent {mark.intent_id} "
                f"({mark.kind} {mark.part_id})"
            )
        if row[0] != mark.kind or (mark.part_id is not None and row[1] != mark.part_id):
            return f"intent {mark.intent_id} is {row[0]} {row[1]} in the DB, {mark.kind} {mark.part_id} in its mark"
        if mark.outcome is not None and row[2] is None:
            return f"intent {mark.intent_id} ({mark.kind} {mark.part_id}) is open, its mark has it {mark.outcome}"
    if mark.pallet_id is not None:
        p, s = ts.pallets, ts.pallet_slots
        with db.reading() as conn:
            known = conn.execute(
                sa.select(sa.func.count()).where(p.c.cell_id == db.cell_id, p.c.pallet_id == mark.pallet_id)
            ).scalar()
            occupied = conn.execute(
                sa.select(sa.func.count()).where(
                    s.c.cell_id == db.cell_id, s.c.pallet_id == mark.pallet_id, s.c.state == "occupied"
                )
            ).scalar()
        if not known:
            return f"pallet {mark.pallet_id} of its mark is not in the DB"
        if occupied < mark.occupied:
            return f"pallet {mark.pallet_id} has {occupied} occupied slots, its mark says {mark.occupied}"
    return None


def integrity(db) -> str | None:
    """SQLite's ``PRAGMA quick_check`` of ``db`` (None when ok, or on a server, which keeps its own)."""
    if db.dialect != "sqlite":
        return None
    with db.reading() as conn:
        rows = [r[0] for r in conn.exec_driver_sql("PRAGMA quick_check").fetchall()]
    return None if rows == ["ok"] else "integrity check: " + "; ".join(rows[:3])


def check(path: str | Path, *, cell_id: str | None = None) -> str | None:
    """Why the SQLite trace at ``path`` (the cell's file or spool) must not be built on, or None. Read-only."""
    from cell.trace.db import TraceDB

    path = Path(path)
    try:
        mark = read_mark(mark_path(path))
    except TraceLost as exc:
        return exc.message
    if not path.exists():
        if mark is not None and mark.intent_id:
            return f"the trace DB is missing, its mark says intent {mark.intent_id}"
        return None
    try:
        with TraceDB(path, readonly=True, cell_id=cell_id) as db:
            return integrity(db) or (behind(db, mark) if mark is not None else None)
    except InputError as exc:
        if exc.message.startswith("not a trace DB"):  # no tables: a new file, or one whose trace is gone
            if mark is None or not mark.intent_id:
                return None  # new: the writer makes it a trace
            return f"the trace DB holds no trace, its mark says intent {mark.intent_id} ({mark.kind} {mark.part_id})"
        return exc.message
    except sa.exc.DatabaseError as exc:
        return f"not readable ({str(exc.orig).strip() if exc.orig else exc})"


def damaged(path: str | Path, *, cell_id: str | None = None) -> str | None:
    """Why the SQLite trace at ``path`` cannot be read whole (it does not open, or fails ``quick_check``)."""
    from cell.trace.db import TraceDB

    try:
        with TraceDB(path, readonly=True, cell_id=cell_id) as db:
            return integrity(db)
    except InputError as exc:
        return exc.message
    except sa.exc.DatabaseError as exc:
        return f"not readable ({str(exc.orig).strip() if exc.orig else exc})"


def set_aside(path: str | Path, why: str) -> Path:
    """Move a damaged trace (with its WAL and index) aside as ``<name>.damaged-<time>`` for whoever looks into
    it; the cell then starts a new trace there. Returns the new name."""
    path = Path(path)
    stamp = time.strftime("%Y%m%d-%H%M%S")
    aside = path.with_name(f"{path.name}.damaged-{stamp}")
    for suffix in ("", "-wal", "-shm"):
        src = Path(f"{path}{suffix}")
        if src.exists():
            src.rename(Path(f"{aside}{suffix}"))
    Path(f"{aside}.why").write_text(why + "\n")
    return aside


def refuse_lost(path: str | Path, *, cell_id: str | None, db_arg: str) -> str | None:
    """Before a run: the one-line refusal when the trace at ``path`` cannot be built on (None: it can). The
    alarm :data:`LOST_ALARM` is recorded in the trace, once, where the file still takes writes."""
    why = check(path, cell_id=cell_id)
    if why is None:
        return None
    from cell.trace.db import TraceDB

    # a damaged file may take no writes: the refusal stands regardless
    with contextlib.suppress(Exception), TraceDB(path, cell_id=cell_id) as db:
        if not [a for a in db.alarms(active_only=True) if a.code == LOST_ALARM]:
            db.raise_alarm(None, LOST_ALARM, "fault", f"trace cannot be built on: {why}")
    return (
        f"trace {path} cannot be built on ({why}): the pallet map and the reject bin are unknown; no motion "
        f"until the operator confirms them: cell lot recover --db {db_arg} --pallet-exchanged|--occupied R,C ... "
        "--bin N"
    )


def confirm(db, mark_file: str | Path) -> Mark:
    """After the operator confirmed the physical state (``cell lot recover``): the mark is what the DB holds
    now, so the next start builds on it."""
    m = MarkFile(mark_file)
    try:
        mark = db_mark(db)
        m.write(mark)
    finally:
        m.close()
    return mark
