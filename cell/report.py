"""Production report from the trace DB: counts, yield, defect Pareto, step cycle times, OEE.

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
  performance = ideal cycle time x parts / run time, quality = good / parts. The ideal cycle time is
  the ``ideal_cycle_s`` argument, else the lot's stored value; without one, performance and OEE are
  None. Performance is not capped, so a value above 1 says the ideal cycle time is too slow.
* ``parts_per_min`` = parts / run time in minutes (None without run time).
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections import Counter, defaultdict
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from cell.errors import InputError
from cell.trace import PartStep, TraceDB, summarize_parts

NOT_PLANNED = frozenset({"Stopped", "Idle", "Complete"})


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


def _defect_kind(defect: Any) -> str:
    if isinstance(defect, str):
        return defect
    if isinstance(defect, dict) and "kind" in defect:
        return str(defect["kind"])
    return json.dumps(defect, sort_keys=True)


def _ratio(a: float, b: float) -> float | None:
    return a / b if b > 0 else None


def oee(state_times_s: Mapping[str, float], parts: int, good: int, ideal_cycle_s: float | None) -> OEE:
    """OEE from the time spent in each PackML state (by label) and the parts made: availability = Execute
    over planned time (every state but Stopped, Idle, Complete), performance = ideal over actual run time,
    quality = good over parts. The lot report and the live HMI both use this."""
    run_s = state_times_s.get("Execute", 0.0)
    planned_s = sum(v for k, v in state_times_s.items() if k not in NOT_PLANNED)
    availability = _ratio(run_s, planned_s)
    performance = _ratio(ideal_cycle_s * parts, run_s) if ideal_cycle_s is not None else None
    quality = _ratio(good, parts)
    value = availability * performance * quality if None not in (availability, performance, quality) else None
    return OEE(availability, performance, quality, value, run_s, planned_s, ideal_cycle_s)


def part_cycle_times_s(steps: Sequence[PartStep]) -> dict[str, tuple[float, bool]]:
    """Each part's cycle (first step start to last step end, s) and whether every step went well."""
    spans: dict[str, list] = {}
    for s in steps:
        span = spans.setdefault(s.part_id, [s.t_start, s.t_end, True])
        span[0], span[1], span[2] = min(span[0], s.t_start), max(span[1], s.t_end), span[2] and s.ok
    return {p: (hi - lo, ok) for p, (lo, hi, ok) in spans.items()}


def build_report(
    db_path: str | Path, lot_id: str | None = None, *, ideal_cycle_s: float | None = None
) -> Report:
    """Report over one lot (``lot_id``) or every lot in the DB."""
    if ideal_cycle_s is not None and not ideal_cycle_s > 0:
        raise InputError("--ideal-cycle-s", f"{ideal_cycle_s}: must be > 0 s")
    with TraceDB(db_path, readonly=True) as db:
        lots = db.lots()
        if lot_id is not None:
            lots = [lot for lot in lots if lot.lot_id == lot_id]
            if not lots:
                known = ", ".join(lot.lot_id for lot in db.lots()) or "none"
                raise InputError(str(db_path), f"no lot {lot_id!r} (lots: {known})")
        parts = db.parts(lot_id)
        steps = db.part_steps(lot_id)
        states = db.state_changes(lot_id)
        alarms = db.alarms(lot_id)

    counts = summarize_parts(parts)
    n = len(parts)
    pareto = Counter(_defect_kind(d) for p in parts for d in (p.defects or []))
    defect_pareto = sorted(pareto.items(), key=lambda kv: (-kv[1], kv[0]))

    by_step: dict[str, list[tuple[float, bool]]] = defaultdict(list)
    for s in steps:
        by_step[s.step].append((s.duration_s, s.ok))
    step_times = {k: _stats([d for d, _ in v], [ok for _, ok in v]) for k, v in by_step.items()}
    cycles = part_cycle_times_s(steps)
    part_cycle = (
        _stats([d for d, _ in cycles.values()], [ok for _, ok in cycles.values()]) if cycles else None
    )

    state_times: dict[str, float] = defaultdict(float)
    for sc in states:
        state_times[sc.state_name] += sc.duration_s
    if ideal_cycle_s is None:
        stored = {lot.ideal_cycle_s for lot in lots if lot.ideal_cycle_s is not None}
        ideal_cycle_s = stored.pop() if len(stored) == 1 else None
    oee_ = oee(state_times, n, counts["good"], ideal_cycle_s)
    run_s = oee_.run_time_s
    return Report(
        lot_ids=[lot.lot_id for lot in lots],
        recipes=sorted({f"{lot.recipe_name}@{lot.recipe_digest[:12]}" for lot in lots}),
        parts=n,
        good=counts["good"],
        reject=counts["reject"],
        lost=counts["lost"],
        unknown=counts["unknown"],
        yield_frac=oee_.quality,
        defect_pareto=defect_pareto,
        step_times=dict(sorted(step_times.items())),
        part_cycle=part_cycle,
        parts_per_min=_ratio(n * 60.0, run_s),
        state_times_s=dict(sorted(state_times.items())),
        oee=oee_,
        alarms=len(alarms),
        alarms_active=sum(1 for a in alarms if a.t_cleared is None),
        alarm_codes=sorted(Counter(a.code for a in alarms).items(), key=lambda kv: (-kv[1], kv[0])),
    )


def _pct(x: float | None) -> str:
    return "-" if x is None else f"{100 * x:.1f} %"


def format_report(r: Report) -> str:
    """Plain-text report for the terminal."""
    lines = [
        f"lots       {', '.join(r.lot_ids) or '-'}",
        f"recipes    {', '.join(r.recipes) or '-'}",
        f"parts      {r.parts}   good {r.good}   reject {r.reject}   lost {r.lost}   unknown {r.unknown}",
        f"yield      {_pct(r.yield_frac)}",
        f"rate       {'-' if r.parts_per_min is None else f'{r.parts_per_min:.2f}'} parts/min of run time",
        f"OEE        {_pct(r.oee.oee)}  (availability {_pct(r.oee.availability)}, performance "
        f"{_pct(r.oee.performance)}, quality {_pct(r.oee.quality)}; run {r.oee.run_time_s:.1f} s of planned "
        f"{r.oee.planned_time_s:.1f} s, ideal cycle {'-' if r.oee.ideal_cycle_s is None else f'{r.oee.ideal_cycle_s:g} s'})",
        f"alarms     {r.alarms} ({r.alarms_active} active)"
        + ("" if not r.alarm_codes else "  " + ", ".join(f"{c} x{n}" for c, n in r.alarm_codes)),
    ]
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
