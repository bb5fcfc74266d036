"""The runner: performs what the workflow core (``cell.core.workflow``) decides, through the device protocols.

One asyncio task owns the PackML machine (``cell.core.packml``), the devices and the core. In Execute it asks the
core for the next action, performs it and feeds the result back; the core's step is mirrored in Execute's
substate. While the robot carries a part to the inspection rig and the pallet, the next feeder image is taken
and analysed in the background (the robot is then clear of the feeder camera), so the robot rarely waits for
vision.

Write-ahead
-----------
Every motion that changes where a washer is (pick, place, reject) is committed to the trace as an intent
*before* the motion is sent and settled after, so a crash or a fault at any instant leaves a record from which
the restart knows where the washer can be (``Workflow.reconcile``). The physical state (pallet map, reject bin,
gripper) lives in the trace DB and a new run continues from it.

Safe points
-----------
Operator commands (console, HMI, PLC) are queued and acted on only at the start of a step (or while waiting),
never in the middle of a motion. A washer in the gripper always has a defined next step:

* Hold / Suspend keep it in the gripper; Unhold / Unsuspend continue where the step sequence left off.
* Stop finishes it (inspect if needed, then pallet or reject bin) before the unit stops.
* Hold, Stop and Abort also stop a running robot motion at once (the robot's ``halt``: V+ ``BRAKE``); the
  step it interrupted is reconciled from the part-present sensor, like a step an interlock ended.
* Abort leaves it where it is; Clear reconciles from the part-present sensor: still held, it continues after
  Reset and Start; gone, it is lost with an alarm, or (a placement intended but not confirmed) the operator is
  asked whether the slot is occupied.
"""

from __future__ import annotations

import asyncio
import contextlib
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import structlog

from adapters.errors import DeviceError
from adapters.protocols import Camera, CellIO, Feeder, Light, Pose, Robot
from cell.core import operator_actions
from cell.core.alarm_actions import device_alarm_code
from cell.core.interlocks import InterlockSettings
from cell.core.packml import ACTING_STATES, Command, CommandRefused, PackMLMachine, State, UnitMode
from cell.core.strategy import Decision, FeederStrategy
from cell.core.workflow import (
    STEPS,
    CellMemory,
    Complete,
    Counts,
    Fault,
    Feed,
    Finding,
    Hold,
    InFlight,
    Inspect,
    Intent,
    Look,
    PalletMap,
    Pick,
    Place,
    Question,
    Reject,
    RejectBin,
    Suspend,
    Workflow,
    WorkflowSettings,
)
from cell.image_ring import ImageRing
from cell.interlock_monitor import InterlockOpen, InterlockSupervisor
from cell.trace import TracePort, TraceWriteFailed
from cell.vision_stack import FeederView, InspectionView, Target, VisionStack
from vision.calibration import zyz_to_matrix

log = structlog.get_logger("cell.controller")

__all__ = ["STEPS", "CellController", "CellPoses", "Devices", "RunSettings", "Stats", "load_memory"]

Stats = Counts  # the lot's numbers, kept by the core


@dataclass(frozen=True)
class CellPoses:
    """Taught poses of the cell (robot world frame)."""

    safe: Pose  # clear of the feeder camera's field of view
    inspection: Pose  # the held washer in front of the close-up camera
    pallet_origin: Pose  # slot (row 0, col 0); +x along columns, +y along rows in the pallet frame
    reject_drop: Pose  # above the reject bin


@dataclass
class Devices:
    feeder: Feeder
    robot: Robot
    feeder_camera: Camera
    inspection_camera: Camera
    io: CellIO

    def all(self):
        return (self.feeder, self.robot, self.feeder_camera, self.inspection_camera, self.io)


@dataclass(frozen=True)
class RunSettings:
    lot_id: str
    target_parts: int
    pallet_rows: int
    pallet_cols: int
    pallet_pitch_x_mm: float
    pallet_pitch_y_mm: float
    reject_capacity: int
    speed_pct: int
    approach_dz_mm: float
    pick_dz_mm: float  # gripper height above the feeder plane when gripping
    grip_with_open: bool  # inner-hole grip: opening the fingers holds the part
    max_flips_without_pick: int
    max_failed_picks: int
    max_vision_retries: int
    max_empty_dispenses: int
    gripper_settle_s: float = 0.0  # wait after gripping a part before lifting it (scaled with sim time)
    starved_retry_s: float = 2.0
    camera_timeout_s: float = 2.0
    lookahead: bool = True
    background_feeder_actions: int = 2  # feeder motions the look-ahead may run while the robot is away

    def workflow(self) -> WorkflowSettings:
        return WorkflowSettings(
            lot_id=self.lot_id,
            target_parts=self.target_parts,
            pallet_rows=self.pallet_rows,
            pallet_cols=self.pallet_cols,
            reject_capacity=self.reject_capacity,
            max_flips_without_pick=self.max_flips_without_pick,
            max_failed_picks=self.max_failed_picks,
            max_empty_dispenses=self.max_empty_dispenses,
        )


#: device methods that move something physical (the first one after a restart is announced)
MOTIONS = frozenset({"move_to", "approach", "depart", "gripper", "run"})


#: commands that stop a running motion at once, and the states in which the cell moves the robot
HALTING_COMMANDS = frozenset({Command.HOLD, Command.STOP, Command.ABORT})
MOTION_STATES = frozenset(
    {State.EXECUTE, State.RESETTING, State.SUSPENDING, State.STOPPING, State.CLEARING, State.COMPLETING}
)


class _Timed:
    """Wraps a device so the time spent awaiting its commands is accounted (benchmarks, OEE), and the first
    motion after a restart is announced."""

    def __init__(self, device, stats: Counts, on_motion: Callable[[str, str], None]) -> None:
        self._device = device
        self._stats = stats
        self._on_motion = on_motion
        self.name = getattr(device, "name", type(device).__name__)

    def __getattr__(self, item):
        attr = getattr(self._device, item)
        if not asyncio.iscoroutinefunction(attr):
            return attr

        async def timed(*args, **kwargs):
            if item in MOTIONS:
                self._on_motion(self.name, item)
            t0 = time.perf_counter()
            try:
                return await attr(*args, **kwargs)
            finally:
                self._stats.device_s += time.perf_counter() - t0

        return timed


