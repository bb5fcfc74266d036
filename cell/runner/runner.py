"""The runner: performs what the workflow core (``cell.core.workflow``) decides, through the device protocols.

One asyncio task owns the PackML machine (``cell.core.packml``), the devices and the core. In Execute it asks the
core for the next action, performs it and feeds the result back; the core's step is mirrored in Execute's
substate. While the robot carries a part to the inspection rig and the pallet, the next feeder image is taken
and analysed in the background (the robot is then clear of the feeder camera), so the robot rarely waits for
vision.

This module is the loop (safe points, Execute, Suspended) and the face callers hold; its parts, one job each:
the command queue (``commands``), the operator's actions (``operator``), the feeder view and look-ahead
(``lookahead``), the alarm book (``alarms``), the washer motions (``motions``) and the acting states' work
(``acting``).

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
import time
from collections.abc import Awaitable, Callable

import numpy as np
import structlog

from adapters.errors import DeviceError
from cell.core.alarm_actions import device_alarm_code
from cell.core.interlocks import InterlockSettings
from cell.core.packml import ACTING_STATES, Command, CommandRefused, PackMLMachine, State, UnitMode
from cell.core.strategy import FeederStrategy
from cell.core.workflow import (
    STEPS,
    CellMemory,
    Complete,
    Counts,
    Fault,
    Feed,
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
)
from cell.image_ring import ImageRing
from cell.interlock_monitor import InterlockSupervisor
from cell.runner.acting import ActingStates
from cell.runner.alarms import AlarmBook
from cell.runner.commands import CommandQueue
from cell.runner.devices import Devices
from cell.runner.devices import timed as timed_devices
from cell.runner.lookahead import LookAhead
from cell.runner.motions import FinishedPart, WasherMotions
from cell.runner.operator import OperatorDesk, SimulatedOperator
from cell.runner.settings import CellPoses, RunSettings
from cell.trace import TracePort, TraceWriteFailed
from cell.vision_stack import FeederView, InspectionView, VisionStack

log = structlog.get_logger("cell.controller")


Stats = Counts  # the lot's numbers, kept by the core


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
        operator: SimulatedOperator | None = None,
        resume: bool = False,
        interlocks: InterlockSettings | None = None,
        images: ImageRing | None = None,
        on_step: Callable[[str, int], None] | None = None,
    ) -> None:
        self.settings = settings
        # awaited in the runner's task while the unit rests in Idle with no command queued: a served cell loads
        # its next order there (begin_lot) and sends Start; None for the one-lot run
        self.at_idle: Callable[[CellController], Awaitable[None]] | None = None
        # told (step, part number) before every step's action: a simulated cell's fault plan listens
        self.on_step = on_step
        self.trace: TracePort = trace
        memory, counts, self.restart_pending = load_memory(trace, settings)
        if not resume:
            counts = Counts()
        self.core = Workflow(settings.workflow(), strategy, memory, counts)
        self.machine = PackMLMachine(steps=STEPS, mode=mode, on_enter=None)
        self._log = log.bind(lot=settings.lot_id)
        # the parts the runner composes; each is given the runner and uses of it what its Protocol lists
        self.commands = CommandQueue(self, self._log)
        self.alarm_book = AlarmBook(self, self._log)
        self.actions = OperatorDesk(self, self._log)
        self.look = LookAhead(self, self._log)
        self.motions = WasherMotions(self, self._log)
        self.acting = ActingStates(self, self._log)
        # the alarm book's lists, under the names the screens and the CLI read
        self.alarms, self.acknowledged = self.alarm_book.alarms, self.alarm_book.acknowledged
        self.link_alarms = self.alarm_book.link_alarms
        # Interlocks: monitored while run() runs; every robot/feeder motion is checked before it is sent.
        self.interlocks = InterlockSupervisor(
            devices.io,
            devices.robot,
            interlocks or InterlockSettings(),
            machine=self.machine,
            raise_alarm=self.alarm_book.interlock_alarm,
            clear_alarm=self.alarm_book.clear_id,
            wake=self.commands.wake,
        )
        timed = timed_devices(devices, lambda: self.core.counts, self._on_motion)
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
        self._view_waiting: FeederView | None = None
        self._suspend_reason: str | None = None
        self._lot_started = resume
        self.lot_complete = False  # Completing closed the lot (a served cell rests in Idle after it)
        self.speed_pending = False  # a new speed_pct (MachSpeed) waits for the next step
        self._announce_motion = self.restart_pending
        self.reconcile_pending = False
        # the last images and what vision made of them (feeder: image, FeederView; close-up: image,
        # InspectionView, part id), for the operator's screens
        self.last_feeder: tuple[np.ndarray, FeederView] | None = None
        self.last_inspection: tuple[np.ndarray, InspectionView, str] | None = None
        self.finished = asyncio.Event()
        # told of every part that reached the pallet or the bin (the plant's MQTT telemetry listens)
        self.part_listeners: list[Callable[[FinishedPart], None]] = []
        self._state_entered_wall = time.time()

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
        return self.alarm_book.active_alarm

    @property
    def active_alarm_id(self) -> tuple[str, int] | None:
        """(code, trace alarm id) of the runner's own active alarm (interlock alarms: ``interlocks``)."""
        return self.alarm_book.active_alarm_id

    # ------------------------------------------------------------------ operator interface
    def send(self, cmd: Command | UnitMode, source: str = "console") -> asyncio.Future:
        """Queue an operator command (:meth:`CommandQueue.send`)."""
        return self.commands.send(cmd, source)

    def shutdown(self) -> None:
        self.finished.set()

    def link_alarm(self, code: str, message: str | None) -> None:
        """A plant link behind or caught up (:meth:`AlarmBook.link_alarm`). Called in the runner's loop."""
        self.alarm_book.link_alarm(code, message)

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
                await self.commands.safe_point()
                st = self.machine.state
                if st in ACTING_STATES:
                    await self.acting.act(st)
                elif st == State.EXECUTE:
                    await self.guard(self._execute())
                elif st == State.SUSPENDED:
                    await self._suspended()
                else:
                    if st in exit_states and self.commands.empty():
                        break
                    if st == State.IDLE and self.at_idle is not None and self.commands.empty():
                        await self.at_idle(self)
                    await self.commands.wait(0.1)  # wake now and then: shutdown() may have been called
        finally:
            await self.look.cancel()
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

    async def guard(self, coro) -> None:
        """Run step work; a device fault becomes an alarm and an Abort."""
        try:
            await coro
        except TraceWriteFailed as exc:
            self.alarm_book.trace_fault(exc)
        except DeviceError as exc:
            await self.look.cancel()
            if exc.code == "E_STOPPED" and self.commands.halting is not None:
                # our own halt for a queued Hold/Stop/Abort: no fault, the command follows at the safe point
                self._log.info("cell.motion_halted", error=str(exc))
                return
            if await self.interlocks.handles(exc):
                return  # an open interlock: its alarm and reaction (hold/abort) replace the device alarm
            self.alarm_book.alarm(device_alarm_code(exc.kind, exc.code), "fault", str(exc))
            if self.machine.accepts("abort"):
                self.machine.event("abort")

    def _on_motion(self, device: str, command: str) -> None:
        if self._announce_motion:
            self._announce_motion = False
            self._log.warning(
                "cell.first_motion", device=device, command=command, note="first motion after restart"
            )

    # ------------------------------------------------------------------ operator actions on physical state
    # ------------------------------------------------------------------ acting states
    def ensure_lot(self) -> None:
        if not self._lot_started:
            self.trace.start_lot(
                self.settings.lot_id,
                recipe_name=self.recipe_name,
                recipe_digest=self.recipe_digest,
                model_version=self.model_version,
                target_parts=self.settings.target_parts,
            )
            self._lot_started = True

    def begin_lot(
        self,
        settings: RunSettings,
        *,
        vision: VisionStack,
        strategy: FeederStrategy,
        recipe_name: str,
        recipe_digest: str,
        model_version: str | None,
        resume: bool = False,
    ) -> None:
        """Load the next lot while the unit rests (the ``at_idle`` hook, in the runner's task: no step is in
        progress): its settings and recipe, and the core's memory anew from the trace's physical state (the
        pallet, the bin and the gripper carry over from the lot before). Start then opens it."""
        if self.machine.state not in (State.IDLE, State.STOPPED):
            raise CommandRefused(self.machine.state, Command.START, "a lot is loaded only at rest (Idle)")
        memory, counts, _ = load_memory(self.trace, settings)
        self.settings = settings
        self.core = Workflow(settings.workflow(), strategy, memory, counts if resume else Counts())
        self.vision, self.strategy = vision, strategy
        self.recipe_name, self.recipe_digest, self.model_version = recipe_name, recipe_digest, model_version
        self._lot_started, self.lot_complete = resume, False
        self.images.lot_id = settings.lot_id
        self._log.info("cell.lot_loaded", next_lot=settings.lot_id, recipe=recipe_name, resume=resume)
        if self.on_progress:
            self.on_progress(self)

    def set_speed(self, speed_pct: int, source: str = "console") -> None:
        """The robot's speed from the line (MachSpeed, within the recipe's limits): applied at the next safe
        point, before the next step's motion. Not an operator action: the line's, from a served cell."""
        self.actions.queue_speed(int(speed_pct), source)

    def end_lot(self, end_state: str) -> None:
        """Close the lot with the state the unit ended in (any but Complete, which Completing records)."""
        self.alarm_book.retry_trace_fault(now=True)  # the lot's alarms are complete before it closes
        if self._lot_started and self.machine.state != State.COMPLETE and not self.lot_complete:
            self.trace.end_lot(self.settings.lot_id, end_state=end_state)

    # ------------------------------------------------------------------ suspended (starved / blocked)
    async def _suspended(self) -> None:
        reason = self._suspend_reason
        if reason is None:
            # the operator's own Suspend: nothing here undoes it; only their Unsuspend (or Hold, Stop, Abort)
            await self.commands.wait(0.1)
            return
        if reason == "blocked":
            self.actions.clear_blocked()
            self.actions.perform_queued()
            action = self.core.next_action() if self.core.in_flight is not None else None
            if action is None or isinstance(action, Place | Reject):
                self._unsuspend("cleared by the operator")
                return
            if isinstance(action, Suspend) and action.code != self.active_alarm:
                # what blocks the cell has changed (the slot an answer confirmed occupied was the pallet's
                # last): the alarm says what is needed now, or nobody would know what to do
                self.alarm_book.clear()
                self._suspend_reason = action.reason
                self.alarm_book.alarm(action.code, "warning", action.message)
                return
            await self.commands.wait(0.05)
            return
        # starved: try to dispense again now and then; unsuspend as soon as washers show up
        if (
            self.active_alarm == "HOPPER_EMPTY"
            and self.operator is not None
            and self.operator.refill_hopper()
        ):
            self.actions.action("hopper", source="sim-operator")
            self.actions.perform_queued()
        await self.commands.wait(self.settings.starved_retry_s * max(self.time_scale(), 0.0))
        if not self.commands.empty() or self.machine.state != State.SUSPENDED:
            return

        async def probe():
            decision = self.core.starved_probe()
            await self.look.feed(decision)
            view = await self.look.see(fresh=True)
            if view.counts.total > 0:
                self.core.refilled()
                self._unsuspend("washers on the surface again")

        await self.guard(probe())

    def time_scale(self) -> float:
        """The devices' time factor: the in-process simulators' clock, else :attr:`RunSettings.device_time_scale`."""
        clock = getattr(self.raw_devices.robot, "clock", None)
        return float(clock.time_scale) if clock is not None else self.settings.device_time_scale

    def _unsuspend(self, why: str) -> None:
        self._log.info("cell.unsuspend", reason=self._suspend_reason, why=why)
        self.alarm_book.clear()
        self._suspend_reason = None
        self.machine.event("unsuspend")

    # ------------------------------------------------------------------ Execute
    async def _execute(self) -> None:
        if self.speed_pending:  # a safe point: no motion is under way
            self.speed_pending = False
            await self.devices.robot.set_speed(self.settings.speed_pct)
        if self.alarm_book.trace_failed is not None:
            self.alarm_book.trace_recovered()
        if self.reconcile_pending:
            await self.acting.reconcile()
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
                await self.machine_action(action)
            else:
                await self.perform(action)

    async def machine_action(self, action) -> None:
        if isinstance(action, Suspend):
            self._suspend_reason = action.reason
            self.alarm_book.alarm(action.code, "warning", action.message)
            self.machine.event("suspend")
            if action.reason == "blocked" and self.core.questions:
                for q in self.core.questions:
                    self.actions.ask(q)
        elif isinstance(action, Hold):
            self.alarm_book.alarm(action.code, "warning", action.message)
            self.machine.event("hold")
        elif isinstance(action, Fault):
            raise DeviceError(action.device, action.message, code=action.code)
        elif isinstance(action, Complete):
            await self.look.settle()
            self.machine.event("complete")

    async def perform(self, action) -> None:
        try:
            if isinstance(action, Look):
                view = await self.look.see(fresh=action.fresh)
                if view is not None:
                    outcome = self.core.seen(view.counts, view.targets)
                    self.look.log_decision(view)
                    if outcome is not None:
                        await self.machine_action(outcome)
            elif isinstance(action, Feed):
                await self.look.feed(action.decision)
            elif isinstance(action, Pick):
                await self.motions.pick(action)
            elif isinstance(action, Inspect):
                await self.motions.inspect(action)
            elif isinstance(action, Place | Reject):
                await self.motions.release(action)
        except DeviceError:
            self.core.failed(action)
            if isinstance(action, Pick | Place | Reject):
                # what the washer did is unknown (an interlock or a fault between two motions): the next step
                # begins by asking the part-present sensor, whatever path (Unhold, Clear) leads back
                self.reconcile_pending = True
            raise

    # ------------------------------------------------------------------ the motions that move a washer
    # ------------------------------------------------------------------ alarms, lights, trace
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
            and self.alarm_book.active_alarm_id
            and old in (State.CLEARING, State.RESETTING, State.UNHOLDING)
            and self.alarm_book.active_alarm_id[0] not in ("PLACE_UNCONFIRMED", "REJECT_UNCONFIRMED")
        ):
            self.alarm_book.clear()
        if self.on_progress:
            self.on_progress(self)
