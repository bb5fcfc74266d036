"""The trace's typed rows (lots, parts, steps, alarms, intents, the physical state, the intent mark, state visits,
images), its error, and the conversions between a part's fields and its columns."""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from cell.trace import schema as ts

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
class Mark:
    """How far the trace had got: its last intent and the pallet in place (the intent mark, :mod:`cell.trace.mark`)."""

    intent_id: int = 0
    kind: str | None = None
    part_id: str | None = None
    outcome: str | None = None
    pallet_id: int | None = None
    occupied: int = 0  # occupied slots of that pallet (its high-water mark: slots are only ever added)
    rows: int | None = None  # that pallet's size
    cols: int | None = None
    seq: int = 0
    t: float = 0.0

    def intended(self, intent_id: int, kind: str, part_id: str) -> Mark:
        """This mark after a new (open) intent."""
        return Mark(intent_id, kind, part_id, None, self.pallet_id, self.occupied, self.rows, self.cols)

    def settled(self, outcome: str, *, occupied: int = 0) -> Mark:
        """This mark after its intent was settled with ``outcome``, ``occupied`` more slots of its pallet
        occupied."""
        return Mark(
            self.intent_id,
            self.kind,
            self.part_id,
            outcome,
            self.pallet_id,
            self.occupied + occupied,
            self.rows,
            self.cols,
        )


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
_FIELD_SET = frozenset(PART_FIELDS)


_TEXT = frozenset(
    {"feeder_image_ref", "inspection_image_ref", "orientation_label", "pallet_id", "reject_bin", "status"}
)


#: Types whose values JSON takes as they are (the exact types: a subclass goes the long way below)
_PLAIN_TYPES = frozenset({str, int, float, bool, type(None)})


def _jsonable(value: Any) -> Any:
    # the plain shapes first, by exact type: a part's teeth are dozens of small values, and the generic checks
    # below (a dataclass? a Mapping ABC?) cost ten times the conversion
    kind = type(value)
    if kind in _PLAIN_TYPES:
        return value
    if kind is dict:
        return {k if type(k) is str else str(k): _jsonable(v) for k, v in value.items()}
    if kind is list or kind is tuple:
        return [_jsonable(v) for v in value]
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return dataclasses.asdict(value)
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if hasattr(value, "item") and callable(value.item):  # numpy scalars
        return value.item()
    return value


def _not_json(value: Any) -> Any:
    """A value of no JSON type (a dataclass, another Mapping, a numpy scalar) as :func:`_jsonable` makes it."""
    out = _jsonable(value)
    if out is value:
        raise TypeError(f"Object of type {type(value).__name__} is not JSON serializable")
    return out


def _dumps(value: Any) -> str:
    # JSON's own types straight to its C encoder (a part's teeth: walking them first cost as much as the
    # encoding); the rest through _jsonable on the way. A key JSON refuses (a tuple) takes the whole long way.
    try:
        return _ENCODER_DIRECT.encode(value)
    except TypeError:
        return _ENCODER.encode(_jsonable(value))


#: ``json.dumps`` with options makes an encoder per call; the trace's JSON columns share these
_ENCODER = json.JSONEncoder(separators=(",", ":"), allow_nan=False)
_ENCODER_DIRECT = json.JSONEncoder(separators=(",", ":"), allow_nan=False, default=_not_json)


def _loads(text: str | None) -> Any:
    return None if text is None else json.loads(text)


def _columns(fields: Mapping[str, Any]) -> dict[str, Any]:
    if not _FIELD_SET.issuperset(fields):
        unknown = sorted(set(fields) - _FIELD_SET)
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