def load_memory(trace: TracePort, settings: RunSettings) -> tuple[CellMemory, Counts, bool]:
    """The core's memory from the trace's physical state (and the lot's counts when it is resumed). Returns
    the memory, the counts, and whether a restart left something to reconcile (an open intent or a part in the
    gripper)."""
    ps = trace.physical_state()
    if ps.pallet_id is None:
        pallet_id = trace.load_pallet(settings.pallet_rows, settings.pallet_cols)
        pallet = PalletMap(pallet_id, settings.pallet_rows, settings.pallet_cols)
    else:
        pallet = PalletMap(ps.pallet_id, ps.pallet_rows, ps.pallet_cols)
        for slot, (pid, state) in ps.slots.items():
            (pallet.occupied if state == "occupied" else pallet.uncertain)[slot] = pid
    bin_ = RejectBin(ps.reject_bin_count, settings.reject_capacity, ps.reject_bin_uncertain)
    in_flight = None
    it = ps.open_intent
    if ps.gripper_part is not None:
        p = trace.part(ps.gripper_part)
        in_flight = InFlight(
            p.part_id,
            None,
            held=True,
            inspected=p.status == "inspected",
            verdict=p.verdict,
            defects=tuple(
                d.get("kind", str(d)) if isinstance(d, dict) else str(d) for d in (p.defects or ())
            ),
        )
        if it is not None and it.part_id == p.part_id and it.kind in ("place", "reject"):
            in_flight.intent = Intent(it.kind, it.part_id, it.pallet_id, it.slot)
    elif it is not None and it.kind == "pick":
        in_flight = InFlight(it.part_id, None, intent=Intent("pick", it.part_id))
    memory = CellMemory(pallet, bin_, in_flight, trace.max_part_number(settings.lot_id))
    counts = Counts()
    for p in trace.parts(settings.lot_id):
        if p.status == "done":
            counts.parts_done += 1
            counts.good += p.verdict == "good"
            counts.reject += p.verdict == "reject"
        elif p.status == "lost":
            counts.lost += 1
    return memory, counts, in_flight is not None or it is not None


@dataclass(frozen=True)
class FinishedPart:
    """A part that reached the pallet or the reject bin, as the plant is told of it (``part_listeners``)."""

    part_id: str
    verdict: str  # "good" | "reject"
    defects: tuple[str, ...]
    destination: str  # as the core names it ("pallet P slot r,c", "reject bin")
    # None: no close-up of this part in this run (not inspectable, or inspected before a restart)
    tooth_count: int | None
    teeth: tuple[dict, ...]  # the close-up's per-tooth measurements, as traced in teeth_json
    t_done_s: float


