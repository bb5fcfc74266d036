"""A fault plan on the wire: each simulator process runs a :class:`~sim_adapters.fault_plan.TriggerEngine`
over its own rows of the plan, at its command dispatch, and applies what fires through its own fault knobs.

The plan file is the one ``cell run --sim --faults`` takes; ``cell sim serve|lot --faults PLAN`` passes it
to every simulator as ``--faults FILE``. What the wire cannot know, it infers from the device's own commands:

* **the step** (for ``at_step`` triggers):

  ======================  =====================================================================================
  feeder                  a flip motion (flip, flip-forward, flip-backward) is ``flip``, every other motion
                          ``feed``
  robot                   from the gripper and the motion sequence the cell's skills send: motions with an
                          empty gripper ``pick``; with a washer in it the first motion (the depart after the
                          grip) is still ``pick``, the second (to the inspection rig) ``inspect``, the rest
                          ``palletize``; the depart after a release ``palletize``
  feeder_camera           every trigger is ``identify``
  inspection_camera       every trigger is ``inspect``
  io                      the coupler sees only input reads (the cell's and the interlock monitor's) and its
                          outputs: while the light tower is green (the cell's Execute), reads with an empty
                          gripper belong to feed, flip, identify and pick, with a washer in it to inspect and
                          palletize (a trigger at any of a group fires on the group's first read); reads while
                          it is not green belong to no step
  ======================  =====================================================================================

  "Holding a washer" is the twin's ``part_present`` (what the gripper's sensor would read).
* **the part number**: the washers the twin has finished (pallet + reject bin + floor) + 1, which is the
  cell's ``parts_done + 1`` on a fresh twin. A twin that outlives lots (``cell sim serve`` over several
  ``cell run``) keeps counting: part N is then the N-th washer since the twin was created.

Lasting faults (``duration_s``) end on a timer of wall time in the simulator (:meth:`WireFaults.command`
returns them with their duration; the simulator schedules the end on its own loop).

Kinds a simulator cannot produce on its wire are refused when the plan is loaded (:func:`check_wire_plan`),
with one line naming the fault: a plan that cannot run is an error, not a quiet no-op.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from sim_adapters.fault_plan import (
    FEEDER_MOTIONS,
    STEPS,
    Fault,
    FaultPlan,
    FaultPlanError,
    TriggerEngine,
    load_plan,
)

#: the kinds each wire simulator produces (the rest of KINDS run in-process only)
WIRE_KINDS: Mapping[str, frozenset[str]] = {
    "feeder": frozenset(
        {
            "timeout",
            "garbage",
            "servo_error",
            "error_state",
            "not_initialized",
            "no_sync",
            "invalid_reply",
            "disconnect",
            "killed",
            "frozen",
        }
    ),
    "robot": frozenset(
        {"timeout", "garbage", "unreachable", "power_off", "disconnect", "killed", "frozen", "dropped_washer"}
    ),
    "feeder_camera": frozenset({"no_frames", "lost_packets", "incomplete_frames"}),
    "inspection_camera": frozenset({"no_frames", "lost_packets", "incomplete_frames"}),
    "io": frozenset(
        {
            "timeout",
            "modbus_exception",
            "gateway_exception",
            "door_open",
            "estop",
            "part_stuck_on",
            "part_stuck_off",
        }
    ),
}

#: (device, kind, step) rows a wire simulator cannot place where the in-process one does, and why
WIRE_UNPLACEABLE: Mapping[tuple[str, str, str], str] = {
    (
        "io",
        "part_stuck_off",
        step,
    ): "the first read with a washer in the gripper is the pick's own part check: "
    "the coupler cannot hold a lying sensor back for the inspection or the release"
    for step in ("inspect", "palletize")
}

FLIP_MOTIONS = frozenset(m for m in FEEDER_MOTIONS if m.startswith("flip"))
#: the io coupler's two groups of steps (see the module docstring)
IO_EMPTY_STEPS = ("feed", "flip", "identify", "pick")
IO_HOLDING_STEPS = ("inspect", "palletize")
assert set(IO_EMPTY_STEPS) | set(IO_HOLDING_STEPS) == set(STEPS)


def check_wire_plan(plan: FaultPlan, where: str) -> None:
    """Raise :class:`FaultPlanError` naming the first fault the wire simulators cannot produce."""
    for i, f in enumerate(plan.faults):
        if f.kind not in WIRE_KINDS[f.device]:
            raise FaultPlanError(
                f"{where}: faults[{i}].kind",
                f"{f.kind!r}: the {f.device} wire simulator cannot produce it (on the wire: "
                f"{', '.join(sorted(WIRE_KINDS[f.device]))}; the rest run in-process, cell run --sim)",
            )


def load_wire_plan(path: str | Path) -> FaultPlan:
    """The plan at ``path``, checked for the wire (:class:`FaultPlanError` otherwise)."""
    plan = load_plan(path)
    check_wire_plan(plan, str(path))
    return plan


def add_faults_argument(parser) -> None:
    parser.add_argument(
        "--faults",
        metavar="FILE",
        help="a fault plan (YAML, sim_adapters.fault_plan): this device's rows fire here",
    )


def feeder_steps(command: str) -> tuple[str, ...]:
    if command in FLIP_MOTIONS:
        return ("flip",)
    return ("feed",) if command in FEEDER_MOTIONS else ()


def io_steps(holding: bool) -> tuple[str, ...]:
    return IO_HOLDING_STEPS if holding else IO_EMPTY_STEPS


@dataclass
class RobotSteps:
    """The robot's step from its own commands (module docstring): fed each motion and gripper change."""

    holding_moves: int = 0  # motions since the gripper took a washer (-1: just released)
    holding: bool = False

    def motion(self, holding: bool, skill: str = "move_to") -> str:
        if holding != self.holding:  # the twin saw a grip or a release since the last motion
            self.holding, self.holding_moves = holding, 0 if holding else -1
        if not holding:
            # the depart from the pallet slot still palletizes; after the reject bin's drop none follows
            step = "palletize" if self.holding_moves == -1 and skill == "depart" else "pick"
            self.holding_moves = 0
            return step
        self.holding_moves += 1
        return ("pick", "inspect")[self.holding_moves - 1] if self.holding_moves <= 2 else "palletize"


