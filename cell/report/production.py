"""Production reports from the trace DB: per lot (or recipe, cell, shift, day) counts, yield, OEE; the detail of a
selection (defect Pareto, step cycle times, state times).

Definitions (all times in s, from the ``state_changes`` and ``part_steps`` tables):

* ``parts`` = every part record; ``good``/``reject``/``lost``/``unknown`` by verdict (no verdict yet
  counts as unknown). ``yield_frac = good / parts``.
* Defect Pareto: count per defect kind over all parts (a defect is a string or a mapping with a
  ``kind``), most frequent first, ties by name.
* Step cycle time: median and 95th percentile (linear interpolation) of each step's duration; the part
  cycle time is first step start to last step end of each part.
* Run time = time in Execute. Planned production time = time in every PackML state except Stopped,
  Idle and Complete (the unit is not asked to produce there); so Holding/Held, the suspend family,
  Starting/Completing, Stopping and the abort path all count as lost availability.
* OEE = availability x performance x quality with availability = run time / planned time,
  performance = sum over the parts of their lot's ideal cycle time / run time, quality = good / parts. The
  ideal cycle time is the ``ideal_cycle_s`` argument, else each lot's stored value; without one for every part,
  performance and OEE are None. A performance above 100 % is impossible: the ideal cycle time is wrong
  (slower than the cell really is); it is flagged in ``OEE.warnings`` and OEE is then not given.
* ``parts_per_min`` = parts / run time in minutes (None without run time).

Grouping and selection: parts count where they were created (``t_created``), state visits where they began
(``t_enter``), alarms where they were raised. ``shift`` and ``day`` use the local time zone's current offset
(a DST change is not split). Records of no lot (a fault before Start) count for cell, shift and day only.
The grouped summary is aggregated in the database (indexes in :mod:`cell.trace.schema`), so it stays
interactive on a plant's history; the detail loads the selected rows.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from collections import Counter, defaultdict
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from cell.errors import InputError
from cell.report.reader import TraceReader, reading

if TYPE_CHECKING:
    from cell.trace.records import PartStep

NOT_PLANNED = frozenset({"Stopped", "Idle", "Complete"})
GROUP_BY = ("lot", "recipe", "cell", "shift", "day")
#: Shift start hours (local time) of ``--group-by shift`` unless ``--shifts`` says otherwise.
DEFAULT_SHIFTS_H = (6, 14, 22)


@dataclass(frozen=True)
class Selection:
    """Which records a report covers (None: no restriction). Times are epoch seconds."""

    lot: str | None = None
    cell: str | None = None
    recipe: str | None = None
    since: float | None = None
    until: float | None = None

    def describe(self) -> str:
        parts = [
            f"{k} {v}"
            for k, v in dataclasses.asdict(self).items()
            if v is not None and k in ("lot", "cell", "recipe")
        ]
        if self.since is not None:
            parts.append("since " + time.strftime("%Y-%m-%d %H:%M", time.localtime(self.since)))
        if self.until is not None:
            parts.append("until " + time.strftime("%Y-%m-%d %H:%M", time.localtime(self.until)))
        return ", ".join(parts) or "everything"


@dataclass(frozen=True)
class StepStats:
    n: int
    median_s: float
    p95_s: float
    ok_frac: float


@dataclass(frozen=True)
class OEE:
    availability: float | None
    performance: float | None
    quality: float | None
    oee: float | None
    run_time_s: float
    planned_time_s: float
    ideal_cycle_s: float | None
    warnings: tuple[str, ...] = ()


@dataclass(frozen=True)
class GroupRow:
    """One row of a grouped report: ``key`` is the lot id, recipe, cell, shift or day."""

    key: str
    cells: tuple[str, ...]
    lots: int
    parts: int
    good: int
    reject: int
    lost: int
    unknown: int
    yield_frac: float | None
    parts_per_min: float | None
    oee: OEE
    alarms: int
    t_first: float | None


@dataclass(frozen=True)
class Report:
    lot_ids: list[str]
    recipes: list[str]
    parts: int
    good: int
    reject: int
    lost: int
    unknown: int
    yield_frac: float | None
    defect_pareto: list[tuple[str, int]]
    step_times: dict[str, StepStats]
    part_cycle: StepStats | None
    parts_per_min: float | None
    state_times_s: dict[str, float]
    oee: OEE
    alarms: int
    alarms_active: int
    alarm_codes: list[tuple[str, int]] = field(default_factory=list)
    cells: list[str] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["defect_pareto"] = [{"kind": k, "count": c} for k, c in self.defect_pareto]
        d["alarm_codes"] = [{"code": k, "count": c} for k, c in self.alarm_codes]
        return d


def percentile(values: Sequence[float], q: float) -> float:
    """``q``-th percentile (0..100) with linear interpolation between closest ranks."""
    if not values:
        raise ValueError("percentile of no values")
    xs = sorted(values)
    pos = (len(xs) - 1) * q / 100.0
    lo, hi = math.floor(pos), math.ceil(pos)
    return xs[lo] + (xs[hi] - xs[lo]) * (pos - lo)


def _stats(durations: Sequence[float], oks: Sequence[bool]) -> StepStats:
    return StepStats(
        len(durations), percentile(durations, 50), percentile(durations, 95), sum(oks) / len(oks)
    )


def defect_kind(defect: Any) -> str:
    if isinstance(defect, str):
        return defect
    if isinstance(defect, dict) and "kind" in defect:
        return str(defect["kind"])
    return json.dumps(defect, sort_keys=True)


def _ratio(a: float, b: float) -> float | None:
    return a / b if b > 0 else None


def check_ideal_cycle(ideal_cycle_s: float | None) -> None:
    if ideal_cycle_s is not None and not ideal_cycle_s > 0:
        raise InputError("--ideal-cycle-s", f"{ideal_cycle_s}: must be > 0 s")


def oee_of(
    *,
    run_s: float,
    planned_s: float,
    parts: int,
    good: int,
    ideal_total_s: float | None,
    ideal_label: float | None,
) -> OEE:
    """OEE components from the totals of a group. ``ideal_total_s`` = sum of the parts' ideal cycle times (None
    when some part has none). A performance above 1 is flagged and no OEE is given (see the module doc)."""
    availability = _ratio(run_s, planned_s)
    performance = _ratio(ideal_total_s, run_s) if ideal_total_s is not None else None
    quality = _ratio(good, parts)
    warnings: list[str] = []
    oee_value = None
    if performance is not None and performance > 1.0 + 1e-9:
        actual = run_s / parts if parts else float("nan")
        ideal = f"{ideal_label:g} s" if ideal_label is not None else "the lots' ideal cycle times"
        warnings.append(
            f"performance {100 * performance:.0f} % is above 100 %: the ideal cycle time ({ideal}) is wrong, the "
            f"cell ran {actual:.2f} s per part of run time; OEE not computed"
        )
    elif None not in (availability, performance, quality):
        oee_value = availability * performance * quality
    return OEE(availability, performance, quality, oee_value, run_s, planned_s, ideal_label, tuple(warnings))


def oee(state_times_s: Mapping[str, float], parts: int, good: int, ideal_cycle_s: float | None) -> OEE:
    """OEE from the time spent in each PackML state (by label) and the parts made, with one ideal cycle time
    for every part (see the module doc). The lot report and the live HMI both use it."""
    return oee_of(
        run_s=state_times_s.get("Execute", 0.0),
        planned_s=sum(v for k, v in state_times_s.items() if k not in NOT_PLANNED),
        parts=parts,
        good=good,
        ideal_total_s=None if ideal_cycle_s is None else ideal_cycle_s * parts,
        ideal_label=ideal_cycle_s,
    )


def cycle_times_s(steps: Iterable[tuple[Any, float, float, bool]]) -> dict[Any, tuple[float, bool]]:
    """Each part's cycle (first step start to last step end, s) and whether every step went well, from
    ``(part key, t_start, t_end, ok)`` of its steps."""
    spans: dict[Any, list] = {}
    for key, t_start, t_end, ok in steps:
        span = spans.setdefault(key, [t_start, t_end, True])
        span[0], span[1], span[2] = min(span[0], t_start), max(span[1], t_end), span[2] and ok
    return {k: (hi - lo, ok) for k, (lo, hi, ok) in spans.items()}


def part_cycle_times_s(steps: Sequence[PartStep]) -> dict[str, tuple[float, bool]]:
    """:func:`cycle_times_s` of one cell's :class:`PartStep` records, by part id."""
    return cycle_times_s((s.part_id, s.t_start, s.t_end, s.ok) for s in steps)


