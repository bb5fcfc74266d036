"""The fault matrix's decisions, apart from running anything: which rows there are, which combinations are
not applicable (and why), the plan of each row, and whether a row's outcome passes.

A row is device x kind x workflow step x attempt. ``first``: the fault fires once, at the step of part
:data:`FAULT_PART`; ``retry``: it fires again when the step is retried after the recovery. A row passes when

* the unit rested in a defined PackML state after the fault and Clear, Reset, Start (Unhold for a hold)
  finished the lot (end state Complete);
* the expected alarm of the kinds table was raised and its message names the device and the device's own
  code (where the kind has one);
* the twin and the trace agree washer by washer: pallet slots, reject bin, gripper and floor (a dropped washer
  is traced ``lost``);
* the fault fired (a row whose fault never fired tests nothing).

The runner (``cell.faults.inproc``) executes rows and fills :class:`Outcome`; :func:`judge` decides.
"""

from __future__ import annotations

import fnmatch
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field

from cell.core.workflow import STEPS
from sim_adapters.fault_plan import KINDS, Fault, FaultPlan, Kind, Trigger

ATTEMPTS = ("first", "retry")
#: the lot of one row and the part whose step the fault hits (one part done before, one after)
LOT_PARTS = 2
FAULT_PART = 2
#: feeding steps happen at the start of a lot (an empty surface is dispensed onto, upside-down washers flipped)
EARLY_STEPS = ("feed", "flip")
#: the names a device goes by in alarm messages (adapters and in-process devices name cameras by camera)
DEVICE_NAMES: Mapping[str, tuple[str, ...]] = {
    "feeder": ("feeder",),
    "robot": ("robot",),
    "feeder_camera": ("feeder_camera", "camera.feeder", "feeder camera"),
    "inspection_camera": ("inspection_camera", "camera.inspection", "inspection camera"),
    "io": ("io", "door", "e-stop", "estop"),
}
#: the places a washer can be, in the order rows print them
PLACES = ("pallet", "reject_bin", "gripper", "feeder", "floor")
#: how long a lasting fault lasts in a row (s of wall time); longer where the cell needs several tries to see it
DURATION_S = 0.15
LONGER_S: Mapping[tuple[str, str, str], float] = {
    # one missed pick is an ordinary retry; a sensor that stays off spends the pick budget (PICK_BUDGET)
    ("io", "part_stuck_off", "pick"): 2.0,
    # the interlock monitor polls every 100 ms: an opening must outlast a poll on a loaded machine
    **{("io", k, s): 0.5 for k in ("door_open", "estop") for s in STEPS},
}
#: on the wire an I/O fault must outlast what the cell's reads see of it: the interlock monitor swallows a failed
#: poll and the guard reads itself once the snapshot is a poll period stale. A coupler answers one request
#: after the other: the reads queued behind the unanswered one time out too only while it outlasts two
#: Modbus adapter timeouts (1 s each)
WIRE_DURATION_S: Mapping[tuple[str, str], float] = {
    **{("io", k.kind): 1.0 for k in KINDS if k.device == "io"},
    ("io", "timeout"): 2.5,
    # the camera adapter retries an incomplete frame once: spoil frames for longer than a grab and its retry
    **{(cam, "incomplete_frames"): 1.0 for cam in ("feeder_camera", "inspection_camera")},
}


@dataclass(frozen=True)
class Row:
    device: str
    kind: str
    step: str
    attempt: str

    @property
    def key(self) -> str:
        return f"{self.device}/{self.kind}/{self.step}/{self.attempt}"

    @property
    def spec(self) -> Kind:
        return next(k for k in KINDS if (k.device, k.kind) == (self.device, self.kind))

    def plan(self, *, wire: bool = False) -> FaultPlan:
        """``wire``: durations for the wire simulators, where a fault must outlast the adapter's timeout."""
        part = 1 if self.step in EARLY_STEPS else FAULT_PART
        duration_s = LONGER_S.get((self.device, self.kind, self.step), DURATION_S)
        if wire:
            duration_s = WIRE_DURATION_S.get((self.device, self.kind), duration_s)
        params = (("duration_s", duration_s),) if self.spec.lasting else ()
        fault = Fault(
            self.device,
            self.kind,
            Trigger(at_step=self.step, part=part),
            times=1 if self.attempt == "first" else 2,
            params=params,
        )
        return FaultPlan(self.key, (fault,))


@dataclass(frozen=True)
class NotApplicable:
    device: str
    kind: str
    step: str
    reason: str


