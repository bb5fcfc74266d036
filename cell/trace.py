"""Traceability database: one SQLite file per cell, every part recorded exactly once.

Tables (schema version in ``meta``):

* ``lots``: one production order: recipe name + digest, classifier model version, target parts, start
  and end times, the PackML state it ended in, the ideal cycle time used for OEE.
* ``parts``: one row per washer, primary key ``"<lot>-<n>"`` (n from 1); where it was seen and picked
  (px, feeder mm, robot pose), its orientation and tooth measurements, the verdict
  (good / reject / lost / unknown), its defects, and where it went (pallet slot or reject bin).
* ``part_steps``: start/end time and outcome of every workflow step of a part.
* ``alarms``: raised and cleared alarms (PackML alarm data: code, category, message, times).
* ``state_changes``: one row per PackML state visit of a lot (state, step it left from, entry time,
  duration); the report's state times and OEE come from here.

Durability: WAL journal with ``synchronous=FULL`` and one transaction per API call (or per
:meth:`TraceDB.transaction` block), so the controller commits after each step and a crash loses at
most the step in progress. After a restart :meth:`TraceDB.reconcile` marks parts that were in flight
as ``unknown`` for the operator to confirm; nothing is replayed.

Times are seconds since the epoch (``time.time``) unless the caller passes its own. JSON columns hold
UTF-8 JSON text. Single-threaded like the controller that owns it: one connection, one thread.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import sqlite3
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import structlog

from cell.errors import InputError

log = structlog.get_logger("cell.trace")

SCHEMA_VERSION = 3
VERDICTS = ("good", "reject", "lost", "unknown")
#: Part statuses after which a part is no longer in flight.
FINAL_STATUSES = frozenset({"done", "placed", "rejected", "lost", "unknown"})

#: Physical state (schema 2): where the washers are, kept across lots and restarts.
_PHYSICAL = """
CREATE TABLE pallets (
    pallet_id INTEGER PRIMARY KEY,
    rows INTEGER NOT NULL,
    cols INTEGER NOT NULL,
    t_loaded REAL NOT NULL,
    t_removed REAL
);
CREATE TABLE pallet_slots (
    pallet_id INTEGER NOT NULL REFERENCES pallets(pallet_id),
    slot_row INTEGER NOT NULL,
    slot_col INTEGER NOT NULL,
    part_id TEXT NOT NULL,
    state TEXT NOT NULL CHECK (state IN ('occupied', 'uncertain')),
    t REAL NOT NULL,
    PRIMARY KEY (pallet_id, slot_row, slot_col)
);
CREATE TABLE cell_state (key TEXT PRIMARY KEY, value TEXT);
CREATE TABLE intents (
    id INTEGER PRIMARY KEY,
    lot_id TEXT NOT NULL REFERENCES lots(lot_id),
    part_id TEXT NOT NULL,
    kind TEXT NOT NULL CHECK (kind IN ('pick', 'place', 'reject')),
    pallet_id INTEGER,
    slot_row INTEGER,
    slot_col INTEGER,
    detail TEXT,
    t_intent REAL NOT NULL,
    t_done REAL,
    outcome TEXT
);
CREATE TABLE operator_actions (
    id INTEGER PRIMARY KEY,
    action TEXT NOT NULL,
    detail TEXT,
    source TEXT NOT NULL,
    lot_id TEXT,
    t REAL NOT NULL
);
CREATE INDEX intents_open ON intents(t_done);
"""

#: Production images (schema 3): reject close-ups and sampled feeder frames kept in the cell's image ring
#: (``cell.image_ring``). ``path``/``overlay_path`` are relative to the ring's folder; ``t_evicted`` is set
#: when the ring deleted the files to stay within its size. A reject's row is also its part's
#: ``inspection_image_ref`` (the path); a feeder frame's ``frame_ref`` is the ``feeder_image_ref`` of the
#: parts picked from it.
_IMAGES = """
CREATE TABLE images (
    id INTEGER PRIMARY KEY,
    lot_id TEXT REFERENCES lots(lot_id),
    part_id TEXT,
    kind TEXT NOT NULL CHECK (kind IN ('reject_closeup', 'feeder')),
    frame_ref TEXT,
    path TEXT NOT NULL UNIQUE,
    overlay_path TEXT,
    bytes INTEGER NOT NULL,
    t REAL NOT NULL,
    t_evicted REAL
);
CREATE INDEX images_lot ON images(lot_id);
"""

_SCHEMA = """
CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE lots (
    lot_id TEXT PRIMARY KEY,
    recipe_name TEXT NOT NULL,
    recipe_digest TEXT NOT NULL,
    model_version TEXT,
    target_parts INTEGER,
    ideal_cycle_s REAL,
    t_started REAL NOT NULL,
    t_ended REAL,
    end_state TEXT
);
CREATE TABLE parts (
    part_id TEXT PRIMARY KEY,
    lot_id TEXT NOT NULL REFERENCES lots(lot_id),
    n INTEGER NOT NULL,
    recipe_name TEXT NOT NULL,
    recipe_digest TEXT NOT NULL,
    model_version TEXT,
    feeder_image_ref TEXT,
    inspection_image_ref TEXT,
    pick_px_x REAL, pick_px_y REAL,
    pick_feeder_x_mm REAL, pick_feeder_y_mm REAL,
    pick_robot_x_mm REAL, pick_robot_y_mm REAL, pick_robot_z_mm REAL,
    pick_robot_yaw_deg REAL, pick_robot_pitch_deg REAL, pick_robot_roll_deg REAL,
    orientation_label TEXT,
    orientation_score REAL,
    flips INTEGER NOT NULL DEFAULT 0,
    feeder_moves INTEGER NOT NULL DEFAULT 0,
    pick_attempts INTEGER NOT NULL DEFAULT 0,
    teeth_json TEXT,
    verdict TEXT CHECK (verdict IS NULL OR verdict IN ('good', 'reject', 'lost', 'unknown')),
    defects_json TEXT,
    tooth_count INTEGER,
    pallet_id TEXT,
    slot_row INTEGER,
    slot_col INTEGER,
    reject_bin TEXT,
    status TEXT NOT NULL DEFAULT 'new',
    t_created REAL NOT NULL,
    t_updated REAL NOT NULL,
    t_done REAL,
    UNIQUE (lot_id, n)
);
CREATE TABLE part_steps (
    id INTEGER PRIMARY KEY,
    part_id TEXT NOT NULL REFERENCES parts(part_id),
    step TEXT NOT NULL,
    t_start REAL NOT NULL,
    t_end REAL NOT NULL,
    ok INTEGER NOT NULL,
    detail TEXT
);
CREATE TABLE alarms (
    id INTEGER PRIMARY KEY,
    lot_id TEXT REFERENCES lots(lot_id),
    part_id TEXT REFERENCES parts(part_id),
    code TEXT NOT NULL,
    category TEXT NOT NULL,
    message TEXT NOT NULL,
    t_raised REAL NOT NULL,
    t_cleared REAL
);
CREATE TABLE state_changes (
    id INTEGER PRIMARY KEY,
    lot_id TEXT REFERENCES lots(lot_id),
    state INTEGER NOT NULL,
    state_name TEXT NOT NULL,
    step TEXT,
    t_enter REAL NOT NULL,
    duration_s REAL NOT NULL
);
CREATE INDEX parts_lot ON parts(lot_id);
CREATE INDEX steps_part ON part_steps(part_id);
CREATE INDEX alarms_lot ON alarms(lot_id);
CREATE INDEX states_lot ON state_changes(lot_id);
"""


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
    """One kept production image (schema 3): files relative to the image ring's folder."""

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
_PAIR = {
    "pick_px": ("pick_px_x", "pick_px_y"),
    "pick_feeder_mm": ("pick_feeder_x_mm", "pick_feeder_y_mm"),
    "pick_robot": (
        "pick_robot_x_mm",
        "pick_robot_y_mm",
        "pick_robot_z_mm",
        "pick_robot_yaw_deg",
        "pick_robot_pitch_deg",
        "pick_robot_roll_deg",
    ),
}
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
    """The cell's trace DB at ``path`` (created with the current schema if absent).

    ``readonly=True`` opens an existing DB for reports without taking write locks.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        readonly: bool = False,
        clock: Callable[[], float] = time.time,
        synchronous: str = "FULL",
    ) -> None:
        if synchronous not in ("FULL", "NORMAL"):
            raise ValueError(f"synchronous = {synchronous!r}: must be FULL or NORMAL")
        self.path = Path(path)
        self._clock = clock
        self._depth = 0
        self.readonly = readonly
        if readonly and not self.path.is_file():
            raise InputError(str(self.path), "no such trace DB")
        try:
            if readonly:
                self._conn = sqlite3.connect(f"file:{self.path}?mode=ro", uri=True, isolation_level=None)
            else:
                self._conn = sqlite3.connect(self.path, isolation_level=None)
            self._conn.row_factory = sqlite3.Row
            self._conn.execute("PRAGMA foreign_keys=ON")
            if not readonly:
                self._conn.execute("PRAGMA journal_mode=WAL")
                # FULL: every commit survives a power cut. NORMAL (WAL): never corrupt, but a power cut may
                # undo the last commits; the cell's step-grouped transactions make that the last part step.
                self._conn.execute(f"PRAGMA synchronous={synchronous}")
            self._check_schema()
        except sqlite3.DatabaseError as exc:
            raise InputError(str(self.path), f"not a usable trace DB ({exc})") from None
        self._log = log.bind(db=str(self.path))

    def _check_schema(self) -> None:
        has_meta = self._conn.execute(
            "SELECT 1 FROM sqlite_master WHERE type='table' AND name='meta'"
        ).fetchone()
        if not has_meta:
            tables = self._conn.execute("SELECT count(*) FROM sqlite_master WHERE type='table'").fetchone()[0]
            if tables or self.readonly:
                raise InputError(str(self.path), "not a trace DB (no meta table)")
            with self.transaction():
                for statement in filter(str.strip, (_SCHEMA + _PHYSICAL + _IMAGES).split(";")):
                    self._conn.execute(statement)
                self._conn.executemany(
                    "INSERT INTO meta(key, value) VALUES (?, ?)",
                    [("schema_version", str(SCHEMA_VERSION)), ("created", repr(self._clock()))],
                )
            return
        row = self._conn.execute("SELECT value FROM meta WHERE key='schema_version'").fetchone()
        version = int(row[0]) if row else None
        # Each step only adds tables (1 -> 2: the physical state, 2 -> 3: the production images); nothing
        # existing changes, so an older DB is migrated in place in one transaction.
        added = {1: _PHYSICAL, 2: _IMAGES}
        if version in added and not self.readonly:
            old = version
            with self.transaction():
                while version in added:
                    for statement in filter(str.strip, added[version].split(";")):
                        self._conn.execute(statement)
                    version += 1
                self._conn.execute("UPDATE meta SET value=? WHERE key='schema_version'", (str(version),))
            log.info("trace.migrated", db=str(self.path), from_version=old, to_version=version)
        if version != SCHEMA_VERSION:
            raise InputError(
                str(self.path), f"trace DB schema version {version}, this cell reads {SCHEMA_VERSION}"
            )

    # --- transactions -----------------------------------------------------------------------------------

    @contextlib.contextmanager
    def transaction(self) -> Iterator[None]:
        """Group writes into one commit; nested blocks join the outer one."""
        if self._depth == 0:
            self._conn.execute("BEGIN IMMEDIATE")
        self._depth += 1
        try:
            yield
        except BaseException:
            self._depth -= 1
            if self._depth == 0:
                self._conn.execute("ROLLBACK")
            raise
        self._depth -= 1
        if self._depth == 0:
            self._conn.execute("COMMIT")

    def close(self) -> None:
        self._conn.close()

    def __enter__(self) -> TraceDB:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def schema_version(self) -> int:
        return int(self._conn.execute("SELECT value FROM meta WHERE key='schema_version'").fetchone()[0])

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
        with self.transaction():
            if lot_id is None:
                stem = "L" + time.strftime("%Y%m%d-%H%M%S", time.localtime(t))
                lot_id, k = stem, 1
                while self._conn.execute("SELECT 1 FROM lots WHERE lot_id=?", (lot_id,)).fetchone():
                    k += 1
                    lot_id = f"{stem}-{k}"
            elif self._conn.execute("SELECT 1 FROM lots WHERE lot_id=?", (lot_id,)).fetchone():
                raise TraceError(f"lot {lot_id!r} already exists")
            self._conn.execute(
                "INSERT INTO lots(lot_id, recipe_name, recipe_digest, model_version, target_parts, ideal_cycle_s,"
                " t_started) VALUES (?, ?, ?, ?, ?, ?, ?)",
                (lot_id, recipe_name, recipe_digest, model_version, target_parts, ideal_cycle_s, t),
            )
        self._log.info("trace.lot_started", lot=lot_id, recipe=recipe_name)
        return lot_id

    def end_lot(self, lot_id: str, end_state: str, *, t: float | None = None) -> None:
        t = self._clock() if t is None else t
        with self.transaction():
            cur = self._conn.execute(
                "UPDATE lots SET t_ended=?, end_state=? WHERE lot_id=?", (t, end_state, lot_id)
            )
            if cur.rowcount != 1:
                raise TraceError(f"no lot {lot_id!r}")
        self._log.info("trace.lot_ended", lot=lot_id, end_state=end_state)

    def lot(self, lot_id: str) -> Lot:
        row = self._conn.execute("SELECT * FROM lots WHERE lot_id=?", (lot_id,)).fetchone()
        if row is None:
            raise TraceError(f"no lot {lot_id!r}")
        return Lot(**dict(row))

    def lots(self) -> list[Lot]:
        return [Lot(**dict(r)) for r in self._conn.execute("SELECT * FROM lots ORDER BY t_started, lot_id")]

    # --- parts ------------------------------------------------------------------------------------------

    def new_part(
        self, lot_id: str, *, part_id: str | None = None, t: float | None = None, **fields: Any
    ) -> str:
        """Create a part of ``lot_id`` and return its id ``"<lot>-<n>"`` (the next n, or the caller's
        ``part_id`` of that form, e.g. zero-padded). Recipe name and digest and the model version default
        to the lot's. Field names: :data:`PART_FIELDS`. A part id can be recorded only once."""
        t = self._clock() if t is None else t
        cols = _columns(fields)
        with self.transaction():
            lot = self._conn.execute(
                "SELECT recipe_name, recipe_digest, model_version FROM lots WHERE lot_id=?", (lot_id,)
            ).fetchone()
            if lot is None:
                raise TraceError(f"no lot {lot_id!r}")
            if part_id is None:
                n = self._conn.execute(
                    "SELECT coalesce(max(n), 0) + 1 FROM parts WHERE lot_id=?", (lot_id,)
                ).fetchone()[0]
                part_id = f"{lot_id}-{n}"
            else:
                suffix = part_id.removeprefix(f"{lot_id}-")
                if suffix == part_id or not suffix.isdigit():
                    raise TraceError(f"part id {part_id!r} must be '{lot_id}-<n>'")
                n = int(suffix)
                taken = self._conn.execute(
                    "SELECT 1 FROM parts WHERE part_id=? OR (lot_id=? AND n=?)", (part_id, lot_id, n)
                ).fetchone()
                if taken:
                    raise TraceError(f"part {part_id!r} is already recorded")
            for key in ("recipe_name", "recipe_digest", "model_version"):
                cols.setdefault(key, lot[key])
            cols.update(part_id=part_id, lot_id=lot_id, n=n, t_created=t, t_updated=t)
            names = ", ".join(cols)
            marks = ", ".join("?" for _ in cols)
            self._conn.execute(f"INSERT INTO parts({names}) VALUES ({marks})", tuple(cols.values()))
        return part_id

    def update_part(self, part_id: str, *, t: float | None = None, **fields: Any) -> None:
        """Set fields of an existing part (names: :data:`PART_FIELDS`)."""
        if not fields:
            return
        t = self._clock() if t is None else t
        cols = _columns(fields)
        cols["t_updated"] = t
        assignments = ", ".join(f"{k}=?" for k in cols)
        with self.transaction():
            cur = self._conn.execute(
                f"UPDATE parts SET {assignments} WHERE part_id=?", (*cols.values(), part_id)
            )
            if cur.rowcount != 1:
                raise TraceError(f"no part {part_id!r}")

    def part(self, part_id: str) -> Part:
        row = self._conn.execute("SELECT * FROM parts WHERE part_id=?", (part_id,)).fetchone()
        if row is None:
            raise TraceError(f"no part {part_id!r}")
        return _part(row)

    def parts(self, lot_id: str | None = None) -> list[Part]:
        """Parts of ``lot_id`` (all lots if None) in lot and creation order."""
        if lot_id is None:
            rows = self._conn.execute("SELECT * FROM parts ORDER BY lot_id, n")
        else:
            rows = self._conn.execute("SELECT * FROM parts WHERE lot_id=? ORDER BY n", (lot_id,))
        return [_part(r) for r in rows]

    def reconcile(self, lot_id: str | None = None, *, t: float | None = None) -> list[str]:
        """After a restart: parts still in flight (status not final) become verdict/status ``unknown``,
        to be confirmed by the operator. Returns their ids."""
        t = self._clock() if t is None else t
        final = tuple(FINAL_STATUSES)
        marks = ", ".join("?" for _ in final)
        where = f"status NOT IN ({marks})" + (" AND lot_id=?" if lot_id else "")
        params: tuple[Any, ...] = (*final, lot_id) if lot_id else final
        with self.transaction():
            ids = [r[0] for r in self._conn.execute(f"SELECT part_id FROM parts WHERE {where}", params)]
            self._conn.execute(
                f"UPDATE parts SET status='unknown', verdict='unknown', t_updated=? WHERE {where}",
                (t, *params),
            )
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
                self._conn.execute(
                    "INSERT INTO part_steps(part_id, step, t_start, t_end, ok, detail) VALUES (?, ?, ?, ?, ?, ?)",
                    (
                        part_id,
                        step,
                        t_start,
                        t_end,
                        int(bool(ok)),
                        None if detail is None else _dumps(detail),
                    ),
                )
            except sqlite3.IntegrityError:
                raise TraceError(f"no part {part_id!r}") from None

    def part_steps(self, lot_id: str | None = None, part_id: str | None = None) -> list[PartStep]:
        sql = "SELECT s.* FROM part_steps s JOIN parts p ON p.part_id = s.part_id"
        conds, params = [], []
        if lot_id is not None:
            conds.append("p.lot_id=?")
            params.append(lot_id)
        if part_id is not None:
            conds.append("s.part_id=?")
            params.append(part_id)
        if conds:
            sql += " WHERE " + " AND ".join(conds)
        rows = self._conn.execute(sql + " ORDER BY s.id", params)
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
            cur = self._conn.execute(
                "INSERT INTO alarms(lot_id, part_id, code, category, message, t_raised) VALUES (?, ?, ?, ?, ?, ?)",
                (lot_id, part_id, code, category, message, t),
            )
        self._log.warning(
            "trace.alarm", code=code, category=category, lot=lot_id, part=part_id, message=message
        )
        return int(cur.lastrowid)

    def clear_alarm(self, alarm_id: int, *, t: float | None = None) -> None:
        """Mark an alarm cleared; clearing twice keeps the first clear time."""
        t = self._clock() if t is None else t
        with self.transaction():
            row = self._conn.execute("SELECT t_cleared FROM alarms WHERE id=?", (alarm_id,)).fetchone()
            if row is None:
                raise TraceError(f"no alarm {alarm_id}")
            if row[0] is None:
                self._conn.execute("UPDATE alarms SET t_cleared=? WHERE id=?", (t, alarm_id))

    def alarms(self, lot_id: str | None = None, *, active_only: bool = False) -> list[Alarm]:
        sql, params = "SELECT * FROM alarms", []
        conds = []
        if lot_id is not None:
            conds.append("lot_id=?")
            params.append(lot_id)
        if active_only:
            conds.append("t_cleared IS NULL")
        if conds:
            sql += " WHERE " + " AND ".join(conds)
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
            )
            for r in self._conn.execute(sql + " ORDER BY id", params)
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
            self._conn.execute(
                "INSERT INTO state_changes(lot_id, state, state_name, step, t_enter, duration_s)"
                " VALUES (?, ?, ?, ?, ?, ?)",
                (lot_id, int(state), name, step, t_enter, duration_s),
            )

    def state_listener(
        self, lot_id: str | None, machine: Any = None
    ) -> Callable[[Any, Any, float, float], None]:
        """A :meth:`cell.packml.PackMLMachine.add_listener` callback that records each state visit when it
        ends; for Execute the step it was left from (``machine.last_step``) is stored too."""

        def on_change(old: Any, new: Any, t: float, duration_s: float) -> None:
            step = machine.last_step if machine is not None and int(old) == 6 else None
            self.state_change(lot_id, old, t - duration_s, duration_s, step=step)

        return on_change

    def state_changes(self, lot_id: str | None = None) -> list[StateChange]:
        if lot_id is None:
            rows = self._conn.execute("SELECT * FROM state_changes ORDER BY id")
        else:
            rows = self._conn.execute("SELECT * FROM state_changes WHERE lot_id=? ORDER BY id", (lot_id,))
        return [
            StateChange(r["lot_id"], r["state"], r["state_name"], r["step"], r["t_enter"], r["duration_s"])
            for r in rows
        ]

    # --- production images (schema 3) -------------------------------------------------------------------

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
            self._conn.execute(
                "INSERT INTO images(lot_id, part_id, kind, frame_ref, path, overlay_path, bytes, t)"
                " VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                (lot_id, part_id, kind, frame_ref, path, overlay_path, int(nbytes), t),
            )
            if part_id is not None and kind == "reject_closeup":
                self._conn.execute(
                    "UPDATE parts SET inspection_image_ref=?, t_updated=? WHERE part_id=?",
                    (path, t, part_id),
                )

    def evict_images(self, paths: Sequence[str], *, t: float | None = None) -> None:
        """Mark images whose files the ring deleted (their rows stay: the part's history says it was kept)."""
        t = self._clock() if t is None else t
        with self.transaction():
            self._conn.executemany(
                "UPDATE images SET t_evicted=? WHERE path=? AND t_evicted IS NULL",
                [(t, p) for p in paths],
            )

    def images(self, lot_id: str | None = None) -> list[ImageRow]:
        sql, params = "SELECT * FROM images", ()
        if lot_id is not None:
            sql, params = sql + " WHERE lot_id=?", (lot_id,)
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
            for r in self._conn.execute(sql + " ORDER BY id", params)
        ]

    # --- physical state: pallets, reject bin, gripper, intents (schema 2) ----------------------------------

    def physical_state(self) -> PhysicalState:
        """Where the washers are according to the trace: the pallet in place with its slots, the reject bin,
        the part in the gripper and the open intent (at most one)."""
        cur = self._conn.execute(
            "SELECT * FROM pallets WHERE t_removed IS NULL ORDER BY pallet_id DESC LIMIT 1"
        ).fetchone()
        slots: dict[tuple[int, int], tuple[str, str]] = {}
        if cur is not None:
            for r in self._conn.execute(
                "SELECT slot_row, slot_col, part_id, state FROM pallet_slots WHERE pallet_id=?",
                (cur["pallet_id"],),
            ):
                slots[(r[0], r[1])] = (r[2], r[3])
        state = dict(self._conn.execute("SELECT key, value FROM cell_state").fetchall())
        intent = self._conn.execute(
            "SELECT * FROM intents WHERE t_done IS NULL ORDER BY id DESC LIMIT 1"
        ).fetchone()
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

    def pallet_map(self, pallet_id: int | None = None) -> dict[tuple[int, int, int], str]:
        """``(pallet, row, col) -> part id`` of the occupied slots (every pallet, or one)."""
        sql = "SELECT pallet_id, slot_row, slot_col, part_id FROM pallet_slots WHERE state='occupied'"
        rows = self._conn.execute(
            sql + (" AND pallet_id=?" if pallet_id else ""), (pallet_id,) if pallet_id else ()
        )
        return {(r[0], r[1], r[2]): r[3] for r in rows}

    def load_pallet(
        self, rows: int, cols: int, *, pallet_id: int | None = None, t: float | None = None
    ) -> int:
        """Put a new empty pallet in place (the one in place, if any, is removed) and return its id."""
        t = self._clock() if t is None else t
        with self.transaction():
            if self._conn.execute(
                "SELECT 1 FROM pallet_slots s JOIN pallets p USING (pallet_id) WHERE p.t_removed IS NULL "
                "AND s.state='uncertain'"
            ).fetchone():
                raise TraceError(
                    "the pallet in place has unconfirmed slots: answer them before exchanging it"
                )
            self._conn.execute("UPDATE pallets SET t_removed=? WHERE t_removed IS NULL", (t,))
            if pallet_id is None:
                pallet_id = self._conn.execute(
                    "SELECT coalesce(max(pallet_id), 0) + 1 FROM pallets"
                ).fetchone()[0]
            self._conn.execute(
                "INSERT INTO pallets(pallet_id, rows, cols, t_loaded) VALUES (?, ?, ?, ?)",
                (pallet_id, rows, cols, t),
            )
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
        with self.transaction():
            if self._conn.execute("SELECT 1 FROM intents WHERE t_done IS NULL").fetchone():
                raise TraceError(f"an intent is still open: {kind} {part_id} must wait for its confirmation")
            cur = self._conn.execute(
                "INSERT INTO intents(lot_id, part_id, kind, pallet_id, slot_row, slot_col, detail, t_intent)"
                " VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                (
                    lot_id,
                    part_id,
                    kind,
                    pallet_id,
                    slot[0] if slot else None,
                    slot[1] if slot else None,
                    None if detail is None else _dumps(detail),
                    t,
                ),
            )
        return int(cur.lastrowid)

    def settle_intent(self, outcome: str, *, t: float | None = None) -> None:
        """Close the open intent with its outcome; a confirmed place or reject moves the washer in the books
        in the same transaction (slot occupied / bin count + 1, gripper empty). Outcomes: ``picked``,
        ``missed``, ``placed``, ``rejected``, ``not_done`` (the washer is still in the gripper), ``asked``
        (the operator must tell), ``lost``."""
        t = self._clock() if t is None else t
        with self.transaction():
            row = self._conn.execute(
                "SELECT * FROM intents WHERE t_done IS NULL ORDER BY id DESC LIMIT 1"
            ).fetchone()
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
            self._conn.execute(
                "UPDATE intents SET t_done=?, outcome=? WHERE id=?", (t, outcome, it.intent_id)
            )

    def answer_uncertain(self, part_id: str, there: bool, *, source: str, t: float | None = None) -> str:
        """The operator's answer for an unconfirmed placement or drop of ``part_id``: the part's record and
        the slot (or bin) follow it; ``there=False`` traces the part lost. Returns ``"slot"`` or ``"bin"``."""
        t = self._clock() if t is None else t
        with self.transaction():
            slot = self._conn.execute(
                "SELECT pallet_id, slot_row, slot_col FROM pallet_slots WHERE part_id=? AND state='uncertain'",
                (part_id,),
            ).fetchone()
            if slot is not None:
                where = "slot"
                key = tuple(slot)
                if there:
                    self._conn.execute(
                        "UPDATE pallet_slots SET state='occupied', t=? WHERE pallet_id=? AND slot_row=? AND slot_col=?",
                        (t, *key),
                    )
                    self.update_part(
                        part_id,
                        status="done",
                        t_done=t,
                        pallet_id=str(key[0]),
                        slot_row=key[1],
                        slot_col=key[2],
                        t=t,
                    )
                else:
                    self._conn.execute(
                        "DELETE FROM pallet_slots WHERE pallet_id=? AND slot_row=? AND slot_col=?", key
                    )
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
            self._conn.execute(
                "INSERT INTO operator_actions(action, detail, source, lot_id, t) VALUES (?, ?, ?, ?, ?)",
                (action, None if detail is None else _dumps(detail), source, lot_id, t),
            )

    def operator_actions(self) -> list[dict[str, Any]]:
        return [
            {**dict(r), "detail": _loads(r["detail"])}
            for r in self._conn.execute("SELECT * FROM operator_actions ORDER BY id")
        ]

    def intents(self, lot_id: str | None = None) -> list[IntentRow]:
        sql = "SELECT * FROM intents" + (" WHERE lot_id=?" if lot_id else "") + " ORDER BY id"
        return [_intent(r) for r in self._conn.execute(sql, (lot_id,) if lot_id else ())]

    def max_part_number(self, lot_id: str) -> int:
        """The highest part number of ``lot_id`` given out, by a part record or a pick intent."""
        a = self._conn.execute("SELECT coalesce(max(n), 0) FROM parts WHERE lot_id=?", (lot_id,)).fetchone()[
            0
        ]
        best = int(a)
        for (pid,) in self._conn.execute(
            "SELECT part_id FROM intents WHERE lot_id=? AND kind='pick'", (lot_id,)
        ):
            suffix = pid.rsplit("-", 1)[-1]
            if suffix.isdigit():
                best = max(best, int(suffix))
        return best

    def open_lots(self) -> list[Lot]:
        return [
            Lot(**dict(r))
            for r in self._conn.execute("SELECT * FROM lots WHERE end_state IS NULL ORDER BY t_started")
        ]

    def reopen_lot(self, lot_id: str) -> None:
        """Resume a lot that ended without completing (its end state is cleared while it runs again)."""
        with self.transaction():
            row = self._conn.execute("SELECT end_state FROM lots WHERE lot_id=?", (lot_id,)).fetchone()
            if row is None:
                raise TraceError(f"no lot {lot_id!r}")
            if row[0] == "complete":
                raise TraceError(f"lot {lot_id!r} is complete: nothing to resume")
            self._conn.execute("UPDATE lots SET end_state=NULL, t_ended=NULL WHERE lot_id=?", (lot_id,))

    def _state(self, key: str) -> str | None:
        row = self._conn.execute("SELECT value FROM cell_state WHERE key=?", (key,)).fetchone()
        return row[0] if row else None

    def _set_state(self, key: str, value: str | None) -> None:
        self._conn.execute(
            "INSERT INTO cell_state(key, value) VALUES (?, ?) ON CONFLICT(key) DO UPDATE SET value=excluded.value",
            (key, value),
        )

    def _bin_add(self, n: int) -> None:
        self._set_state("reject_bin_count", str(int(self._state("reject_bin_count") or 0) + n))

    def _occupy(self, pallet_id: int, slot: tuple[int, int], part_id: str, state: str, t: float) -> None:
        try:
            self._conn.execute(
                "INSERT INTO pallet_slots(pallet_id, slot_row, slot_col, part_id, state, t) VALUES (?, ?, ?, ?, ?, ?)",
                (pallet_id, slot[0], slot[1], part_id, state, t),
            )
        except sqlite3.IntegrityError:
            holder = self._conn.execute(
                "SELECT part_id FROM pallet_slots WHERE pallet_id=? AND slot_row=? AND slot_col=?",
                (pallet_id, *slot),
            ).fetchone()
            raise TraceError(
                f"pallet {pallet_id} slot {slot[0]},{slot[1]} already holds {holder[0] if holder else '?'}"
            ) from None


def _intent(r: sqlite3.Row) -> IntentRow:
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


def _pair(row: sqlite3.Row, key: str) -> tuple[float, ...] | None:
    values = tuple(row[c] for c in _PAIR[key])
    return None if all(v is None for v in values) else values


def _part(row: sqlite3.Row) -> Part:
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
    )


def summarize_parts(parts: Sequence[Part]) -> dict[str, int]:
    """Count parts per verdict (None counted as ``unknown``)."""
    counts = dict.fromkeys(VERDICTS, 0)
    for p in parts:
        counts[p.verdict or "unknown"] += 1
    return counts