@dataclass(frozen=True)
class Hits:
    """What fired on one command: ``once`` (one-shot faults, act on this command), ``begun`` (lasting faults
    that start now; the simulator ends them after ``fault.duration_s``), ``active`` (lasting faults in force,
    including those begun now)."""

    once: tuple[Fault, ...] = ()
    begun: tuple[Fault, ...] = ()
    active: tuple[Fault, ...] = ()


@dataclass
class WireFaults:
    """One simulator's rows of a plan. ``finished``: the twin's finished-washer count (None: no twin, part 1);
    ``clock``: seconds (after_s triggers count from the creation)."""

    plan: FaultPlan
    device: str
    finished: Callable[[], int] | None = None
    clock: Callable[[], float] = time.monotonic
    engine: TriggerEngine = field(init=False)
    _active: dict[int, Fault] = field(default_factory=dict, init=False)  # id -> lasting fault in force
    _ids: int = field(default=0, init=False)

    def __post_init__(self) -> None:
        self.plan = self.plan.for_device(self.device)
        self.engine = TriggerEngine(self.plan)
        self.t0 = self.clock()

    @property
    def empty(self) -> bool:
        return not self.plan.faults

    def part(self) -> int:
        if self.finished is None:
            return 1
        try:
            return int(self.finished()) + 1
        except Exception:  # noqa: BLE001 - a twin hiccup must not become a device fault; part unknown: 1
            return 1

    def command(self, command: str, steps: tuple[str, ...] = ()) -> Hits:
        """The device received ``command`` during ``steps`` (inferred, see the module docstring)."""
        if self.empty:
            return Hits()
        if steps and any(f.trigger.at_step in steps for f in self.plan.faults):
            part = self.part()
            for step in steps:
                self.engine.step_entered(step, part)
        once, begun = [], []
        for fault in self.engine.command(self.device, command, self.clock() - self.t0):
            if fault.row.lasting:
                begun.append(fault)
            else:
                once.append(fault)
        return Hits(tuple(once), tuple(begun), (*self._active.values(), *begun))

    def started(self, fault: Fault) -> int:
        """Record a lasting fault in force; the id to give :meth:`ended`."""
        self._ids += 1
        self._active[self._ids] = fault
        return self._ids

    def ended(self, key: int) -> Fault | None:
        return self._active.pop(key, None)

    def status(self) -> dict[str, Any]:
        return {
            "fired": len(self.engine.fired),
            "pending": self.engine.pending,
            "active": sorted({f.kind for f in self._active.values()}),
        }


def finished_from_twin(twin) -> Callable[[], int] | None:
    """The twin's finished-washer count (pallet + reject bin + floor), for :attr:`WireFaults.finished`."""
    if twin is None:
        return None

    def finished() -> int:
        c = twin.conservation()
        return int(c["pallet"]) + int(c["reject_bin"]) + int(c["floor"])

    return finished


def wire_faults_from_args(path: str | None, device: str, twin) -> WireFaults | None:
    """``--faults FILE`` of a simulator process: its :class:`WireFaults`, or None without the option. A bad
    plan raises :class:`FaultPlanError` (the process reports it in one line and exits 2)."""
    if not path:
        return None
    return WireFaults(load_wire_plan(path), device, finished=finished_from_twin(twin))
