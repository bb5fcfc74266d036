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

import contextlib
import dataclasses
import json
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import sqlalchemy as sa
import structlog

from cell.errors import InputError
from cell.trace import schema as ts
from cell.trace.engine import (
    create_current,
    make_engine,
    newer_message,
    older_message,
    parse_target,
    schema_state,
    upgrade,
)
from cell.trace.legacy import SCHEMA_1 as _SCHEMA  # noqa: F401 - the schema-1 DDL, for tests of old files
from cell.trace.prepared import StatementCache, typed
from cell.trace.schema import SCHEMA_VERSION  # noqa: F401 - part of this module's interface

log = structlog.get_logger("cell.trace")

VERDICTS = ("good", "reject", "lost", "unknown")
#: Part statuses after which a part is no longer in flight.
FINAL_STATUSES = frozenset({"done", "placed", "rejected", "lost", "unknown"})
DEFAULT_CELL_ID = "cell"


class TraceError(Exception):
    """Wrong use of the trace API (unknown part, unknown field, bad verdict): a program error."""


@dataclass(frozen=True)
class Lot:
    lot_id: str
    recipe_name: str
    recipe_digest: str
    model_version: str | None
    target_parts: int | None
    ideal_cycle_s: float | None
    t_started: float
    t_ended: float | None
    end_state: str | None
    cell_id: str = ""


@dataclass(frozen=True)
class Part:
    """One part record; ``pick_*`` tuples are None when not recorded."""

    part_id: str
    lot_id: str
    n: int
    recipe_name: str
    recipe_digest: str
    model_version: str | None
    feeder_image_ref: str | None
    inspection_image_ref: str | None
    pick_px: tuple[float, float] | None
    pick_feeder_mm: tuple[float, float] | None
    pick_robot: tuple[float, float, float, float, float, float] | None
    orientation_label: str | None
    orientation_score: float | None
    flips: int
    feeder_moves: int
    pick_attempts: int
    teeth: list[dict[str, Any]] | None
    verdict: str | None
    defects: list[Any] | None
    tooth_count: int | None
    pallet_id: str | None
    slot_row: int | None
    slot_col: int | None
    reject_bin: str | None
    status: str
    t_created: float
    t_updated: float
    t_done: float | None
    cell_id: str = ""


@dataclass(frozen=True)
class PartStep:
    part_id: str
    step: str
    t_start: float
    t_end: float
    ok: bool
    detail: Any

    @property
    def duration_s(self) -> float:
        return self.t_end - self.t_start


@dataclass(frozen=True)
class Alarm:
    alarm_id: int
    lot_id: str | None
    part_id: str | None
    code: str
    category: str
    message: str
    t_raised: float
    t_cleared: float | None
    cell_id: str = ""


@dataclass(frozen=True)
class IntentRow:
    intent_id: int
    lot_id: str
    part_id: str
    kind: str
    pallet_id: int | None
    slot: tuple[int, int] | None
    detail: Any
    t_intent: float
    t_done: float | None
    outcome: str | None


@dataclass(frozen=True)
class PhysicalState:
    pallet_id: int | None
    pallet_rows: int | None
    pallet_cols: int | None
    slots: dict[tuple[int, int], tuple[str, str]]  # (row, col) -> (part id, "occupied" | "uncertain")
    reject_bin_count: int
    reject_bin_uncertain: str | None
    gripper_part: str | None
    open_intent: IntentRow | None


@dataclass(frozen=True)
class StateChange:
    lot_id: str | None
    state: int
    state_name: str
    step: str | None
    t_enter: float
    duration_s: float


@dataclass(frozen=True)
class ImageRow:
    """One kept production image (schema 4): files relative to the image ring's folder."""

    id: int
    lot_id: str | None
    part_id: str | None
    kind: str  # "reject_closeup" | "feeder"
    frame_ref: str | None
    path: str
    overlay_path: str | None
    bytes: int
    t: float
    t_evicted: float | None


#: Keyword fields of :meth:`TraceDB.new_part` / :meth:`TraceDB.update_part` -> columns.
_PAIR = ts.PICK_COLUMNS
_JSON = {"teeth": "teeth_json", "defects": "defects_json"}
_PLAIN = (
    "recipe_name",
    "recipe_digest",
    "model_version",
    "feeder_image_ref",
    "inspection_image_ref",
    "orientation_label",
    "orientation_score",
    "flips",
    "feeder_moves",
    "pick_attempts",
    "verdict",
    "tooth_count",
    "pallet_id",
    "slot_row",
    "slot_col",
    "reject_bin",
    "status",
    "t_done",
)
PART_FIELDS: tuple[str, ...] = (*_PLAIN, *_PAIR, *_JSON)
_TEXT = frozenset(
    {"feeder_image_ref", "inspection_image_ref", "orientation_label", "pallet_id", "reject_bin", "status"}
)


def _jsonable(value: Any) -> Any:
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return dataclasses.asdict(value)
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if hasattr(value, "item") and callable(value.item):  # numpy scalars
        return value.item()
    return value


def _dumps(value: Any) -> str:
    return json.dumps(_jsonable(value), separators=(",", ":"), allow_nan=False)


def _loads(text: str | None) -> Any:
    return None if text is None else json.loads(text)


def _columns(fields: Mapping[str, Any]) -> dict[str, Any]:
    unknown = sorted(set(fields) - set(PART_FIELDS))
    if unknown:
        raise TraceError(f"unknown part field(s) {', '.join(unknown)}; allowed: {', '.join(PART_FIELDS)}")
    cols: dict[str, Any] = {}
    for key, value in fields.items():
        if key in _PAIR:
            names = _PAIR[key]
            if value is None:
                cols.update(dict.fromkeys(names))
                continue
            values = value.as_tuple() if hasattr(value, "as_tuple") else tuple(value)
            if len(values) != len(names):
                raise TraceError(f"{key} needs {len(names)} values ({', '.join(names)}), got {len(values)}")
            cols.update({n: float(v) for n, v in zip(names, values, strict=True)})
        elif key in _JSON:
            cols[_JSON[key]] = None if value is None else _dumps(value)
        else:
            if key == "verdict" and value is not None and value not in VERDICTS:
                raise TraceError(f"verdict {value!r}: must be one of {', '.join(VERDICTS)}")
            if key in _TEXT and value is not None and not isinstance(value, str):
                raise TraceError(f"{key} = {value!r}: must be a string or None")
            cols[key] = _jsonable(value)
    return cols