def detail_cycle_times_s(d: Detail) -> dict[tuple[str, str], tuple[float, bool]]:
    """:func:`cycle_times_s` of a report's selected steps, by (cell, part)."""
    return cycle_times_s(
        ((s["cell_id"], s["part_id"]), s["t_start"], s["t_end"], bool(s["ok"])) for s in d.steps
    )


# --- queries --------------------------------------------------------------------------------------------------
# SQL text for the DB-API driver (cell.report.reader): both dialects take the same text but for the placeholder
# (``r.ph``) and the floor of a division. Table and column names and the integers of the bucketing are ours; every
# value from the command line is a parameter.

#: The verdicts a grouped row counts in the database (``unknown`` is the rest of its parts).
_COUNTED = ("good", "reject", "lost")


@dataclass(frozen=True)
class _Bucketing:
    """How ``shift`` / ``day`` keys are computed in SQL and named in Python."""

    group_by: str
    utc_offset_s: int
    shifts_h: tuple[int, ...]

    def expr(self, col: str, dialect: str) -> str:
        if self.group_by == "day":
            return _floor_div(f"{col} + {int(self.utc_offset_s)}", 86400, dialect)
        start0 = self.shifts_h[0] * 3600
        shifted = f"({col} + {int(self.utc_offset_s - start0)})"
        day = _floor_div(shifted, 86400, dialect)
        into = f"({shifted} - {day} * 86400)"
        whens = " ".join(
            f"WHEN {into} < {(h - self.shifts_h[0]) * 3600} THEN {i}" for i, h in enumerate(self.shifts_h[1:])
        )
        last = len(self.shifts_h) - 1
        idx = f"CASE {whens} ELSE {last} END" if whens else str(last)
        return f"{day} * {len(self.shifts_h)} + {idx}"

    def bucket_of(self, t: float) -> int:
        """The bucket of time ``t`` (epoch s), computed as :meth:`expr` computes it in SQL."""
        if self.group_by == "day":
            return int((t + self.utc_offset_s) // 86400)
        shifted = t + self.utc_offset_s - self.shifts_h[0] * 3600
        day = int(shifted // 86400)
        into = shifted - day * 86400
        later = [i for i, h in enumerate(self.shifts_h[1:]) if into < (h - self.shifts_h[0]) * 3600]
        return day * len(self.shifts_h) + (later[0] if later else len(self.shifts_h) - 1)

    def start_of(self, bucket: int) -> float:
        """When bucket ``bucket`` begins (epoch s)."""
        if self.group_by == "day":
            return bucket * 86400.0 - self.utc_offset_s
        day, idx = divmod(bucket, len(self.shifts_h))
        return day * 86400.0 + self.shifts_h[idx] * 3600 - self.utc_offset_s

    def label(self, bucket: int) -> str:
        if self.group_by == "day":
            return time.strftime("%Y-%m-%d", time.gmtime(bucket * 86400))
        day, idx = divmod(bucket, len(self.shifts_h))
        start = day * 86400 + self.shifts_h[0] * 3600 + (self.shifts_h[idx] - self.shifts_h[0]) * 3600
        return time.strftime("%Y-%m-%d ", time.gmtime(start)) + f"S{idx + 1} {self.shifts_h[idx]:02d}:00"


def _floor_div(expr: str, divisor: int, dialect: str) -> str:
    if dialect == "postgresql":
        return f"CAST(floor(({expr}) / {divisor}.0) AS BIGINT)"
    # SQLite has no floor() in every build; epoch times are positive, where truncation is floor
    return f"CAST(({expr}) / {divisor}.0 AS INTEGER)"


class _Where:
    """The conditions of one statement and their parameters, in the reader's placeholder style."""

    def __init__(self, r: TraceReader) -> None:
        self.ph = r.ph
        self.conds: list[str] = []
        self.params: list[Any] = []

    def add(self, cond: str, *values: Any) -> _Where:
        """``cond`` holds one placeholder ``{}`` per value."""
        self.conds.append(cond.format(*([self.ph] * len(values))))
        self.params.extend(values)
        return self

    def cell_lot(self, sel: Selection, table: str = "") -> _Where:
        prefix = f"{table}." if table else ""
        if sel.cell is not None:
            self.add(f"{prefix}cell_id = {{}}", sel.cell)
        if sel.lot is not None:
            self.add(f"{prefix}lot_id = {{}}", sel.lot)
        return self

    def times(self, col: str, sel: Selection) -> _Where:
        if sel.since is not None:
            self.add(f"{col} >= {{}}", sel.since)
        if sel.until is not None:
            self.add(f"{col} < {{}}", sel.until)
        return self

    @property
    def sql(self) -> str:
        return " WHERE " + " AND ".join(self.conds) if self.conds else ""


def cells_of(db: str | Path | TraceReader) -> list[str]:
    """The cells that have lots in ``db``."""
    with reading(db) as r:
        return sorted(row[0] for row in r.rows("SELECT DISTINCT cell_id FROM lots"))


def _lots(r: TraceReader, sel: Selection) -> dict[tuple[str, str], dict[str, Any]]:
    w = _Where(r).cell_lot(sel)
    if sel.recipe is not None:
        w.add("recipe_name = {}", sel.recipe)
    rows = r.dicts(f"SELECT * FROM lots{w.sql} ORDER BY t_started, cell_id, lot_id", w.params)
    return {(row["cell_id"], row["lot_id"]): row for row in rows}


def _no_lot_error(r: TraceReader, sel: Selection) -> InputError:
    known = sorted({row[0] for row in r.rows("SELECT lot_id FROM lots LIMIT 50")})
    what = f"no lot {sel.lot!r}" + (f" ({sel.describe()})" if sel != Selection(lot=sel.lot) else "")
    return InputError(r.given, f"{what} (lots: {', '.join(known) or 'none'})")


class _Acc:
    """Totals of one group while the aggregated rows are folded in."""

    def __init__(self) -> None:
        self.cells: set[str] = set()
        self.lots: set[tuple[str, str]] = set()
        self.counts = dict.fromkeys(_COUNTED, 0)
        self.parts = 0
        self.ideal_total: float | None = 0.0
        self.ideals: set[float | None] = set()
        self.state_s: dict[str, float] = defaultdict(float)
        self.alarms = 0
        self.t_first: float | None = None

    def first(self, t: float | None) -> None:
        if t is not None and (self.t_first is None or t < self.t_first):
            self.t_first = t

    def row(self, key: str, ideal_override: float | None) -> GroupRow:
        run_s = self.state_s.get("Execute", 0.0)
        planned_s = sum(v for k, v in self.state_s.items() if k not in NOT_PLANNED)
        label = (
            ideal_override
            if ideal_override is not None
            else (next(iter(self.ideals)) if len(self.ideals) == 1 else None)
        )
        good = self.counts["good"]
        return GroupRow(
            key=key,
            cells=tuple(sorted(self.cells)),
            lots=len(self.lots),
            parts=self.parts,
            good=good,
            reject=self.counts["reject"],
            lost=self.counts["lost"],
            unknown=self.parts - good - self.counts["reject"] - self.counts["lost"],
            yield_frac=_ratio(good, self.parts),
            parts_per_min=_ratio(self.parts * 60.0, run_s),
            oee=oee_of(
                run_s=run_s,
                planned_s=planned_s,
                parts=self.parts,
                good=good,
                ideal_total_s=self.ideal_total,
                ideal_label=label,
            ),
            alarms=self.alarms,
            t_first=self.t_first,
        )


def group_report(
    db: str | Path | TraceReader,
    group_by: str = "lot",
    selection: Selection | None = None,
    *,
    ideal_cycle_s: float | None = None,
    shifts_h: Sequence[int] = DEFAULT_SHIFTS_H,
) -> list[GroupRow]:
    """One row per lot, recipe, cell, shift or day of the selected records, aggregated in the database."""
    if group_by not in GROUP_BY:
        raise InputError("--group-by", f"{group_by!r}: must be one of {', '.join(GROUP_BY)}")
    check_ideal_cycle(ideal_cycle_s)
    sel = selection or Selection()
    shifts = check_shifts(shifts_h)
    bucketing = (
        _Bucketing(group_by, time.localtime().tm_gmtoff, shifts) if group_by in ("shift", "day") else None
    )
    with reading(db) as r:
        lots = _lots(r, sel)
        if sel.lot is not None and not lots:
            raise _no_lot_error(r, sel)
        by_lot_only = sel.lot is not None or sel.recipe is not None or group_by in ("lot", "recipe")
        accs: dict[Any, _Acc] = defaultdict(_Acc)

        def grouped(table: str, tcol: str, aggs: str, w: _Where | None = None) -> Iterator[tuple]:
            keys = ["cell_id", "lot_id"]
            if bucketing is not None:
                keys.append(bucketing.expr(tcol, r.dialect))
            w = (w or _Where(r)).cell_lot(sel).times(tcol, sel)
            columns = ", ".join([*keys[:2], *(f"{k} AS bucket" for k in keys[2:])])
            stmt = f"SELECT {columns}, {aggs} FROM {table}{w.sql} GROUP BY {', '.join(keys)}"
            for row in r.rows(stmt, w.params):
                cell, lot = row[0], row[1]
                info = lots.get((cell, lot))
                if info is None and (lot is not None or by_lot_only):
                    continue  # a lot outside the selection (or, grouping by lot, a record of no lot)
                b = row[2] if bucketing is not None else None
                key = {
                    "lot": (cell, lot),
                    "recipe": info["recipe_name"] if info is not None else None,
                    "cell": cell,
                }.get(group_by, b)
                acc = accs[key]
                acc.cells.add(cell)
                if lot is not None:
                    acc.lots.add((cell, lot))
                yield acc, info, row[3 if bucketing is not None else 2 :]

        verdict_sums = ", ".join(f"sum(CASE WHEN verdict = '{v}' THEN 1 ELSE 0 END)" for v in _COUNTED)
        for acc, info, (n, good, reject, lost, t_first) in grouped(
            "parts", "t_created", f"count(*), {verdict_sums}, min(t_created)"
        ):
            acc.parts += n
            acc.counts["good"] += good or 0
            acc.counts["reject"] += reject or 0
            acc.counts["lost"] += lost or 0
            acc.first(t_first)
            ideal = ideal_cycle_s if ideal_cycle_s is not None else (info["ideal_cycle_s"] if info else None)
            acc.ideals.add(ideal)
            acc.ideal_total = (
                None if ideal is None or acc.ideal_total is None else acc.ideal_total + ideal * n
            )
        for state_name in _state_names(r, sel):
            for acc, _info, (dur, t_first) in grouped(
                "state_changes", "t_enter", "sum(duration_s), min(t_enter)",
                _Where(r).add("state_name = {}", state_name),
            ):  # fmt: skip
                acc.state_s[state_name] += dur or 0.0
                acc.first(t_first)
        for acc, _info, (n,) in grouped("alarms", "t_raised", "count(*)"):
            acc.alarms += n
    rows = []
    for key, acc in accs.items():
        if group_by == "lot":
            label = key[1]
        elif group_by in ("shift", "day"):
            label = bucketing.label(int(key))
        else:
            label = str(key)
        rows.append(acc.row(label, ideal_cycle_s))
    if group_by == "lot":
        order = {k: i for i, k in enumerate(lots)}
        rows.sort(key=lambda r: min(order.get((c, r.key), 0) for c in r.cells))
    else:
        rows.sort(key=lambda r: r.key)
    return rows


def check_shifts(shifts_h: Sequence[int]) -> tuple[int, ...]:
    """The shift start hours, sorted; :class:`InputError` unless they are distinct hours 0..23."""
    shifts = tuple(sorted(int(h) for h in shifts_h))
    if not shifts or any(not 0 <= h < 24 for h in shifts) or len(set(shifts)) != len(shifts):
        raise InputError("--shifts", f"{','.join(map(str, shifts_h))}: distinct start hours 0..23")
    return shifts


def current_shift(t: float, shifts_h: Sequence[int] = DEFAULT_SHIFTS_H) -> tuple[float, str]:
    """The start (epoch s) and the label of the shift holding time ``t``, as ``--group-by shift`` buckets it."""
    b = _Bucketing("shift", time.localtime().tm_gmtoff, check_shifts(shifts_h))
    bucket = b.bucket_of(t)
    return b.start_of(bucket), b.label(bucket)


def _state_names(r: TraceReader, sel: Selection) -> list[str]:
    w = _Where(r).cell_lot(sel)
    return [row[0] for row in r.rows(f"SELECT DISTINCT state_name FROM state_changes{w.sql}", w.params)]


@dataclass(frozen=True)
class Detail:
    """The selected records themselves (each a dict by column name), for the detailed report, the charts and the
    CSV export."""

    lots: list[dict[str, Any]]
    parts: list[dict[str, Any]]
    steps: list[dict[str, Any]]
    states: list[dict[str, Any]]
    alarms: list[dict[str, Any]]


def load_detail(db: str | Path | TraceReader, selection: Selection | None = None) -> Detail:
    sel = selection or Selection()
    with reading(db) as r:
        lots = _lots(r, sel)
        if sel.lot is not None and not lots:
            raise _no_lot_error(r, sel)
        keep_no_lot = sel.lot is None and sel.recipe is None

        def rows(table: str, tcol: str, *, order: str) -> list[dict[str, Any]]:
            w = _Where(r).cell_lot(sel).times(tcol, sel)
            return [
                row
                for row in r.dicts(f"SELECT * FROM {table}{w.sql} ORDER BY {order}", w.params)
                if (row["cell_id"], row["lot_id"]) in lots or (row["lot_id"] is None and keep_no_lot)
            ]

        parts = rows("parts", "t_created", order="cell_id, lot_id, n")
        w = _Where(r).cell_lot(sel, "p").times("p.t_created", sel)
        stmt = (
            "SELECT s.*, p.lot_id FROM part_steps AS s JOIN parts AS p ON p.cell_id = s.cell_id AND p.part_id = "
            f"s.part_id{w.sql} ORDER BY s.cell_id, s.id"
        )
        steps = [row for row in r.dicts(stmt, w.params) if (row["cell_id"], row["lot_id"]) in lots]
        states = rows("state_changes", "t_enter", order="cell_id, id")
        alarms = rows("alarms", "t_raised", order="cell_id, id")
    return Detail(list(lots.values()), parts, steps, states, alarms)


def build_report(
    db_path: str | Path,
    lot_id: str | None = None,
    *,
    ideal_cycle_s: float | None = None,
    selection: Selection | None = None,
    cell: str | None = None,
) -> Report:
    """The detailed report over one lot (``lot_id``, of ``cell`` if given), a selection, or every lot."""
    check_ideal_cycle(ideal_cycle_s)
    sel = selection or Selection(lot=lot_id, cell=cell)
    return summarize(load_detail(db_path, sel), ideal_cycle_s=ideal_cycle_s)


def summarize(d: Detail, *, ideal_cycle_s: float | None = None) -> Report:
    counts = Counter(p["verdict"] or "unknown" for p in d.parts)
    n = len(d.parts)
    pareto = Counter(defect_kind(x) for p in d.parts for x in (json.loads(p["defects_json"] or "[]")))
    defect_pareto = sorted(pareto.items(), key=lambda kv: (-kv[1], kv[0]))

    by_step: dict[str, list[tuple[float, bool]]] = defaultdict(list)
    for s in d.steps:
        by_step[s["step"]].append((s["t_end"] - s["t_start"], bool(s["ok"])))
    step_times = {k: _stats([x for x, _ in v], [ok for _, ok in v]) for k, v in by_step.items()}
    cycles = detail_cycle_times_s(d)
    part_cycle = (
        _stats([c for c, _ in cycles.values()], [ok for _, ok in cycles.values()]) if cycles else None
    )

    state_times: dict[str, float] = defaultdict(float)
    for sc in d.states:
        state_times[sc["state_name"]] += sc["duration_s"]
    run_s = state_times.get("Execute", 0.0)
    planned_s = sum(v for k, v in state_times.items() if k not in NOT_PLANNED)

    ideal_of = {(lot["cell_id"], lot["lot_id"]): lot["ideal_cycle_s"] for lot in d.lots}
    ideals = [
        ideal_cycle_s if ideal_cycle_s is not None else ideal_of.get((p["cell_id"], p["lot_id"]))
        for p in d.parts
    ]
    ideal_total = None if None in ideals else float(sum(ideals))
    stored = {v for v in ideal_of.values() if v is not None}
    label = ideal_cycle_s if ideal_cycle_s is not None else (stored.pop() if len(stored) == 1 else None)
    return Report(
        lot_ids=[lot["lot_id"] for lot in d.lots],
        recipes=sorted({f"{lot['recipe_name']}@{lot['recipe_digest'][:12]}" for lot in d.lots}),
        parts=n,
        good=counts["good"],
        reject=counts["reject"],
        lost=counts["lost"],
        unknown=counts["unknown"],
        yield_frac=_ratio(counts["good"], n),
        defect_pareto=defect_pareto,
        step_times=dict(sorted(step_times.items())),
        part_cycle=part_cycle,
        parts_per_min=_ratio(n * 60.0, run_s),
        state_times_s=dict(sorted(state_times.items())),
        oee=oee_of(
            run_s=run_s,
            planned_s=planned_s,
            parts=n,
            good=counts["good"],
            ideal_total_s=ideal_total,
            ideal_label=label,
        ),
        alarms=len(d.alarms),
        alarms_active=sum(1 for a in d.alarms if a["t_cleared"] is None),
        alarm_codes=sorted(Counter(a["code"] for a in d.alarms).items(), key=lambda kv: (-kv[1], kv[0])),
        cells=sorted({lot["cell_id"] for lot in d.lots}),
    )


def _pct(x: float | None) -> str:
    return "-" if x is None else f"{100 * x:.1f} %"


def _oee_line(o: OEE) -> str:
    return (
        f"{_pct(o.oee)}  (availability {_pct(o.availability)}, performance {_pct(o.performance)}"
        f"{' (WRONG ideal cycle time)' if o.warnings else ''}, quality {_pct(o.quality)}; run {o.run_time_s:.1f} s "
        f"of planned {o.planned_time_s:.1f} s, ideal cycle {'-' if o.ideal_cycle_s is None else f'{o.ideal_cycle_s:g} s'})"
    )


def format_report(r: Report) -> str:
    """Plain-text detailed report for the terminal."""
    lines = [
        f"lots       {', '.join(r.lot_ids) or '-'}",
        f"recipes    {', '.join(r.recipes) or '-'}",
        f"parts      {r.parts}   good {r.good}   reject {r.reject}   lost {r.lost}   unknown {r.unknown}",
        f"yield      {_pct(r.yield_frac)}",
        f"rate       {'-' if r.parts_per_min is None else f'{r.parts_per_min:.2f}'} parts/min of run time",
        f"OEE        {_oee_line(r.oee)}",
        *(f"warning    {w}" for w in r.oee.warnings),
        f"alarms     {r.alarms} ({r.alarms_active} active)"
        + ("" if not r.alarm_codes else "  " + ", ".join(f"{c} x{n}" for c, n in r.alarm_codes)),
    ]
    if len(r.cells) > 1:
        lines.insert(0, f"cells      {', '.join(r.cells)}")
    if r.defect_pareto:
        lines.append("defects    " + ", ".join(f"{k} {c}" for k, c in r.defect_pareto))
    if r.step_times or r.part_cycle:
        lines.append("")
        lines.append(f"{'step':<12}{'n':>6}{'median s':>11}{'p95 s':>9}{'ok':>8}")
        rows = list(r.step_times.items()) + ([("(part)", r.part_cycle)] if r.part_cycle else [])
        for name, st in rows:
            lines.append(f"{name:<12}{st.n:>6}{st.median_s:>11.3f}{st.p95_s:>9.3f}{_pct(st.ok_frac):>8}")
    if r.state_times_s:
        lines.append("")
        lines.append("state times  " + ", ".join(f"{k} {v:.1f} s" for k, v in r.state_times_s.items()))
    return "\n".join(lines)


GROUP_COLUMNS = ("cells", "lots", "parts", "good", "reject", "lost", "unknown", "yield", "parts/min", "avail",
                 "perf", "quality", "OEE", "alarms")  # fmt: skip


def group_cells(g: GroupRow) -> list[str]:
    """The printed cells of one grouped row, in :data:`GROUP_COLUMNS` order (after the key)."""
    perf = _pct(g.oee.performance) + ("!" if g.oee.warnings else "")
    return [
        ",".join(g.cells), str(g.lots), str(g.parts), str(g.good), str(g.reject), str(g.lost), str(g.unknown),
        _pct(g.yield_frac), "-" if g.parts_per_min is None else f"{g.parts_per_min:.2f}", _pct(g.oee.availability),
        perf, _pct(g.oee.quality), _pct(g.oee.oee), str(g.alarms),
    ]  # fmt: skip


def format_groups(rows: Sequence[GroupRow], group_by: str) -> str:
    """The grouped report as an aligned table; a flagged performance is marked ``!`` and explained below."""
    header = [group_by, *GROUP_COLUMNS]
    body = [[g.key, *group_cells(g)] for g in rows]
    widths = (
        [max(len(x) for x in col) for col in zip(header, *body, strict=True)]
        if body
        else [len(h) for h in header]
    )
    out = ["  ".join(x.ljust(w) if i == 0 else x.rjust(w) for i, (x, w) in enumerate(zip(line, widths, strict=True)))
           for line in [header, *body]]  # fmt: skip
    if not body:
        out.append("(no records)")
    for g in rows:
        out.extend(f"! {group_by} {g.key}: {w}" for w in g.oee.warnings)
    return "\n".join(out)