def rows(filters: Iterable[str] = ()) -> tuple[list[Row], list[NotApplicable]]:
    """Every meaningful row (and every combination left out, with the reason), optionally only those whose
    key ``device/kind/step/attempt`` matches one of the glob ``filters``."""
    pats = list(filters)
    out, na = [], []
    for k in KINDS:
        for step in STEPS:
            if step not in k.steps:
                na.append(
                    NotApplicable(
                        k.device,
                        k.kind,
                        step,
                        f"the cell sends {k.device} no {'/'.join(sorted(set(k.hits)))} in {step}",
                    )
                )
                continue
            for attempt in ATTEMPTS:
                r = Row(k.device, k.kind, step, attempt)
                if not pats or any(fnmatch.fnmatch(r.key, p) for p in pats):
                    out.append(r)
    return out, na


def sample(all_rows: list[Row], n: int) -> list[Row]:
    """``n`` rows spread over the devices and their kinds (first attempts first; the devices take turns, so
    any ``n`` >= 5 covers every device), deterministic: the wire subset and the fast test pick these."""
    firsts = [r for r in all_rows if r.attempt == "first"]
    per_device: dict[str, dict[str, list[Row]]] = {}
    for r in firsts:
        per_device.setdefault(r.device, {}).setdefault(r.kind, []).append(r)
    turns = [list(kinds.values()) for kinds in per_device.values()]
    by_kind: dict[int, list[Row]] = {}  # kinds in the order the devices take turns
    for i in range(max((len(t) for t in turns), default=0)):
        for t in turns:
            if i < len(t):
                by_kind[len(by_kind)] = t[i]
    picked: list[Row] = []
    depth = 0
    while len(picked) < n and any(len(v) > depth for v in by_kind.values()):
        for v in by_kind.values():
            if len(v) > depth and len(picked) < n:
                picked.append(v[depth])
        depth += 1
    return picked


@dataclass(frozen=True)
class Outcome:
    """What the runner saw for one row."""

    fault_state: str  # where the unit first rested after the fault fired (Complete if it never stopped)
    end_state: str  # after the recovery
    alarms: tuple[tuple[str, str], ...]  # (code, message) in order
    twin: Mapping[str, int]  # PLACES -> washers, per the twin
    db: Mapping[str, int]  # PLACES -> washers, per the trace (feeder: not traced, the twin's)
    pallet_equal: bool  # the twin's pallet slots == the DB's pallet map
    fired: int
    recovery: tuple[str, ...] = ()  # the commands the operator gave
    wall_s: float = 0.0
    error: str | None = None


DEFINED_REST_STATES = ("Aborted", "Held", "Suspended", "Stopped", "Idle", "Complete")


@dataclass(frozen=True)
class Verdict:
    passed: bool
    reasons: tuple[str, ...] = field(default=())


def alarm_matches(row: Row, code: str, message: str) -> bool:
    spec = row.spec
    if code != spec.alarm_for(row.step):
        return False
    text = message.lower()
    if not any(n in text for n in DEVICE_NAMES[row.device]) and spec.alarm not in ("PART_LOST",):
        return False
    return spec.device_code is None or spec.device_code.lower() in text


def same_slots(twin_slots: Iterable[tuple[int, int, int]], db_slots: Iterable[tuple[int, int, int]]) -> bool:
    """Whether the twin's occupied pallet slots ``(pallet, row, col)`` are the trace's, slot by slot: equal counts
    on different slots are a washer the trace has in the wrong place."""
    return set(twin_slots) == set(db_slots)


def judge(row: Row, o: Outcome) -> Verdict:
    why = []
    if o.error:
        why.append(f"error: {o.error}")
    if o.fired < 1:
        why.append("the fault never fired")
    if o.fault_state not in DEFINED_REST_STATES:
        why.append(f"after the fault the unit was in {o.fault_state}")
    if o.end_state != "Complete":
        why.append(f"recovery ended in {o.end_state}, not Complete")
    if not any(alarm_matches(row, c, m) for c, m in o.alarms):
        got = ", ".join(c for c, _ in o.alarms) or "none"
        why.append(
            f"no {row.spec.alarm_for(row.step)} alarm naming {row.device}{' ' + row.spec.device_code if row.spec.device_code else ''} (got {got})"
        )
    for place in PLACES:
        if o.twin.get(place, 0) != o.db.get(place, 0):
            why.append(f"{place}: twin {o.twin.get(place, 0)}, DB {o.db.get(place, 0)}")
    if not o.pallet_equal:
        why.append("pallet slots differ between twin and DB")
    return Verdict(not why, tuple(why))


def wire_rows(all_rows: list[Row]) -> list[Row]:
    """The rows the wire simulators can produce (``sim_adapters.wire_faults``: ``WIRE_KINDS``, less the
    ``WIRE_UNPLACEABLE`` steps)."""
    from sim_adapters.wire_faults import WIRE_KINDS, WIRE_UNPLACEABLE

    return [
        r
        for r in all_rows
        if r.kind in WIRE_KINDS[r.device] and (r.device, r.kind, r.step) not in WIRE_UNPLACEABLE
    ]


def places_text(p: Mapping[str, int]) -> str:
    return " ".join(f"{k}={p.get(k, 0)}" for k in PLACES)