class TraceDB:
    """The trace of cell ``cell_id`` at ``path`` (a SQLite file, created with the current schema if absent, or a
    ``postgresql://`` URL of a database made by ``cell db upgrade``). Without ``cell_id``: the one cell the DB
    holds (``cell`` for an empty one); a DB of several cells must be given one.

    ``readonly=True`` opens an existing DB for reports without taking write locks. An older SQLite file is
    migrated in place when opened for writing (it is the cell's own); a shared server is migrated only by
    ``cell db upgrade``.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        readonly: bool = False,
        clock: Callable[[], float] = time.time,
        synchronous: str = "FULL",
        cell_id: str | None = None,
        spool: bool = False,
    ) -> None:
        self.target = parse_target(path)
        self.path = self.target.path if self.target.path is not None else str(self.target)
        self.cell_id = cell_id or DEFAULT_CELL_ID
        self._clock = clock
        self._depth = 0
        self.readonly = readonly
        self._spool = spool
        self._seq = 0  # the spool's last sequence number, read once its tables exist
        if readonly and not self.target.is_server and not self.target.path.is_file():
            raise InputError(str(self.path), "no such trace DB")
        self._engine = make_engine(self.target, readonly=readonly, synchronous=synchronous)
        self._stmts = StatementCache(self._engine.dialect)
        # (recipe name, digest, model version) of each lot a part was recorded for: a lot's recipe never changes,
        # so a part's record reads its lot once per lot, not once per part (forgotten on a rollback)
        self._lot_defaults: dict[str, tuple[str, str, str | None]] = {}
        self._synchronous = synchronous
        try:
            self._conn = self._engine.connect()
            self._check_schema()
        except sa.exc.OperationalError as exc:
            self._engine.dispose()
            reason = str(exc.orig).strip().splitlines()[0] if exc.orig else str(exc)
            raise InputError(str(self.path), f"trace DB not reachable ({reason})") from None
        except sa.exc.DatabaseError as exc:
            self._engine.dispose()
            raise InputError(str(self.path), f"not a usable trace DB ({exc.orig})") from None
        except BaseException:
            self._engine.dispose()
            raise
        if cell_id is None:
            self.cell_id = self._only_cell()
        self._seq = self._spool_seq() if spool else 0
        self._log = log.bind(db=str(self.path), cell=self.cell_id)

    def _only_cell(self) -> str:
        """The cell of a DB opened without a cell id: the one cell whose trace it holds (a cell's own file)."""
        q = sa.union(*(sa.select(t.c.cell_id).distinct() for t in (ts.lots, ts.pallets, ts.cell_state)))
        with self._read():
            cells = sorted(r[0] for r in self._conn.execute(q))
        if len(cells) > 1:
            self.close()
            raise InputError(str(self.path), f"holds the traces of cells {', '.join(cells)}: name the cell")
        return cells[0] if cells else DEFAULT_CELL_ID

    def _check_schema(self) -> None:
        with self._begin(write=False):
            state, version = schema_state(self._conn)
        if state == "current":
            return
        if state == "empty" and not self.readonly:
            with self.transaction():
                create_current(self._conn, self._clock())
        elif state in ("empty", "foreign"):
            raise InputError(str(self.path), "not a trace DB (no meta table)")
        elif state == "newer":
            raise InputError(str(self.path), newer_message(version, None))
        elif self.readonly or self.target.is_server:
            raise InputError(str(self.path), older_message(version, self.target))
        else:
            with self.transaction():
                upgrade(self._conn, cell_id=self.cell_id)
        if self._spool and not self.readonly:
            with self.transaction():
                ts.spool_metadata.create_all(self._conn)

    # --- transactions -----------------------------------------------------------------------------------

    @contextlib.contextmanager
    def _begin(self, *, write: bool) -> Iterator[None]:
        if self._depth:
            self._depth += 1
            try:
                yield
            finally:
                self._depth -= 1
            return
        self._conn.info["immediate"] = write and not self.readonly
        tx = self._conn.begin()
        seq = self._seq
        self._depth = 1
        try:
            yield
            if self._spool and self._seq != seq:
                self._upsert_spool_state("last_seq", str(self._seq))
        except BaseException:
            self._depth = 0
            self._seq = seq
            self._lot_defaults.clear()
            tx.rollback()
            raise
        self._depth = 0
        tx.commit()

    def set_synchronous(self, level: str) -> None:
        """The durability of this connection's next commits (SQLite's ``PRAGMA synchronous``; ``FULL`` syncs the
        WAL at each commit). A server keeps its own; inside a transaction SQLite ignores it, so it is refused."""
        if self.dialect != "sqlite" or level == self._synchronous or self.readonly:
            return
        if self._depth:
            raise TraceError("synchronous can change only between transactions")
        if level not in ("FULL", "NORMAL"):
            raise ValueError(f"synchronous = {level!r}: must be FULL or NORMAL")
        self._conn.connection.dbapi_connection.execute(f"PRAGMA synchronous={level}")
        self._synchronous = level

    def transaction(self) -> contextlib.AbstractContextManager[None]:
        """Group writes into one commit; nested blocks join the outer one."""
        return self._begin(write=True)

    def _read(self) -> contextlib.AbstractContextManager[None]:
        return self._begin(write=False)

    def close(self) -> None:
        self._conn.close()
        self._engine.dispose()

    def __enter__(self) -> TraceDB:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def schema_version(self) -> int:
        with self._read():
            return int(self._scalar(sa.select(ts.meta.c.value).where(ts.meta.c.key == "schema_version")))

    @property
    def dialect(self) -> str:
        return self._engine.dialect.name

    @contextlib.contextmanager
    def reading(self) -> Iterator[sa.Connection]:
        """One read transaction over the whole DB (every cell's rows), for reports and exports."""
        with self._read():
            yield self._conn

    @contextlib.contextmanager
    def writing(self) -> Iterator[sa.Connection]:
        """One write transaction on the connection, for tables another module keeps in this DB (the recipe
        releases of :mod:`cell.recipe_release`); not spooled."""
        with self.transaction():
            yield self._conn

    # --- row access: every statement is scoped to this cell; every change goes to the outbox of a spool ----

    def _where(self, table: sa.Table, key: Mapping[str, Any]) -> sa.ColumnElement[bool]:
        return sa.and_(table.c.cell_id == self.cell_id, *(table.c[k] == v for k, v in key.items()))

    def _select(self, table: sa.Table, *conds: Any, order_by: Sequence[Any] = ()) -> list[sa.RowMapping]:
        stmt = sa.select(table).where(table.c.cell_id == self.cell_id, *conds).order_by(*order_by)
        with self._read():
            return list(self._conn.execute(stmt).mappings())

    def _first(self, table: sa.Table, *conds: Any, order_by: Sequence[Any] = ()) -> sa.RowMapping | None:
        stmt = sa.select(table).where(table.c.cell_id == self.cell_id, *conds).order_by(*order_by).limit(1)
        with self._read():
            return self._conn.execute(stmt).mappings().first()

    def _scalar(self, stmt: sa.Executable) -> Any:
        with self._read():
            return self._conn.execute(stmt).scalar()

    def _next_id(self, table: sa.Table, column: str = "id", *conds: Any) -> int:
        col = table.c[column]
        stmt = sa.select(sa.func.coalesce(sa.func.max(col), 0) + 1).where(
            table.c.cell_id == self.cell_id, *conds
        )
        return int(self._scalar(stmt))

    # The hot path (a part's writes) runs statements compiled once (:mod:`cell.trace.prepared`), keyed by the
    # table and the columns they name; the rest of the API reads through SQLAlchemy as built.

    def _cursor(self, key: Any, build: Callable[[], sa.Executable] | None, values: Mapping[str, Any]):
        if not self._depth:
            raise TraceError(
                "a trace statement outside a transaction"
            )  # a program error: every call opens one
        return self._stmts.get(key, build).run(self._conn, values)

    def _execute(self, key: Any, build: Callable[[], sa.Executable] | None, /, **values: Any) -> int:
        """Run a compiled statement; its row count."""
        cur = self._cursor(key, build, values)
        n = cur.rowcount
        cur.close()
        return n

    def prepared_rows(
        self, key: Any, build: Callable[[], sa.Executable] | None = None, /, **values: Any
    ) -> list:
        """The rows (tuples) of a read compiled once for this DB (``build()`` makes it the first time; without
        it ``key`` is the statement), inside a read transaction."""
        with self._read():
            cur = self._cursor(key, build, values)
            rows = cur.fetchall()
            cur.close()
        return rows

    def _record(self, op: str, table: sa.Table, **change: Any) -> None:
        if self._spool:
            self._seq += 1
            payload = json.dumps({"op": op, "table": table.name, **change}, separators=(",", ":"))
            self._execute(_OUTBOX_INSERT, None, seq=self._seq, change=payload)

    def _insert(self, table: sa.Table, **row: Any) -> None:
        row["cell_id"] = self.cell_id
        cols = tuple(row)
        self._execute(("insert", table.name, cols), lambda: _insert_stmt(table, cols), **row)
        self._record("insert", table, row=row)

    def _insert_new(self, table: sa.Table, **row: Any) -> bool:
        """Insert ``row`` unless its key (or another unique constraint) is taken: False then, and nothing
        written. The database says so in the one statement: no SELECT before."""
        row["cell_id"] = self.cell_id
        cols = tuple(row)
        key = ("insert_new", table.name, cols)
        if not self._execute(key, lambda: _insert_stmt(table, cols, self.dialect), **row):
            return False
        self._record("insert", table, row=row)
        return True

    def _insert_id(self, table: sa.Table, id_col: str = "id", **row: Any) -> int:
        """Insert ``row`` with the next id of this cell in ``id_col``, given out by the database within the
        statement (``max + 1`` of the cell's ids: a cell's spool and the server agree on them). Returns it."""
        row["cell_id"] = self.cell_id
        cols = tuple(row)
        cur = self._cursor(
            ("insert_id", table.name, id_col, cols), lambda: _insert_id_stmt(table, id_col, cols), row
        )
        new_id = int(cur.fetchone()[0])
        cur.close()
        row[id_col] = new_id
        self._record("insert", table, row=row)
        return new_id

    def _update(self, table: sa.Table, key: Mapping[str, Any], **values: Any) -> int:
        names, cols = tuple(key), tuple(values)
        params = {"k_cell_id": self.cell_id}
        params.update({"k_" + k: v for k, v in key.items()})
        params.update({"v_" + c: v for c, v in values.items()})
        n = self._execute(
            ("update", table.name, names, cols), lambda: _update_stmt(table, names, cols), **params
        )
        if n:
            self._record("update", table, key={"cell_id": self.cell_id, **key}, values=values)
        return n

    def _delete(self, table: sa.Table, key: Mapping[str, Any]) -> None:
        if self._conn.execute(table.delete().where(self._where(table, key))).rowcount:
            self._record("delete", table, key={"cell_id": self.cell_id, **key})

    def _spool_seq(self) -> int:
        with self._read():
            value = self._conn.execute(
                sa.select(ts.spool_state.c.value).where(ts.spool_state.c.key == "last_seq")
            ).scalar()
        return int(value or 0)

    def _upsert_spool_state(self, key: str, value: str) -> None:
        self._execute(_SPOOL_STATE_UPSERT, None, key=key, value=value)

    # --- lots -------------------------------------------------------------------------------------------

    def start_lot(
        self,
        lot_id: str | None = None,
        *,
        recipe_name: str,
        recipe_digest: str,
        model_version: str | None = None,
        target_parts: int | None = None,
        ideal_cycle_s: float | None = None,
        t: float | None = None,
    ) -> str:
        """Record a new lot and return its id (``L<yyyymmdd-hhmmss>`` plus a suffix if taken)."""
        t = self._clock() if t is None else t
        lots = ts.lots
        with self.transaction():
            if lot_id is None:
                stem = "L" + time.strftime("%Y%m%d-%H%M%S", time.localtime(t))
                lot_id, k = stem, 1
                while self._first(lots, lots.c.lot_id == lot_id) is not None:
                    k += 1
                    lot_id = f"{stem}-{k}"
            elif self._first(lots, lots.c.lot_id == lot_id) is not None:
                raise TraceError(f"lot {lot_id!r} already exists")
            self._insert(
                lots,
                lot_id=lot_id,
                recipe_name=recipe_name,
                recipe_digest=recipe_digest,
                model_version=model_version,
                target_parts=target_parts,
                ideal_cycle_s=ideal_cycle_s,
                t_started=t,
            )
        self._log.info("trace.lot_started", lot=lot_id, recipe=recipe_name)
        return lot_id

    def end_lot(self, lot_id: str, end_state: str, *, t: float | None = None) -> None:
        t = self._clock() if t is None else t
        with self.transaction():
            if self._update(ts.lots, {"lot_id": lot_id}, t_ended=t, end_state=end_state) != 1:
                raise TraceError(f"no lot {lot_id!r}")
        self._log.info("trace.lot_ended", lot=lot_id, end_state=end_state)

    def lot(self, lot_id: str) -> Lot:
        row = self._first(ts.lots, ts.lots.c.lot_id == lot_id)
        if row is None:
            raise TraceError(f"no lot {lot_id!r}")
        return Lot(**row)

    def lots(self) -> list[Lot]:
        return [Lot(**r) for r in self._select(ts.lots, order_by=(ts.lots.c.t_started, ts.lots.c.lot_id))]

    # --- parts ------------------------------------------------------------------------------------------

    def new_part(
        self, lot_id: str, *, part_id: str | None = None, t: float | None = None, **fields: Any
    ) -> str:
        """Create a part of ``lot_id`` and return its id ``"<lot>-<n>"`` (the next n, or the caller's
        ``part_id`` of that form, e.g. zero-padded). Recipe name and digest and the model version default
        to the lot's. Field names: :data:`PART_FIELDS`. A part id can be recorded only once."""
        t = self._clock() if t is None else t
        cols = _columns(fields)
        parts = ts.parts
        with self.transaction():
            lot = self._lot_defaults.get(lot_id)
            if lot is None:
                row = self._first(ts.lots, ts.lots.c.lot_id == lot_id)
                if row is None:
                    raise TraceError(f"no lot {lot_id!r}")
                lot = self._lot_defaults[lot_id] = (
                    row["recipe_name"],
                    row["recipe_digest"],
                    row["model_version"],
                )
            if part_id is None:  # the controller reserves its ids (pick intents): this is for tools and tests
                n = self._next_id(parts, "n", parts.c.lot_id == lot_id)
                part_id = f"{lot_id}-{n}"
            else:
                suffix = part_id.removeprefix(f"{lot_id}-")
                if suffix == part_id or not suffix.isdigit():
                    raise TraceError(f"part id {part_id!r} must be '{lot_id}-<n>'")
                n = int(suffix)
            for key, value in zip(("recipe_name", "recipe_digest", "model_version"), lot, strict=True):
                cols.setdefault(key, value)
            cols.setdefault("flips", 0)
            cols.setdefault("feeder_moves", 0)
            cols.setdefault("pick_attempts", 0)
            cols.setdefault("status", "new")
            try:
                new = self._insert_new(
                    parts, part_id=part_id, lot_id=lot_id, n=n, t_created=t, t_updated=t, **cols
                )
            except sa.exc.IntegrityError:  # the lot was read in a transaction that did not commit
                self._lot_defaults.pop(lot_id, None)
                raise TraceError(f"no lot {lot_id!r}") from None
            if not new:  # its id, or its number in the lot, is taken: the database said so
                raise TraceError(f"part {part_id!r} is already recorded")
        return part_id

    def update_part(self, part_id: str, *, t: float | None = None, **fields: Any) -> None:
        """Set fields of an existing part (names: :data:`PART_FIELDS`)."""
        if not fields:
            return
        t = self._clock() if t is None else t
        cols = _columns(fields)
        cols["t_updated"] = t
        with self.transaction():
            if self._update(ts.parts, {"part_id": part_id}, **cols) != 1:
                raise TraceError(f"no part {part_id!r}")

    def part(self, part_id: str) -> Part:
        row = self._first(ts.parts, ts.parts.c.part_id == part_id)
        if row is None:
            raise TraceError(f"no part {part_id!r}")
        return _part(row)

    def parts(self, lot_id: str | None = None) -> list[Part]:
        """Parts of ``lot_id`` (all lots if None) in lot and creation order."""
        p = ts.parts
        if lot_id is None:
            rows = self._select(p, order_by=(p.c.lot_id, p.c.n))
        else:
            rows = self._select(p, p.c.lot_id == lot_id, order_by=(p.c.n,))
        return [_part(r) for r in rows]

    def part_counts(self, *, exclude_lot: str | None = None) -> dict[str, int]:
        """This cell's finished parts over every lot (but ``exclude_lot``): ``done`` (reached the pallet or
        the bin), ``reject`` (of them, to the bin) and ``lost``; the non-resetting counts (PackTags AccCount)."""
        p = ts.parts
        conds = [p.c.cell_id == self.cell_id] + ([p.c.lot_id != exclude_lot] if exclude_lot else [])
        stmt = sa.select(
            *(
                sa.func.coalesce(sa.func.sum(sa.case((cond, 1), else_=0)), 0)
                for cond in (
                    p.c.status == "done",
                    sa.and_(p.c.status == "done", p.c.verdict == "reject"),
                    p.c.status == "lost",
                )
            )
        ).where(*conds)
        with self._read():
            done, reject, lost = self._conn.execute(stmt).one()
        return {"done": int(done), "reject": int(reject), "lost": int(lost)}

    def reconcile(self, lot_id: str | None = None, *, t: float | None = None) -> list[str]:
        """After a restart: parts still in flight (status not final) become verdict/status ``unknown``,
        to be confirmed by the operator. Returns their ids."""
        t = self._clock() if t is None else t
        p = ts.parts
        conds = [p.c.status.not_in(sorted(FINAL_STATUSES))] + ([p.c.lot_id == lot_id] if lot_id else [])
        with self.transaction():
            ids = [r["part_id"] for r in self._select(p, *conds, order_by=(p.c.lot_id, p.c.n))]
            for pid in ids:
                self._update(p, {"part_id": pid}, status="unknown", verdict="unknown", t_updated=t)
        if ids:
            self._log.warning("trace.reconciled", parts=ids)
        return ids

    # --- steps, alarms, states --------------------------------------------------------------------------

    def step(
        self, part_id: str, step: str, t_start: float, t_end: float, ok: bool = True, detail: Any = None
    ) -> None:
        """Record one workflow step of a part (times in s, ``detail`` any JSON-able value)."""
        if t_end < t_start:
            raise TraceError(f"step {step!r} of {part_id}: t_end {t_end} < t_start {t_start}")
        with self.transaction():
            try:
                self._insert_id(
                    ts.part_steps,
                    part_id=part_id,
                    step=step,
                    t_start=t_start,
                    t_end=t_end,
                    ok=int(bool(ok)),
                    detail=None if detail is None else _dumps(detail),
                )
            except sa.exc.IntegrityError:  # the foreign key to its part: no SELECT before
                raise TraceError(f"no part {part_id!r}") from None

    def part_steps(self, lot_id: str | None = None, part_id: str | None = None) -> list[PartStep]:
        s, p = ts.part_steps, ts.parts
        stmt = sa.select(s).where(s.c.cell_id == self.cell_id)
        if lot_id is not None:
            stmt = stmt.join(p, sa.and_(p.c.cell_id == s.c.cell_id, p.c.part_id == s.c.part_id)).where(
                p.c.lot_id == lot_id
            )
        if part_id is not None:
            stmt = stmt.where(s.c.part_id == part_id)
        with self._read():
            rows = list(self._conn.execute(stmt.order_by(s.c.id)).mappings())
        return [
            PartStep(r["part_id"], r["step"], r["t_start"], r["t_end"], bool(r["ok"]), _loads(r["detail"]))
            for r in rows
        ]

    def raise_alarm(
        self,
        lot_id: str | None,
        code: str,
        category: str,
        message: str,
        *,
        part_id: str | None = None,
        t: float | None = None,
    ) -> int:
        """Record an alarm and return its id. ``category`` e.g. ``fault``, ``starved``, ``quality``."""
        t = self._clock() if t is None else t
        with self.transaction():
            alarm_id = self._insert_id(
                ts.alarms,
                lot_id=lot_id,
                part_id=part_id,
                code=code,
                category=category,
                message=message,
                t_raised=t,
            )
        self._log.warning(
            "trace.alarm", code=code, category=category, lot=lot_id, part=part_id, message=message
        )
        return alarm_id

    def clear_alarm(self, alarm_id: int, *, t: float | None = None) -> None:
        """Mark an alarm cleared; clearing twice keeps the first clear time."""
        t = self._clock() if t is None else t
        with self.transaction():
            row = self._first(ts.alarms, ts.alarms.c.id == alarm_id)
            if row is None:
                raise TraceError(f"no alarm {alarm_id}")
            if row["t_cleared"] is None:
                self._update(ts.alarms, {"id": alarm_id}, t_cleared=t)

    def alarms(self, lot_id: str | None = None, *, active_only: bool = False) -> list[Alarm]:
        a = ts.alarms
        conds = ([a.c.lot_id == lot_id] if lot_id is not None else []) + (
            [a.c.t_cleared.is_(None)] if active_only else []
        )
        return [
            Alarm(
                r["id"],
                r["lot_id"],
                r["part_id"],
                r["code"],
                r["category"],
                r["message"],
                r["t_raised"],
                r["t_cleared"],
                r["cell_id"],
            )
            for r in self._select(a, *conds, order_by=(a.c.id,))
        ]

    def state_change(
        self,
        lot_id: str | None,
        state: int,
        t_enter: float,
        duration_s: float,
        *,
        step: str | None = None,
        state_name: str | None = None,
    ) -> None:
        """Record one visit of PackML ``state`` (number; a ``State`` enum gives its name too)."""
        name = state_name or getattr(state, "label", None) or getattr(state, "name", None) or str(int(state))
        with self.transaction():
            self._insert_id(
                ts.state_changes,
                lot_id=lot_id,
                state=int(state),
                state_name=name,
                step=step,
                t_enter=t_enter,
                duration_s=duration_s,
            )

    # --- production images (schema 4) -------------------------------------------------------------------

    def add_image(
        self,
        lot_id: str | None,
        kind: str,
        path: str,
        *,
        nbytes: int,
        overlay_path: str | None = None,
        part_id: str | None = None,
        frame_ref: str | None = None,
        t: float | None = None,
    ) -> None:
        """Record a kept image; a reject close-up also becomes its part's ``inspection_image_ref``."""
        t = self._clock() if t is None else t
        with self.transaction():
            self._insert_id(
                ts.images,
                lot_id=lot_id,
                part_id=part_id,
                kind=kind,
                frame_ref=frame_ref,
                path=path,
                overlay_path=overlay_path,
                bytes=int(nbytes),
                t=t,
            )
            if part_id is not None and kind == "reject_closeup":
                self._update(ts.parts, {"part_id": part_id}, inspection_image_ref=path, t_updated=t)

    def evict_images(self, paths: Sequence[str], *, t: float | None = None) -> None:
        """Mark images whose files the ring deleted (their rows stay: the part's history says it was kept)."""
        t = self._clock() if t is None else t
        with self.transaction():
            for p in paths:
                self._update(ts.images, {"path": p}, t_evicted=t)

    def images(self, lot_id: str | None = None) -> list[ImageRow]:
        im = ts.images
        conds = [im.c.lot_id == lot_id] if lot_id is not None else []
        return [
            ImageRow(
                r["id"],
                r["lot_id"],
                r["part_id"],
                r["kind"],
                r["frame_ref"],
                r["path"],
                r["overlay_path"],
                r["bytes"],
                r["t"],
                r["t_evicted"],
            )
            for r in self._select(im, *conds, order_by=(im.c.id,))
        ]

    def state_listener(
        self, lot_id: str | None, machine: Any = None
    ) -> Callable[[Any, Any, float, float], None]:
        """A :meth:`cell.core.packml.PackMLMachine.add_listener` callback that records each state visit when it
        ends; for Execute the step it was left from (``machine.last_step``) is stored too."""

        def on_change(old: Any, new: Any, t: float, duration_s: float) -> None:
            step = machine.last_step if machine is not None and int(old) == 6 else None
            self.state_change(lot_id, old, t - duration_s, duration_s, step=step)

        return on_change

    def state_changes(self, lot_id: str | None = None) -> list[StateChange]:
        sc = ts.state_changes
        conds = [sc.c.lot_id == lot_id] if lot_id is not None else []
        return [
            StateChange(r["lot_id"], r["state"], r["state_name"], r["step"], r["t_enter"], r["duration_s"])
            for r in self._select(sc, *conds, order_by=(sc.c.id,))
        ]

    # --- physical state: pallets, reject bin, gripper, intents (schema 2) ----------------------------------

    def physical_state(self) -> PhysicalState:
        """Where the washers are according to the trace: the pallet in place with its slots, the reject bin,
        the part in the gripper and the open intent (at most one)."""
        with self._read():
            cur = self._first(
                ts.pallets, ts.pallets.c.t_removed.is_(None), order_by=(ts.pallets.c.pallet_id.desc(),)
            )
            slots: dict[tuple[int, int], tuple[str, str]] = {}
            if cur is not None:
                for r in self._select(ts.pallet_slots, ts.pallet_slots.c.pallet_id == cur["pallet_id"]):
                    slots[(r["slot_row"], r["slot_col"])] = (r["part_id"], r["state"])
            state = {r["key"]: r["value"] for r in self._select(ts.cell_state)}
            intent = self._open_intent()
        return PhysicalState(
            pallet_id=cur["pallet_id"] if cur else None,
            pallet_rows=cur["rows"] if cur else None,
            pallet_cols=cur["cols"] if cur else None,
            slots=slots,
            reject_bin_count=int(state.get("reject_bin_count") or 0),
            reject_bin_uncertain=state.get("reject_bin_uncertain") or None,
            gripper_part=state.get("gripper") or None,
            open_intent=_intent(intent) if intent else None,
        )

    def _open_intent(self) -> dict[str, Any] | None:
        with self._read():
            cur = self._cursor(_OPEN_INTENT, None, {"cell_id": self.cell_id})
            row = cur.fetchone()
            names = [d[0] for d in cur.description] if row is not None else ()
            cur.close()
        return dict(zip(names, row, strict=True)) if row is not None else None

    def pallet_map(self, pallet_id: int | None = None) -> dict[tuple[int, int, int], str]:
        """``(pallet, row, col) -> part id`` of the occupied slots (every pallet, or one)."""
        s = ts.pallet_slots
        conds = [s.c.state == "occupied"] + ([s.c.pallet_id == pallet_id] if pallet_id else [])
        return {(r["pallet_id"], r["slot_row"], r["slot_col"]): r["part_id"] for r in self._select(s, *conds)}

    def load_pallet(
        self, rows: int, cols: int, *, pallet_id: int | None = None, t: float | None = None
    ) -> int:
        """Put a new empty pallet in place (the one in place, if any, is removed) and return its id."""
        t = self._clock() if t is None else t
        p, s = ts.pallets, ts.pallet_slots
        with self.transaction():
            in_place = [r["pallet_id"] for r in self._select(p, p.c.t_removed.is_(None))]
            if in_place and self._select(s, s.c.pallet_id.in_(in_place), s.c.state == "uncertain"):
                raise TraceError(
                    "the pallet in place has unconfirmed slots: answer them before exchanging it"
                )
            for old in in_place:
                self._update(p, {"pallet_id": old}, t_removed=t)
            if pallet_id is None:
                pallet_id = self._insert_id(p, "pallet_id", rows=rows, cols=cols, t_loaded=t)
            else:
                self._insert(p, pallet_id=pallet_id, rows=rows, cols=cols, t_loaded=t)
        return int(pallet_id)

    def intend(
        self,
        lot_id: str,
        part_id: str,
        kind: str,
        *,
        pallet_id: int | None = None,
        slot: tuple[int, int] | None = None,
        detail: Any = None,
        t: float | None = None,
    ) -> int:
        """Write-ahead: record a motion that changes where a washer is, before it is sent. Returns its id."""
        t = self._clock() if t is None else t
        if kind not in ("pick", "place", "reject"):
            raise TraceError(f"intent kind {kind!r}: must be pick, place or reject")
        row = dict(
            cell_id=self.cell_id,
            lot_id=lot_id,
            part_id=part_id,
            kind=kind,
            pallet_id=pallet_id,
            slot_row=slot[0] if slot else None,
            slot_col=slot[1] if slot else None,
            detail=None if detail is None else _dumps(detail),
            t_intent=t,
        )
        with self.transaction():
            # one statement: the database gives the id and refuses a second open intent
            cur = self._cursor(_INTEND, None, row)
            got = cur.fetchone()
            cur.close()
            if got is None:
                raise TraceError(f"an intent is still open: {kind} {part_id} must wait for its confirmation")
            row["id"] = intent_id = int(got[0])
            self._record("insert", ts.intents, row=row)
        return intent_id

    def settle_intent(self, outcome: str, *, t: float | None = None) -> None:
        """Close the open intent with its outcome; a confirmed place or reject moves the washer in the books
        in the same transaction (slot occupied / bin count + 1, gripper empty). Outcomes: ``picked``,
        ``missed``, ``placed``, ``rejected``, ``not_done`` (the washer is still in the gripper), ``asked``
        (the operator must tell), ``lost``."""
        t = self._clock() if t is None else t
        with self.transaction():
            row = self._open_intent()
            if row is None:
                raise TraceError(f"no open intent to settle as {outcome!r}")
            it = _intent(row)
            if outcome == "picked":
                self._set_state("gripper", it.part_id)
            elif outcome == "placed":
                self._occupy(it.pallet_id, it.slot, it.part_id, "occupied", t)
                self._set_state("gripper", None)
            elif outcome == "rejected":
                self._bin_add(1)
                self._set_state("gripper", None)
            elif outcome == "asked":
                if it.kind == "place":
                    self._occupy(it.pallet_id, it.slot, it.part_id, "uncertain", t)
                else:
                    self._set_state("reject_bin_uncertain", it.part_id)
                self._set_state("gripper", None)
            elif outcome == "lost":
                self._set_state("gripper", None)
            elif outcome not in ("missed", "not_done"):
                raise TraceError(
                    f"intent outcome {outcome!r} is not one of picked, missed, placed, rejected, "
                    "not_done, asked, lost"
                )
            self._update(ts.intents, {"id": it.intent_id}, t_done=t, outcome=outcome)

    def answer_uncertain(self, part_id: str, there: bool, *, source: str, t: float | None = None) -> str:
        """The operator's answer for an unconfirmed placement or drop of ``part_id``: the part's record and
        the slot (or bin) follow it; ``there=False`` traces the part lost. Returns ``"slot"`` or ``"bin"``."""
        t = self._clock() if t is None else t
        s = ts.pallet_slots
        with self.transaction():
            slot = self._first(s, s.c.part_id == part_id, s.c.state == "uncertain")
            if slot is not None:
                where = "slot"
                key = {k: slot[k] for k in ("pallet_id", "slot_row", "slot_col")}
                if there:
                    self._update(s, key, state="occupied", t=t)
                    self.update_part(
                        part_id,
                        status="done",
                        t_done=t,
                        pallet_id=str(key["pallet_id"]),
                        slot_row=key["slot_row"],
                        slot_col=key["slot_col"],
                        t=t,
                    )
                else:
                    self._delete(s, key)
            elif self._state("reject_bin_uncertain") == part_id:
                where = "bin"
                self._set_state("reject_bin_uncertain", None)
                if there:
                    self._bin_add(1)
                    self.update_part(part_id, status="done", t_done=t, reject_bin="reject", t=t)
            else:
                raise TraceError(f"part {part_id!r} has no unconfirmed placement")
            if not there:
                self.update_part(part_id, status="lost", verdict="lost", t_done=t, t=t)
            self.operator_action("confirm_part", {"part_id": part_id, "there": there}, source=source, t=t)
        return where

    def confirm_physical_state(
        self,
        *,
        occupied: Sequence[tuple[int, int]] | None,
        bin_count: int,
        source: str,
        size: tuple[int, int] | None = None,
        t: float | None = None,
    ) -> int:
        """After the trace lost commits (:mod:`cell.trace.mark`): the operator's word on the physical state.
        ``occupied=None``: an empty pallet was put in place; else exactly these slots of the pallet in place
        hold a washer (a slot the trace knew keeps its part id, another one gets ``?<pallet>-<row>-<col>``, a
        washer no record names; a part the trace had on a slot now said empty is traced lost). The reject bin
        holds ``bin_count``. ``size``: (rows, cols) of the pallet when the trace has none in place. An open
        intent is closed (the Reset's sensor check finds a washer in the gripper)
        and parts in flight become unknown. Returns the pallet in place."""
        t = self._clock() if t is None else t
        p, s = ts.pallets, ts.pallet_slots
        with self.transaction():
            row = self._open_intent()
            if row is not None:
                self._update(ts.intents, {"id": row["id"]}, t_done=t, outcome="lost")
            for key, value in (
                ("gripper", None),
                ("reject_bin_uncertain", None),
                ("reject_bin_count", str(int(bin_count))),
            ):
                self._set_state(key, value)
            cur = self._first(p, p.c.t_removed.is_(None), order_by=(p.c.pallet_id.desc(),))
            known = {}
            if cur is not None:
                for r in self._select(s, s.c.pallet_id == cur["pallet_id"]):
                    known[(r["slot_row"], r["slot_col"])] = r["part_id"]
                    self._delete(
                        s,
                        {"pallet_id": cur["pallet_id"], "slot_row": r["slot_row"], "slot_col": r["slot_col"]},
                    )
            if occupied is None or cur is None:
                if cur is None and size is None:
                    raise TraceError("the trace has no pallet in place: give its size")
                rows, cols = (cur["rows"], cur["cols"]) if cur is not None else size
                pallet_id = self.load_pallet(rows, cols, t=t)
                occupied = () if occupied is None else occupied
                kept = {}
            else:
                pallet_id, rows, cols = cur["pallet_id"], cur["rows"], cur["cols"]
                kept = known
            for r, c in occupied:
                if not (0 <= r < rows and 0 <= c < cols):
                    raise TraceError(f"slot {r},{c} is not on pallet {pallet_id} ({rows} x {cols})")
                pid = kept.get((r, c)) or f"?{pallet_id}-{r}-{c}"
                self._insert(
                    s, pallet_id=pallet_id, slot_row=r, slot_col=c, part_id=pid, state="occupied", t=t
                )
            said_empty = {pid for slot, pid in kept.items() if slot not in set(occupied)}
            for pid in sorted(said_empty):
                if self._first(ts.parts, ts.parts.c.part_id == pid) is not None:
                    self.update_part(pid, status="lost", verdict="lost", t_done=t, t=t)
            self.reconcile(t=t)
            for a in self.alarms(active_only=True):
                if a.code == "TRACE_LOST":
                    self.clear_alarm(a.alarm_id, t=t)
            self.operator_action(
                "trace_recovered",
                {"pallet": pallet_id, "occupied": [list(x) for x in occupied], "reject_bin": int(bin_count)},
                source=source,
                t=t,
            )
        return int(pallet_id)

    def set_gripper(self, part_id: str | None) -> None:
        with self.transaction():
            self._set_state("gripper", part_id)

    def empty_reject_bin(self, *, source: str, t: float | None = None) -> None:
        with self.transaction():
            if self._state("reject_bin_uncertain"):
                raise TraceError("the reject bin has an unconfirmed drop: answer it before emptying the bin")
            self._set_state("reject_bin_count", "0")
            self.operator_action("bin_emptied", None, source=source, t=t)

    def operator_action(
        self,
        action: str,
        detail: Any = None,
        *,
        source: str,
        lot_id: str | None = None,
        t: float | None = None,
    ) -> None:
        """Record an operator action on the physical cell (pallet exchanged, bin emptied, hopper refilled, part
        confirmed) with its source (console, cli, hmi, plc, sim-operator)."""
        t = self._clock() if t is None else t
        with self.transaction():
            self._insert_id(
                ts.operator_actions,
                action=action,
                detail=None if detail is None else _dumps(detail),
                source=source,
                lot_id=lot_id,
                t=t,
            )

    def operator_actions(self) -> list[dict[str, Any]]:
        rows = self._select(ts.operator_actions, order_by=(ts.operator_actions.c.id,))
        return [
            {**{k: v for k, v in r.items() if k != "cell_id"}, "detail": _loads(r["detail"])} for r in rows
        ]

    def intents(self, lot_id: str | None = None) -> list[IntentRow]:
        i = ts.intents
        conds = [i.c.lot_id == lot_id] if lot_id else []
        return [_intent(r) for r in self._select(i, *conds, order_by=(i.c.id,))]

    def max_part_number(self, lot_id: str) -> int:
        """The highest part number of ``lot_id`` given out, by a part record or a pick intent."""
        best = self._next_id(ts.parts, "n", ts.parts.c.lot_id == lot_id) - 1
        for r in self._select(ts.intents, ts.intents.c.lot_id == lot_id, ts.intents.c.kind == "pick"):
            suffix = r["part_id"].rsplit("-", 1)[-1]
            if suffix.isdigit():
                best = max(best, int(suffix))
        return best

    def open_lots(self) -> list[Lot]:
        lots = ts.lots
        return [
            Lot(**r) for r in self._select(lots, lots.c.end_state.is_(None), order_by=(lots.c.t_started,))
        ]

    def reopen_lot(self, lot_id: str) -> None:
        """Resume a lot that ended without completing (its end state is cleared while it runs again)."""
        with self.transaction():
            row = self._first(ts.lots, ts.lots.c.lot_id == lot_id)
            if row is None:
                raise TraceError(f"no lot {lot_id!r}")
            if row["end_state"] == "complete":
                raise TraceError(f"lot {lot_id!r} is complete: nothing to resume")
            self._update(ts.lots, {"lot_id": lot_id}, end_state=None, t_ended=None)

    def _state(self, key: str) -> str | None:
        with self._read():
            cur = self._cursor(_STATE, None, {"cell_id": self.cell_id, "key": key})
            row = cur.fetchone()
            cur.close()
        return row[0] if row else None

    def _set_state(self, key: str, value: str | None) -> None:
        if not self._update(ts.cell_state, {"key": key}, value=value):
            self._insert(ts.cell_state, key=key, value=value)

    def _bin_add(self, n: int) -> None:
        self._set_state("reject_bin_count", str(int(self._state("reject_bin_count") or 0) + n))

    def _occupy(self, pallet_id: int, slot: tuple[int, int], part_id: str, state: str, t: float) -> None:
        s = ts.pallet_slots
        key = {"pallet_id": pallet_id, "slot_row": slot[0], "slot_col": slot[1]}
        if not self._insert_new(s, **key, part_id=part_id, state=state, t=t):  # never onto an occupied slot
            holder = self._first(s, *(s.c[k] == v for k, v in key.items()))
            raise TraceError(
                f"pallet {pallet_id} slot {slot[0]},{slot[1]} already holds {holder['part_id'] if holder else '?'}"
            )


def sqlite_insert(table: sa.Table):
    from sqlalchemy.dialects.sqlite import insert

    return insert(table)


# --- the hot path's statements (compiled once per DB by :class:`cell.trace.prepared.StatementCache`) ---------


def _insert_stmt(table: sa.Table, cols: Sequence[str], skip_taken_on: str | None = None) -> sa.Insert:
    """``INSERT`` of ``cols``; with a dialect name, one that skips a row whose key is taken (ON CONFLICT DO
    NOTHING, the same words in SQLite and PostgreSQL)."""
    values = {c: typed(table.c[c]) for c in cols}
    if skip_taken_on is None:
        return table.insert().values(values)
    if skip_taken_on == "postgresql":
        from sqlalchemy.dialects.postgresql import insert
    else:
        from sqlalchemy.dialects.sqlite import insert
    return insert(table).values(values).on_conflict_do_nothing()


def _next_of_cell(table: sa.Table, id_col: str) -> sa.ScalarSelect:
    col = table.c[id_col]
    return (
        sa.select(sa.func.coalesce(sa.func.max(col), 0) + 1)
        .where(table.c.cell_id == typed(table.c.cell_id))
        .scalar_subquery()
    )


def _insert_id_stmt(table: sa.Table, id_col: str, cols: Sequence[str]) -> sa.Insert:
    values = {c: typed(table.c[c]) for c in cols}
    values[id_col] = _next_of_cell(table, id_col)
    return table.insert().values(values).returning(table.c[id_col])


def _update_stmt(table: sa.Table, key: Sequence[str], cols: Sequence[str]) -> sa.Update:
    where = [table.c.cell_id == sa.bindparam("k_cell_id", type_=table.c.cell_id.type)]
    where += [table.c[k] == sa.bindparam("k_" + k, type_=table.c[k].type) for k in key]
    return (
        table.update().where(*where).values({c: sa.bindparam("v_" + c, type_=table.c[c].type) for c in cols})
    )


def _intend_stmt() -> sa.Insert:
    """A new intent, its id the cell's next, written only while the cell has no open intent (one statement)."""
    i = ts.intents
    cols = ("cell_id", "lot_id", "part_id", "kind", "pallet_id", "slot_row", "slot_col", "detail", "t_intent")
    is_open = sa.select(i.c.id).where(i.c.cell_id == typed(i.c.cell_id), i.c.t_done.is_(None))
    row = sa.select(*(typed(i.c[c]) for c in cols), _next_of_cell(i, "id")).where(~is_open.exists())
    return i.insert().from_select([*cols, "id"], row).returning(i.c.id)


_INTEND = _intend_stmt()
_OPEN_INTENT = (
    sa.select(ts.intents)
    .where(ts.intents.c.cell_id == typed(ts.intents.c.cell_id), ts.intents.c.t_done.is_(None))
    .order_by(ts.intents.c.id.desc())
    .limit(1)
)
_STATE = sa.select(ts.cell_state.c.value).where(
    ts.cell_state.c.cell_id == typed(ts.cell_state.c.cell_id),
    ts.cell_state.c.key == typed(ts.cell_state.c.key),
)
_OUTBOX_INSERT = ts.outbox.insert().values(seq=typed(ts.outbox.c.seq), change=typed(ts.outbox.c.change))
_SPOOL_STATE_UPSERT = (
    sqlite_insert(ts.spool_state)
    .values(key=typed(ts.spool_state.c.key), value=typed(ts.spool_state.c.value))
    .on_conflict_do_update(index_elements=["key"], set_={"value": sa.literal_column("excluded.value")})
)


def _intent(r: Mapping[str, Any]) -> IntentRow:
    slot = None if r["slot_row"] is None else (r["slot_row"], r["slot_col"])
    return IntentRow(
        r["id"],
        r["lot_id"],
        r["part_id"],
        r["kind"],
        r["pallet_id"],
        slot,
        _loads(r["detail"]),
        r["t_intent"],
        r["t_done"],
        r["outcome"],
    )


def _pair(row: Mapping[str, Any], key: str) -> tuple[float, ...] | None:
    values = tuple(row[c] for c in _PAIR[key])
    return None if all(v is None for v in values) else values


def _part(row: Mapping[str, Any]) -> Part:
    return Part(
        part_id=row["part_id"],
        lot_id=row["lot_id"],
        n=row["n"],
        recipe_name=row["recipe_name"],
        recipe_digest=row["recipe_digest"],
        model_version=row["model_version"],
        feeder_image_ref=row["feeder_image_ref"],
        inspection_image_ref=row["inspection_image_ref"],
        pick_px=_pair(row, "pick_px"),  # type: ignore[arg-type]
        pick_feeder_mm=_pair(row, "pick_feeder_mm"),  # type: ignore[arg-type]
        pick_robot=_pair(row, "pick_robot"),  # type: ignore[arg-type]
        orientation_label=row["orientation_label"],
        orientation_score=row["orientation_score"],
        flips=row["flips"],
        feeder_moves=row["feeder_moves"],
        pick_attempts=row["pick_attempts"],
        teeth=_loads(row["teeth_json"]),
        verdict=row["verdict"],
        defects=_loads(row["defects_json"]),
        tooth_count=row["tooth_count"],
        pallet_id=row["pallet_id"],
        slot_row=row["slot_row"],
        slot_col=row["slot_col"],
        reject_bin=row["reject_bin"],
        status=row["status"],
        t_created=row["t_created"],
        t_updated=row["t_updated"],
        t_done=row["t_done"],
        cell_id=row["cell_id"],
    )


def summarize_parts(parts: Sequence[Part]) -> dict[str, int]:
    """Count parts per verdict (None counted as ``unknown``)."""
    counts = dict.fromkeys(VERDICTS, 0)
    for p in parts:
        counts[p.verdict or "unknown"] += 1
    return counts


def open_reader(path: str | Path, cell_id: str = DEFAULT_CELL_ID) -> TraceDB:
    """The trace opened read-only, as the reports and the HMI's screens read it (a report reads every cell's
    rows through :meth:`TraceDB.reading`: the cell id it is opened for does not matter there)."""
    return TraceDB(path, readonly=True, cell_id=cell_id)