class CellController:
    def __init__(
        self,
        devices: Devices,
        vision: VisionStack,
        strategy: FeederStrategy,
        poses: CellPoses,
        settings: RunSettings,
        trace: TracePort,
        *,
        recipe_name: str,
        recipe_digest: str,
        model_version: str | None,
        mode: UnitMode = UnitMode.PRODUCTION,
        on_progress: Callable[[CellController], None] | None = None,
        operator=None,
        resume: bool = False,
        interlocks: InterlockSettings | None = None,
        images: ImageRing | None = None,
        on_step: Callable[[str, int], None] | None = None,
    ) -> None:
        self.settings = settings
        # told (step, part number) before every step's action: a simulated cell's fault plan listens
        self.on_step = on_step
        self.trace: TracePort = trace
        memory, counts, self.restart_pending = load_memory(trace, settings)
        if not resume:
            counts = Counts()
        self.core = Workflow(settings.workflow(), strategy, memory, counts)
        self.machine = PackMLMachine(steps=STEPS, mode=mode, on_enter=None)
        # (command or unit mode, its future, who sent it); (None, None, None) only wakes the runner
        self._commands: asyncio.Queue[tuple[Command | UnitMode | None, asyncio.Future | None, str | None]] = (
            asyncio.Queue()
        )
        # Interlocks: monitored while run() runs; every robot/feeder motion is checked before it is sent.
        self.interlocks = InterlockSupervisor(
            devices.io,
            devices.robot,
            interlocks or InterlockSettings(),
            machine=self.machine,
            raise_alarm=self._interlock_alarm,
            clear_alarm=self._clear_alarm_id,
            wake=lambda: self._commands.put_nowait((None, None, None)),
        )
        timed = Devices(*(_Timed(d, self.core.counts, self._on_motion) for d in devices.all()))
        timed.robot = self.interlocks.guard(timed.robot, "robot")
        timed.feeder = self.interlocks.guard(timed.feeder, "feeder")
        timed.io = self.interlocks.guard(timed.io, "io")
        self.devices = timed
        self.raw_devices = devices
        self.vision = vision
        self.images = images or ImageRing.off()  # reject close-ups, sampled feeder frames
        self.strategy = strategy
        self.poses = poses
        self.recipe_name = recipe_name
        self.recipe_digest = recipe_digest
        self.model_version = model_version
        self.on_progress = on_progress
        # the simulated operator (configs that ask for one): exchanges pallets, empties the bin, refills the
        # hopper, answers questions from the twin's truth (cell.sim.operator)
        self.operator = operator
        self.machine.add_listener(self._on_state_change)
        self._operator_events: list[tuple[str, tuple, str]] = []
        self._view_waiting: FeederView | None = None
        self._lookahead: asyncio.Task | None = None
        self._suspend_reason: str | None = None
        self._lot_started = resume
        self._active_alarm: tuple[str, int] | None = None
        self._trace_failed: tuple[TraceWriteFailed, float] | None = None  # a storage fault not yet traced
        self._announce_motion = self.restart_pending
        self._reconcile_pending = False
        self._halting: asyncio.Task | None = None  # a halt sent for a Hold, Stop or Abort
        self.alarms: list[tuple[str, str]] = []
        self.acknowledged: dict[int, str] = {}  # alarm id -> who acknowledged it
        # the last images and what vision made of them (feeder: image, FeederView; close-up: image,
        # InspectionView, part id), for the operator's screens
        self.last_feeder: tuple[np.ndarray, FeederView] | None = None
        self.last_inspection: tuple[np.ndarray, InspectionView, str] | None = None
        self.finished = asyncio.Event()
        # told of every part that reached the pallet or the bin (the plant's MQTT telemetry listens)
        self.part_listeners: list[Callable[[FinishedPart], None]] = []
        # open warnings of the plant links (MQTT_BEHIND): code -> alarm id
        self.link_alarms: dict[str, int] = {}
        self._state_entered_wall = time.time()
        self._log = log.bind(lot=settings.lot_id)

    # ------------------------------------------------------------------ views
    @property
    def stats(self) -> Counts:
        return self.core.counts

    @property
    def in_flight(self) -> InFlight | None:
        """The washer in the gripper (None while a pick is only intended)."""
        part = self.core.in_flight
        return part if part is not None and part.held else None

    @property
    def pallet(self) -> PalletMap:
        return self.core.memory.pallet

    @property
    def questions(self) -> list[Question]:
        return list(self.core.questions)

    @property
    def lot_started(self) -> bool:
        """Whether Start (or a found washer) opened the lot in the trace."""
        return self._lot_started

    @property
    def state(self) -> State:
        return self.machine.state

    @property
    def suspend_reason(self) -> str | None:
        """Why the unit is suspended: "blocked" (pallet, bin, a question), "starved" (no washers), or None: the
        operator's Suspend, which holds until their Unsuspend."""
        return self._suspend_reason

    @property
    def active_alarm(self) -> str | None:
        return self._active_alarm[0] if self._active_alarm else None

    @property
    def active_alarm_id(self) -> tuple[str, int] | None:
        """(code, trace alarm id) of the runner's own active alarm (interlock alarms: ``interlocks``)."""
        return self._active_alarm

    # ------------------------------------------------------------------ operator interface
    def send(self, cmd: Command | UnitMode, source: str = "console") -> asyncio.Future:
        """Queue an operator command (or a unit-mode change) from ``source`` (console, hmi:USER, opcua:USER,
        modbus:ADDRESS, ...); the future resolves to None when performed or raises CommandRefused."""
        fut: asyncio.Future = asyncio.get_running_loop().create_future()
        self._commands.put_nowait((cmd, fut, source))
        if cmd in HALTING_COMMANDS and self.machine.state in MOTION_STATES:
            self._halt(cmd, source)
        return fut

    def _halt(self, cmd: Command, source: str) -> None:
        """Stop the arm now rather than at the next safe point: a Hold, Stop or Abort must not wait for the
        end of a long motion. A robot without ``halt`` (the in-process simulator, the legacy server) keeps
        the safe-point behaviour."""
        halt = getattr(self.devices.robot, "halt", None)
        # the feeder stops on Stop and Abort (x=15); a Hold lets its motion end, as the arm's step resumes
        feeder_halt = getattr(self.devices.feeder, "halt", None) if cmd != Command.HOLD else None
        if (halt is None and feeder_halt is None) or (self._halting is not None and not self._halting.done()):
            return

        async def run() -> None:
            for device, stop in (("robot", halt), ("feeder", feeder_halt)):
                if stop is None:
                    continue
                try:
                    where = await stop()
                    self._log.warning(
                        "cell.halted", device=device, command=cmd.label, source=source, at=where
                    )
                except DeviceError as exc:  # the command itself still runs at the safe point
                    self._log.error("cell.halt_failed", device=device, command=cmd.label, error=str(exc))

        self._halting = asyncio.get_running_loop().create_task(run())

    def operator_action(self, name: str, *args, source: str = "console") -> None:
        """The operator's action ``name`` with its arguments (:mod:`cell.core.operator_actions`), checked against
        the table now and performed at the next safe point. Raises ValueError when refused (a channel not
        allowed it, wrong arguments; ``slot`` with no open slot question)."""
        action = operator_actions.lookup(name)
        action.check(source, args, self.machine.state)
        if name == "slot":  # the console's short form: the first open question about a slot
            slots = [q for q in self.questions if q.where == "slot"]
            if not slots:
                raise ValueError("no slot question is open")
            name, args = "answer", (slots[0].part_id, args[0])
        self._operator_events.append((name, args, source))

    def pallet_exchanged(self, source: str = "console") -> None:
        """The operator has put an empty pallet in place (acted on at the next safe point)."""
        self.operator_action("pallet", source=source)

    def answer(self, part_id: str, there: bool, source: str = "console") -> None:
        """The operator's answer to a question about ``part_id`` (is it in the slot / the bin?)."""
        self.operator_action("answer", part_id, there, source=source)

    def shutdown(self) -> None:
        self.finished.set()

    # ------------------------------------------------------------------ main loop
    async def run(
        self, *, autostart: bool = True, exit_states: frozenset[State] = frozenset({State.COMPLETE})
    ) -> State:
        """Run until the machine rests in one of ``exit_states`` (and no command is pending) or ``shutdown()``."""
        if autostart:
            for cmd in (Command.RESET, Command.START):
                # nobody awaits these: a refusal (e.g. a fault during Resetting) is logged, not raised
                self.send(cmd).add_done_callback(lambda f: f.cancelled() or f.exception())
        await self._connect()
        try:
            await self.interlocks.start()
            while not self.finished.is_set():
                await self._safe_point()
                st = self.machine.state
                if st in ACTING_STATES:
                    await self._act(st)
                elif st == State.EXECUTE:
                    await self._guard(self._execute())
                elif st == State.SUSPENDED:
                    await self._suspended()
                else:
                    if st in exit_states and self._commands.empty():
                        break
                    await self._wait_command(0.1)  # wake now and then: shutdown() may have been called
        finally:
            await self._cancel_lookahead()
            await self.interlocks.stop()
        return self.machine.state

    async def _connect(self) -> None:
        for dev, how in (
            (self.devices.robot, "connect"),
            (self.devices.io, "connect"),
            (self.devices.feeder_camera, "open"),
            (self.devices.inspection_camera, "open"),
        ):
            await getattr(dev, how)()

    async def _safe_point(self) -> None:
        self.interlocks.react()  # an open interlock holds or aborts the unit before anything else happens
        self._operator_actions()
        # One command per acting state: a command queued behind Reset waits until Resetting has finished.
        while not self._commands.empty() and self.machine.state not in ACTING_STATES:
            cmd, fut, source = self._commands.get_nowait()
            if cmd is None:
                continue  # a wake-up (an interlock changed): the reaction above has been applied
            label = f"mode {cmd.label}" if isinstance(cmd, UnitMode) else cmd.label
            try:
                if isinstance(cmd, UnitMode):
                    self.machine.set_mode(cmd)  # refused unless the unit is at rest
                else:
                    reason = await self.interlocks.refusal(cmd)
                    if reason is not None:
                        raise CommandRefused(self.machine.state, cmd, reason)
                    self.machine.command(cmd)
                self._log.info("cell.command", command=label, source=source, state=self.machine.state.label)
                if not fut.done():
                    fut.set_result(None)
            except CommandRefused as exc:
                self._log.warning("cell.command_refused", command=label, source=source, reason=exc.reason)
                if not fut.done():
                    fut.set_exception(exc)

    async def _wait_command(self, timeout_s: float | None = None) -> None:
        try:
            item = await asyncio.wait_for(self._commands.get(), timeout_s)
        except TimeoutError:
            return
        # put it back at the front: _safe_point performs it
        rest = [item]
        while not self._commands.empty():
            rest.append(self._commands.get_nowait())
        for it in rest:
            self._commands.put_nowait(it)

    async def _guard(self, coro) -> None:
        """Run step work; a device fault becomes an alarm and an Abort."""
        try:
            await coro
        except TraceWriteFailed as exc:
            self._trace_fault(exc)
        except DeviceError as exc:
            await self._cancel_lookahead()
            if exc.code == "E_STOPPED" and self._halting is not None:
                # our own halt for a queued Hold/Stop/Abort: no fault, the command follows at the safe point
                self._log.info("cell.motion_halted", error=str(exc))
                return
            if await self.interlocks.handles(exc):
                return  # an open interlock: its alarm and reaction (hold/abort) replace the device alarm
            self._alarm(device_alarm_code(exc.kind, exc.code), "fault", str(exc))
            if self.machine.accepts("abort"):
                self.machine.event("abort")

    def _on_motion(self, device: str, command: str) -> None:
        if self._announce_motion:
            self._announce_motion = False
            self._log.warning(
                "cell.first_motion", device=device, command=command, note="first motion after restart"
            )

    # ------------------------------------------------------------------ operator actions on physical state
    def _operator_actions(self) -> None:
        events, self._operator_events = self._operator_events, []
        if events:
            try:
                self.trace.flush()  # the trace takes writes: else the events wait, none is half-done
            except TraceWriteFailed as exc:
                self._operator_events = events + self._operator_events
                self._trace_fault(exc)
                return
        for kind, args, source in events:
            try:
                self._operator_action(kind, args, source)
            except ValueError as exc:
                self._log.warning("cell.operator_refused", action=kind, source=source, reason=str(exc))
                print(f"refused: {exc}")
        if events and self.on_progress:
            self.on_progress(self)  # the pallet, bin or an answer changed what the screens show

    def _operator_action(self, kind: str, args: tuple, source: str) -> None:
        """Perform one queued action of the table (its row says what it changes)."""
        perform = {
            "pallet": self._pallet_exchanged,
            "bin": self._bin_emptied,
            "hopper": self._hopper_refilled,
            "ack": self._acknowledged,
            "answer": self._answered,
        }[kind]
        perform(*args, source=source, lot=self.settings.lot_id if self._lot_started else None)

    def _pallet_exchanged(self, *, source: str, lot: str | None) -> None:
        old = self.core.memory.pallet.pallet_id
        self.core.pallet_exchanged(old + 1)  # refuses while slots are unconfirmed
        new = self.trace.load_pallet(self.settings.pallet_rows, self.settings.pallet_cols)
        self.core.memory.pallet.pallet_id = new
        record = operator_actions.BY_NAME["pallet"].record
        self.trace.operator_action(record, {"removed": old, "loaded": new}, source=source, lot_id=lot)
        self._log.info("cell.pallet_exchanged", removed=old, loaded=new, source=source)

    def _bin_emptied(self, *, source: str, lot: str | None) -> None:
        self.core.bin_emptied()
        self.trace.empty_reject_bin(source=source)
        self._log.info("cell.bin_emptied", source=source)

    def _hopper_refilled(self, *, source: str, lot: str | None) -> None:
        self.core.refilled()
        self.trace.operator_action(operator_actions.BY_NAME["hopper"].record, None, source=source, lot_id=lot)

    def _acknowledged(self, alarm_id: int, *, source: str, lot: str | None) -> None:
        self.acknowledged[alarm_id] = source
        record = operator_actions.BY_NAME["ack"].record
        self.trace.operator_action(record, {"alarm_id": alarm_id}, source=source, lot_id=lot)

    def _answered(self, part_id: str, there: bool, *, source: str, lot: str | None) -> None:
        q = next((q for q in self.core.questions if q.part_id == part_id), None)
        if q is None:
            raise ValueError(f"no open question about part {part_id}")
        finding = self.core.answer(q, there)
        self.trace.answer_uncertain(part_id, there, source=source)
        if not there:
            self._alarm("PART_LOST", "fault", finding.message)
        self._log.info("cell.answered", part=part_id, there=there, source=source)
        if self._active_alarm and self._active_alarm[0] in ("PLACE_UNCONFIRMED", "REJECT_UNCONFIRMED"):
            self._clear_alarm()

    # ------------------------------------------------------------------ acting states
    async def _act(self, st: State) -> None:
        work = {
            State.RESETTING: self._resetting,
            State.STARTING: self._starting,
            State.STOPPING: self._stopping,
            State.ABORTING: self._aborting,
            State.CLEARING: self._clearing,
            State.HOLDING: self._holding,
            State.SUSPENDING: self._suspending,
            State.UNHOLDING: self._noop,
            State.UNSUSPENDING: self._noop,
            State.COMPLETING: self._completing,
        }[st]
        before = self.machine.state
        if st == State.ABORTING:
            await work()  # aborting must not fail into itself
        else:
            await self._guard(work())
        if self.machine.state == before:
            self.machine.event("SC")

    async def _noop(self) -> None:
        return None

    async def _resetting(self) -> None:
        d, s = self.devices, self.settings
        await self._light(Light.AMBER)
        await d.robot.state()  # a robot whose state is unknown must report before it moves
        await d.feeder.init()
        await d.robot.set_speed(s.speed_pct)
        await d.robot.move_to(self.poses.safe)
        # never open the fingers on a washer nobody accounted for: where is the washer in flight?
        await self._reconcile()
        if self.in_flight is None:
            await d.robot.gripper(open_=not s.grip_with_open)  # fingers in the "not holding" position

    def _ensure_lot(self) -> None:
        if not self._lot_started:
            self.trace.start_lot(
                self.settings.lot_id,
                recipe_name=self.recipe_name,
                recipe_digest=self.recipe_digest,
                model_version=self.model_version,
                target_parts=self.settings.target_parts,
            )
            self._lot_started = True

    async def _starting(self) -> None:
        self._ensure_lot()
        self.core.decision = self.core.target = None
        await self._light(Light.GREEN)

    async def _holding(self) -> None:
        await self._settle_lookahead()
        await self._light(Light.AMBER)

    async def _suspending(self) -> None:
        await self._settle_lookahead()
        await self._light(Light.AMBER)
        await self.devices.robot.move_to(self.poses.safe)

    async def _stopping(self) -> None:
        await self._settle_lookahead()
        await self._finish_in_flight()
        await self.devices.robot.move_to(self.poses.safe)
        await self._light(Light.OFF)

    async def _finish_in_flight(self) -> None:
        self.core.stopping = True
        try:
            # A held washer is finished, never abandoned: inspect it if needed, then pallet or reject bin.
            if self._reconcile_pending:
                await self._reconcile()
            while self.in_flight is not None:
                action = self.core.next_action()
                if isinstance(action, Inspect | Place | Reject):
                    await self._perform(action)
                else:
                    break
        finally:
            self.core.stopping = False

    async def _aborting(self) -> None:
        await self._cancel_lookahead()
        with contextlib.suppress(DeviceError):
            await self._light(Light.RED, buzzer=True)

    async def _clearing(self) -> None:
        d = self.devices
        await d.feeder.reset()
        st = await d.robot.state()
        if st.estop or not st.power_on:
            raise DeviceError(d.robot.name, "cannot clear: E-stop pressed or power off", code=st.error_code)
        await self._reconcile()
        await self._light(Light.OFF)

    async def _reconcile(self) -> None:
        """Where is the washer in flight? Ask the part-present sensor; trace what the core concludes."""
        inputs = await self.devices.io.read_inputs()
        self._reconcile_pending = False
        if self.core.in_flight is None and inputs.part_present:
            self._ensure_lot()  # a found washer belongs to this lot
        for finding in self.core.reconcile(inputs.part_present):
            self._trace_finding(finding)

    def _trace_finding(self, f: Finding) -> None:
        lot = self.settings.lot_id
        self._log.warning("cell.reconciled", kind=f.kind, part=f.part_id, message=f.message)
        if f.kind == "found":
            with self.trace.transaction():
                self.trace.new_part(
                    lot,
                    part_id=f.part_id,
                    recipe_name=self.recipe_name,
                    recipe_digest=self.recipe_digest,
                    model_version=self.model_version,
                    status="found_in_gripper",
                )
                self.trace.set_gripper(f.part_id)
            self._alarm("PART_FOUND", "warning", f.message)
            self._clear_alarm()
        elif f.kind == "pick_confirmed":
            intent = self.trace.physical_state().open_intent
            fields = dict(intent.detail or {}) if intent is not None else {}
            pick_lot = intent.lot_id if intent is not None else lot
            with self.trace.transaction():
                if not self._part_recorded(f.part_id):
                    self.trace.new_part(pick_lot, part_id=f.part_id, **fields)
                self.trace.settle_intent("picked")
        elif f.kind == "continues":
            if self.trace.physical_state().open_intent is not None:
                self.trace.settle_intent("not_done")
        elif f.kind == "pick_missed":
            self.trace.settle_intent("missed")
        elif f.kind == "ask":
            with self.trace.transaction():
                self.trace.settle_intent("asked")
                self.trace.update_part(f.part_id, status="unconfirmed")
            code = "PLACE_UNCONFIRMED" if f.question.where == "slot" else "REJECT_UNCONFIRMED"
            self._alarm(code, "warning", f.message)  # what to answer, and where, is the alarm's action
            self._answer_from_operator(f.question)
        elif f.kind == "lost":
            self.trace.set_gripper(None)
            self._trace_lost(f.part_id, f.message)

    def _part_recorded(self, part_id: str) -> bool:
        try:
            self.trace.part(part_id)
        except Exception:  # noqa: BLE001 - TraceError: not recorded yet
            return False
        return True

    def _trace_lost(self, part_id: str, message: str) -> None:
        self.trace.update_part(part_id, verdict="lost", status="lost", t_done=time.time())
        self._alarm("PART_LOST", "fault", message)

    def _answer_from_operator(self, q: Question) -> None:
        if self.operator is not None:
            there = self.operator.answer(q)
            if there is not None:
                self.operator_action("answer", q.part_id, there, source="sim-operator")

    async def _completing(self) -> None:
        await self._settle_lookahead()
        await self._finish_in_flight()  # a Complete command may come with a washer in the gripper
        await self.devices.robot.move_to(self.poses.safe)
        self.trace.end_lot(self.settings.lot_id, end_state="complete")
        await self._light(Light.OFF)

    def end_lot(self, end_state: str) -> None:
        """Close the lot with the state the unit ended in (any but Complete, which Completing records)."""
        if self._lot_started and self.machine.state != State.COMPLETE:
            self.trace.end_lot(self.settings.lot_id, end_state=end_state)

    # ------------------------------------------------------------------ suspended (starved / blocked)
    async def _suspended(self) -> None:
        reason = self._suspend_reason
        if reason is None:
            # the operator's own Suspend: nothing here undoes it; only their Unsuspend (or Hold, Stop, Abort)
            await self._wait_command(0.1)
            return
        if reason == "blocked":
            self._blocked_operator()
            self._operator_actions()
            action = self.core.next_action() if self.core.in_flight is not None else None
            if action is None or isinstance(action, Place | Reject):
                self._unsuspend("cleared by the operator")
                return
            if isinstance(action, Suspend) and action.code != self.active_alarm:
                # what blocks the cell has changed (the slot an answer confirmed occupied was the pallet's
                # last): the alarm says what is needed now, or nobody would know what to do
                self._clear_alarm()
                self._suspend_reason = action.reason
                self._alarm(action.code, "warning", action.message)
                return
            await self._wait_command(0.05)
            return
        # starved: try to dispense again now and then; unsuspend as soon as washers show up
        if (
            self.active_alarm == "HOPPER_EMPTY"
            and self.operator is not None
            and self.operator.refill_hopper()
        ):
            self.operator_action("hopper", source="sim-operator")
            self._operator_actions()
        await self._wait_command(self.settings.starved_retry_s * max(self._time_scale(), 0.0))
        if not self._commands.empty() or self.machine.state != State.SUSPENDED:
            return

        async def probe():
            decision = self.core.starved_probe()
            await self._feeder(decision)
            view = await self._see_feeder(fresh=True)
            if view.counts.total > 0:
                self.core.refilled()
                self._unsuspend("washers on the surface again")

        await self._guard(probe())

    def _blocked_operator(self) -> None:
        """The simulated operator, where the config has one, clears what blocks the cell."""
        code = self.active_alarm
        if code == "PALLET_FULL":
            if self.operator is not None and self.operator.exchange_pallet():
                self.operator_action("pallet", source="sim-operator")
        elif code == "REJECT_BIN_FULL" and self.operator is not None and self.operator.empty_bin():
            self.operator_action("bin", source="sim-operator")

    def _time_scale(self) -> float:
        return float(getattr(getattr(self.raw_devices.robot, "clock", None), "time_scale", 1.0))

    def _unsuspend(self, why: str) -> None:
        self._log.info("cell.unsuspend", reason=self._suspend_reason, why=why)
        self._clear_alarm()
        self._suspend_reason = None
        self.machine.event("unsuspend")

    # ------------------------------------------------------------------ Execute
    async def _execute(self) -> None:
        if self._trace_failed is not None:
            self._trace_recovered()
        if self._reconcile_pending:
            await self._reconcile()
            return
        action = self.core.next_action()
        if self.machine.step != self.core.step:
            self.machine.goto_step(self.core.step)
        if self.on_step is not None:
            self.on_step(self.core.step, self.core.counts.parts_done + 1)
        part = self.core.in_flight
        with structlog.contextvars.bound_contextvars(
            lot=self.settings.lot_id,
            state="Execute",
            step=self.core.step,
            part=part.part_id if part else None,
        ):
            if isinstance(action, Suspend | Hold | Fault | Complete):
                await self._machine_action(action)
            else:
                await self._perform(action)

    async def _machine_action(self, action) -> None:
        if isinstance(action, Suspend):
            self._suspend_reason = action.reason
            self._alarm(action.code, "warning", action.message)
            self.machine.event("suspend")
            if action.reason == "blocked" and self.core.questions:
                for q in self.core.questions:
                    self._answer_from_operator(q)
        elif isinstance(action, Hold):
            self._alarm(action.code, "warning", action.message)
            self.machine.event("hold")
        elif isinstance(action, Fault):
            raise DeviceError(action.device, action.message, code=action.code)
        elif isinstance(action, Complete):
            await self._settle_lookahead()
            self.machine.event("complete")

    async def _perform(self, action) -> None:
        try:
            if isinstance(action, Look):
                view = await self._see_feeder(fresh=action.fresh)
                if view is not None:
                    outcome = self.core.seen(view.counts, view.targets)
                    self._log_decision(view)
                    if outcome is not None:
                        await self._machine_action(outcome)
            elif isinstance(action, Feed):
                await self._feeder(action.decision)
            elif isinstance(action, Pick):
                await self._pick(action)
            elif isinstance(action, Inspect):
                await self._inspect(action)
            elif isinstance(action, Place | Reject):
                await self._release(action)
        except DeviceError:
            self.core.failed(action)
            if isinstance(action, Pick | Place | Reject):
                # what the washer did is unknown (an interlock or a fault between two motions): the next step
                # begins by asking the part-present sensor, whatever path (Unhold, Clear) leads back
                self._reconcile_pending = True
            raise

    def _log_decision(self, view: FeederView) -> None:
        counts, decision = self.core.feeder_counts(view.counts), self.core.last_decision
        if decision is None:
            return
        self._log.info(
            "cell.decision",
            action=decision.action.value,
            rule=decision.rule_index,
            rule_text=decision.rule_text,
            **{
                k: getattr(counts, k)
                for k in ("pickable_correct", "correct", "incorrect", "unknown", "total")
            },
        )

    async def _feeder(self, decision: Decision) -> None:
        await self._settle_lookahead()  # the surface is about to change: a look-ahead image would be stale
        await self._run_feeder(decision)

    async def _run_feeder(self, decision: Decision) -> None:
        await self.devices.feeder.run(decision.feeder_action, decision.reps, decision.speed)
        self.core.fed(decision)

    async def _see_feeder(self, fresh: bool = False) -> FeederView | None:
        """The current feeder view: the look-ahead result if one is ready, else a new image (with retries)."""
        if not fresh and self._lookahead is not None:
            task, self._lookahead = self._lookahead, None
            try:
                view = await task
                self.core.counts.lookahead_used += 1
                return view
            except DeviceError as exc:
                if exc.device != self.devices.feeder_camera.name:
                    raise  # a feeder fault during background feeding is a fault of the cell
                self._log.warning("cell.lookahead_failed", error=str(exc))
                self._recovered(exc)
        retries = self.settings.max_vision_retries
        for attempt in range(retries + 1):
            try:
                return await self._grab_and_see()
            except DeviceError as exc:
                if attempt == retries or exc.kind in ("disconnected",):
                    raise
                self._log.warning("cell.feeder_image_retry", attempt=attempt + 1, error=str(exc))
                self._recovered(exc)
        return None

    async def _grab_and_see(self) -> FeederView:
        frame = await self.devices.feeder_camera.grab(self.settings.camera_timeout_s)
        t0 = time.perf_counter()
        view = await asyncio.to_thread(self.vision.see_feeder, frame.image, frame.frame_id)
        self.core.counts.vision_s += time.perf_counter() - t0
        self.last_feeder = (frame.image, view)  # what the operator's camera page shows
        self.images.feeder_frame(frame.image, view)
        return view

    def _start_lookahead(self) -> None:
        if self.settings.lookahead and self._lookahead is None:
            self._lookahead = asyncio.create_task(self._prepare_next())

    async def _prepare_next(self) -> FeederView:
        """Runs while the robot is away from the feeder (inspection, pallet): image the feeder and, when the
        decision table asks for a feeder motion, perform it now instead of when the robot is back."""
        for _ in range(self.settings.background_feeder_actions):
            view = await self._grab_and_see()
            decision = self.core.background_decision(view.counts)
            if decision is None:
                return view
            self._log.info("cell.background_feeder", action=decision.action.value, rule=decision.rule_index)
            await self._run_feeder(decision)
            self.core.counts.background_feeder_actions += 1
        return await self._grab_and_see()

    async def _settle_lookahead(self) -> None:
        """Let a running look-ahead finish (a feeder motion is never cut short); its image is dropped."""
        task, self._lookahead = self._lookahead, None
        if task is not None:
            try:
                await task
            except DeviceError as exc:  # its image is dropped anyway; the failure is not hidden
                self._recovered(exc)

    async def _cancel_lookahead(self) -> None:
        task, self._lookahead = self._lookahead, None
        if task is not None:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError, DeviceError, Exception):
                await task

    # ------------------------------------------------------------------ the motions that move a washer
    async def _pick(self, action: Pick) -> None:
        d, s = self.devices, self.settings
        target: Target = action.target
        t0 = time.time()
        pose = target.robot_pose.offset(dz_mm=s.pick_dz_mm)
        record = self._pick_record(target, pose)
        # write-ahead: the reserved part id and what it would be recorded with, committed before the motion
        await self._intend(s.lot_id, action.part_id, "pick", detail=record)
        await d.robot.approach(pose, s.approach_dz_mm)
        await d.robot.move_to(pose, straight=True)
        await d.robot.gripper(open_=s.grip_with_open)
        if s.gripper_settle_s > 0:  # the fingers settle in the hole before the lift (recipe robot.settle_s)
            await asyncio.sleep(s.gripper_settle_s * max(self._time_scale(), 0.0))
        await d.robot.depart(s.approach_dz_mm)
        inputs = await d.io.read_inputs()
        outcome = self.core.picked(inputs.part_present)
        if not inputs.part_present:
            self.trace.settle_intent("missed")
            self._log.warning(
                "cell.pick_failed", x_px=target.x_px, y_px=target.y_px, failed=self.core.failed_picks
            )
            await d.robot.gripper(open_=not s.grip_with_open)
            if isinstance(outcome, Hold):
                await self._machine_action(outcome)
            return
        attempts, flips, moves = outcome
        with self.trace.transaction():
            self.trace.new_part(
                s.lot_id,
                part_id=action.part_id,
                **record,
                pick_attempts=attempts,
                flips=flips,
                feeder_moves=moves,
            )
            self.trace.settle_intent("picked")
            self.trace.step(action.part_id, "identify", target.t_seen, target.t_seen)
            self.trace.step(action.part_id, "pick", t0, time.time())

    def _pick_record(self, target: Target, pose: Pose) -> dict:
        return dict(
            recipe_name=self.recipe_name,
            recipe_digest=self.recipe_digest,
            model_version=self.model_version,
            feeder_image_ref=target.image_ref,
            pick_px=(target.x_px, target.y_px),
            pick_feeder_mm=target.feeder_mm,
            pick_robot=list(pose.as_tuple()),
            orientation_label=target.orientation,
            orientation_score=target.score,
            status="picked",
        )

    async def _inspect(self, action: Inspect) -> None:
        d = self.devices
        t0 = time.time()
        await d.robot.move_to(self.poses.inspection)
        await self._check_held()
        self._start_lookahead()  # the arm is away from the feeder: image it while we inspect and place
        view: InspectionView | None = None
        last_error = "no washer found in the close-up"
        for attempt in range(self.settings.max_vision_retries + 1):
            frame = await d.inspection_camera.grab(self.settings.camera_timeout_s)
            t_v = time.perf_counter()
            view = await asyncio.to_thread(self.vision.inspect, frame.image)
            self.core.counts.vision_s += time.perf_counter() - t_v
            if view.ok_image:
                break
            last_error = view.error or last_error
            self._log.warning("cell.inspect_retry", attempt=attempt + 1, error=last_error)
        assert view is not None
        self.last_inspection = (frame.image, view, action.part_id)
        if not view.ok_image:
            verdict, defects = "reject", ("not_inspectable",)
            self._alarm("INSPECTION_FAILED", "warning", f"part {action.part_id}: {last_error}")
            self._clear_alarm()
        else:
            verdict, defects = ("good" if view.verdict == "ok" else "reject"), tuple(view.defect_kinds)
        self.core.inspected(verdict, defects)
        with self.trace.transaction():
            self.trace.update_part(
                action.part_id,
                verdict=verdict,
                defects=view.defects_json if view.ok_image else [{"kind": "not_inspectable"}],
                teeth=view.teeth_json,
                tooth_count=view.tooth_count,
                status="inspected",
            )
            self.trace.step(action.part_id, "inspect", t0, time.time())
        self.images.closeup(action.part_id, frame.image, view, verdict)

    async def _release(self, action: Place | Reject) -> None:
        d, s = self.devices, self.settings
        t0 = time.time()
        part = self.core.in_flight
        assert part is not None
        intent = action.intent
        # write-ahead: where the washer is about to go, committed before the motion
        await self._intend(s.lot_id, part.part_id, intent.kind, pallet_id=intent.pallet_id, slot=intent.slot)
        if isinstance(action, Place):
            pose = self._slot_pose(*action.slot)
            await d.robot.approach(pose, s.approach_dz_mm)
            await d.robot.move_to(pose, straight=True)
            await self._check_held()
            await d.robot.gripper(open_=not s.grip_with_open)
            await d.robot.depart(s.approach_dz_mm)
        else:
            await d.robot.move_to(self.poses.reject_drop)
            await self._check_held()
            await d.robot.gripper(open_=not s.grip_with_open)
        inputs = await d.io.read_inputs()
        verdict = part.verdict
        fault = self.core.released(inputs.part_present)
        if isinstance(fault, Fault):
            await self._machine_action(fault)
            return
        fields: dict = {"status": "done", "t_done": time.time(), "verdict": verdict}
        if isinstance(action, Place):
            fields |= {
                "pallet_id": str(action.pallet_id),
                "slot_row": action.slot[0],
                "slot_col": action.slot[1],
            }
        else:
            fields["reject_bin"] = "reject"
        with self.trace.transaction():
            self.trace.settle_intent("placed" if isinstance(action, Place) else "rejected")
            self.trace.update_part(part.part_id, **fields)
            self.trace.step(part.part_id, "palletize", t0, time.time(), detail=part.destination)
        self._log.info(
            "cell.part_done",
            part=part.part_id,
            verdict=verdict,
            defects=list(part.defects),
            destination=part.destination,
        )
        if self.part_listeners:
            last = self.last_inspection
            view = last[1] if last is not None and last[2] == part.part_id else None
            done = FinishedPart(
                part.part_id,
                verdict,
                tuple(part.defects),
                part.destination or "",
                view.tooth_count if view is not None else None,
                tuple(view.teeth_json) if view is not None else (),
                fields["t_done"],
            )
            for listener in self.part_listeners:
                listener(done)
        if self.on_progress:
            self.on_progress(self)

    async def _check_held(self) -> None:
        """Before the washer in hand is imaged or let go of: is it still there? (The core decides.)"""
        inputs = await self.devices.io.read_inputs()
        fault = self.core.held_check(inputs.part_present)
        if fault is not None:
            if self.trace.physical_state().open_intent is not None:
                self.trace.settle_intent("not_done")  # the fingers never opened over the destination
            await self._machine_action(fault)

    def _slot_pose(self, row: int, col: int) -> Pose:
        o = self.poses.pallet_origin
        R = zyz_to_matrix(o.yaw_deg, o.pitch_deg, o.roll_deg)
        dx, dy, dz = R @ np.array(
            [col * self.settings.pallet_pitch_x_mm, row * self.settings.pallet_pitch_y_mm, 0.0]
        )
        return o.offset(dx, dy, dz)

    async def _intend(self, *args, **kwargs) -> int:
        """Write-ahead: the intent is durable (synced) before the motion; the event loop runs on meanwhile."""
        return await self.trace.intend_async(*args, **kwargs)

    # ------------------------------------------------------------------ alarms, lights, trace
    def _trace_fault(self, exc: TraceWriteFailed) -> None:
        """The trace's storage refused a write: no motion without its intent on disk, so the unit holds. The
        alarm is shown now and traced once the trace takes writes again (:meth:`_trace_recovered`)."""
        first = self._trace_failed is None
        self._trace_failed = (exc, self._trace_failed[1] if self._trace_failed else time.time())
        if first:
            self.alarms.append(("TRACE_WRITE_FAILED", str(exc)))
            self._active_alarm = ("TRACE_WRITE_FAILED", 0)  # 0: not in the trace yet
            self._log.warning("cell.alarm", code="TRACE_WRITE_FAILED", category="fault", message=str(exc))
            print(f"alarm TRACE_WRITE_FAILED: {exc}", file=sys.stderr, flush=True)
        if self.machine.accepts("hold"):
            self.machine.event("hold")
        if self.on_progress:
            self.on_progress(self)

    def _trace_recovered(self) -> None:
        """After Unhold: the kept writes are committed (else TraceWriteFailed again, and the unit holds again),
        the alarm is traced, and an intent a fault left open is reconciled before anything moves."""
        exc, t_fault = self._trace_failed
        ps = self.trace.physical_state()  # waits until the kept writes are committed
        lot = self.settings.lot_id if self._lot_started else None
        alarm_id = self.trace.raise_alarm(lot, "TRACE_WRITE_FAILED", "fault", str(exc), t=t_fault)
        self.trace.clear_alarm(alarm_id)
        self._trace_failed = None
        if self._active_alarm is not None and self._active_alarm[0] == "TRACE_WRITE_FAILED":
            self._active_alarm = None
        if ps.open_intent is not None:
            self._reconcile_pending = True
        self._log.info("cell.trace_recovered", open_intent=ps.open_intent is not None)

    def _alarm(self, code: str, category: str, message: str) -> None:
        self.alarms.append((code, message))
        part = self.core.in_flight.part_id if self.core.in_flight and self.core.in_flight.held else None
        lot = self.settings.lot_id if self._lot_started else None  # a fault before Start belongs to no lot
        alarm_id = self.trace.raise_alarm(lot, code=code, category=category, message=message, part_id=part)
        self._active_alarm = (code, alarm_id)
        self._log.warning("cell.alarm", code=code, category=category, message=message)
        if self.on_progress:
            self.on_progress(self)

    def _recovered(self, exc: DeviceError) -> None:
        """A device error the step got past by trying again: traced as a warning alarm (raised and cleared),
        so a device that fails now and then is seen, not hidden by the retry. A motion an open interlock
        refused is not a device error: the interlock raised its own alarm."""
        if isinstance(exc, InterlockOpen):
            return
        self._alarm(device_alarm_code(exc.kind, exc.code), "warning", f"{exc} (recovered by a retry)")
        self._clear_alarm()

    def _interlock_alarm(self, code: str, category: str, message: str, t_wall_s: float) -> int:
        self.alarms.append((code, message))
        part = self.in_flight.part_id if self.in_flight else None
        lot = self.settings.lot_id if self._lot_started else None
        self._log.warning("cell.alarm", code=code, category=category, message=message)
        alarm_id = self.trace.raise_alarm(
            lot, code=code, category=category, message=message, part_id=part, t=t_wall_s
        )
        if self.on_progress:
            self.on_progress(self)
        return alarm_id

    def link_alarm(self, code: str, message: str | None) -> None:
        """A plant link behind (``message`` says how) or caught up (None): a warning alarm, traced and shown,
        that stops nothing. Called in the runner's loop."""
        if message is not None and code not in self.link_alarms:
            self.link_alarms[code] = self._interlock_alarm(code, "warning", message, time.time())
        elif message is None and code in self.link_alarms:
            self.trace.clear_alarm(self.link_alarms.pop(code))
            if self.on_progress:
                self.on_progress(self)

    def _clear_alarm_id(self, alarm_id: int) -> None:
        self.trace.clear_alarm(alarm_id)

    def _clear_alarm(self) -> None:
        if self._active_alarm is not None:
            if self._active_alarm[1]:  # 0: an alarm the trace could not take (TRACE_WRITE_FAILED)
                self.trace.clear_alarm(self._active_alarm[1])
            self._active_alarm = None

    async def _light(self, light: Light, buzzer: bool = False) -> None:
        await self.devices.io.set_light_tower(light, buzzer)

    def _on_state_change(self, old: State, new: State, t: float, duration_s: float) -> None:
        now = time.time()
        step = self.machine.last_step if old == State.EXECUTE else None
        self.trace.state_change(
            self.settings.lot_id if self._lot_started else None,
            old,
            step=step,
            t_enter=self._state_entered_wall,
            duration_s=duration_s,
        )
        self._state_entered_wall = now
        if new not in (State.SUSPENDING, State.SUSPENDED, State.UNSUSPENDING):
            # left by Unsuspend, Hold, Stop or Abort: a later Suspend is the operator's unless Execute says why
            self._suspend_reason = None
        if (
            new in (State.STOPPED, State.IDLE, State.EXECUTE)
            and self._active_alarm
            and old in (State.CLEARING, State.RESETTING, State.UNHOLDING)
            and self._active_alarm[0] not in ("PLACE_UNCONFIRMED", "REJECT_UNCONFIRMED")
        ):
            self._clear_alarm()
        if self.on_progress:
            self.on_progress(self)
