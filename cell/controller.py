"""The cell controller: runs a lot of washers through PackML Execute with the recipe's workflow.

One asyncio task owns the PackML machine (``cell.packml``) and the devices. The workflow steps are Execute's
substates::

    identify -> pick -> inspect -> palletize -> identify ...
        \\-> flip / feed (dispense, feed forward/backward, purge) -> identify

``identify`` grabs a feeder image, runs the vision and asks the recipe's decision table
(``cell.strategy``) what to do. While the robot carries a part to the inspection rig and the pallet, the next
feeder image is taken and analysed in the background (the robot is then clear of the feeder camera), so the
robot rarely waits for vision.

Safe points
-----------
Operator commands are queued and acted on only at the start of a step (or while waiting), never in the middle
of a motion. A washer in the gripper always has a defined next step, kept in ``self.in_flight``:

* Hold / Suspend keep it in the gripper; Unhold / Unsuspend continue where the step sequence left off.
* Stop finishes it (inspect if needed, then pallet or reject bin) before the unit stops.
* Abort leaves it where it is; Clear checks the part-present sensor: a part still held is inspected and
  palletized after Reset and Start, a part no longer held is recorded as lost with an alarm.

Every part that the gripper has taken is traced exactly once (``cell.trace``); the lot counts only parts
that reached the pallet or the reject bin.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import structlog

from adapters.errors import DeviceError
from adapters.protocols import Camera, CellIO, Feeder, Light, Pose, Robot
from cell.core.interlocks import InterlockSettings
from cell.interlock_monitor import InterlockSupervisor
from cell.packml import ACTING_STATES, Command, CommandRefused, PackMLMachine, State, UnitMode
from cell.strategy import Action, Decision, FeederCounts, FeederStrategy
from cell.vision_stack import FeederView, InspectionView, Target, VisionStack
from vision.calibration import zyz_to_matrix

log = structlog.get_logger("cell.controller")

STEPS = ("feed", "flip", "identify", "pick", "inspect", "palletize")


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
    starved_retry_s: float = 2.0
    camera_timeout_s: float = 2.0
    lookahead: bool = True
    background_feeder_actions: int = 2  # feeder motions the look-ahead may run while the robot is away


@dataclass
class PartInFlight:
    part_id: str
    target: Target
    inspected: bool = False
    verdict: str | None = None
    defects: tuple[str, ...] = ()
    destination: str | None = None


@dataclass
class Stats:
    parts_done: int = 0
    good: int = 0
    reject: int = 0
    lost: int = 0
    picks_failed: int = 0
    feeder_actions: dict[str, int] = field(default_factory=dict)
    vision_s: float = 0.0
    device_s: float = 0.0
    lookahead_used: int = 0
    background_feeder_actions: int = 0


class Pallet:
    """Slot bookkeeping of the current pallet and the reject bin (what the controller believes)."""

    def __init__(self, rows: int, cols: int, reject_capacity: int) -> None:
        self.rows, self.cols, self.reject_capacity = rows, cols, reject_capacity
        self.number = 1
        self.used: set[tuple[int, int]] = set()
        self.rejects = 0

    def next_slot(self) -> tuple[int, int] | None:
        for r in range(self.rows):
            for c in range(self.cols):
                if (r, c) not in self.used:
                    return (r, c)
        return None

    def exchange(self) -> None:
        self.number += 1
        self.used.clear()

    def empty_reject_bin(self) -> None:
        self.rejects = 0


class _Timed:
    """Wraps a device so the time spent awaiting its commands is accounted (benchmarks, OEE)."""

    def __init__(self, device, stats: Stats) -> None:
        self._device = device
        self._stats = stats
        self.name = getattr(device, "name", type(device).__name__)

    def __getattr__(self, item):
        attr = getattr(self._device, item)
        if not asyncio.iscoroutinefunction(attr):
            return attr

        async def timed(*args, **kwargs):
            t0 = time.perf_counter()
            try:
                return await attr(*args, **kwargs)
            finally:
                self._stats.device_s += time.perf_counter() - t0

        return timed


class CellController:
    def __init__(
        self,
        devices: Devices,
        vision: VisionStack,
        strategy: FeederStrategy,
        poses: CellPoses,
        settings: RunSettings,
        trace,
        *,
        recipe_name: str,
        recipe_digest: str,
        model_version: str | None,
        mode: UnitMode = UnitMode.PRODUCTION,
        on_progress: Callable[[CellController], None] | None = None,
        pallet_operator: Callable[[], bool] | None = None,
        interlocks: InterlockSettings | None = None,
    ) -> None:
        self.stats = Stats()
        self.machine = PackMLMachine(steps=STEPS, mode=mode, on_enter=None)
        # Interlocks: monitored while run() runs; every robot/feeder motion is checked before it is sent.
        self.interlocks = InterlockSupervisor(
            devices.io,
            devices.robot,
            interlocks or InterlockSettings(),
            machine=self.machine,
            raise_alarm=self._interlock_alarm,
            clear_alarm=self._clear_alarm_id,
            wake=lambda: self._commands.put_nowait((None, None)),
        )
        timed = Devices(*(_Timed(d, self.stats) for d in devices.all()))
        timed.robot = self.interlocks.guard(timed.robot, "robot")
        timed.feeder = self.interlocks.guard(timed.feeder, "feeder")
        self.devices = timed
        self.raw_devices = devices
        self.vision = vision
        self.strategy = strategy
        self.poses = poses
        self.settings = settings
        self.trace = trace
        self.recipe_name = recipe_name
        self.recipe_digest = recipe_digest
        self.model_version = model_version
        self.on_progress = on_progress
        self.pallet_operator = pallet_operator
        self.machine.add_listener(self._on_state_change)
        self.pallet = Pallet(settings.pallet_rows, settings.pallet_cols, settings.reject_capacity)
        self.in_flight: PartInFlight | None = None
        self._commands: asyncio.Queue[tuple[Command, asyncio.Future]] = asyncio.Queue()
        self._decision: Decision | None = None
        self._target: Target | None = None
        self._view: FeederView | None = None
        self._lookahead: asyncio.Task | None = None
        self._suspend_reason: str | None = None
        self._pallet_exchanged = False
        self._flips_since_pick = 0
        self._moves_since_pick = 0
        self._failed_picks = 0
        self._empty_dispenses = 0
        self._last_feeder_action: Action | None = None
        self._part_seq = 0
        self._lot_started = False
        self._active_alarm: tuple[str, int] | None = None
        self.alarms: list[tuple[str, str]] = []
        self.finished = asyncio.Event()
        self._state_entered_wall = time.time()
        self._t_start = time.perf_counter()
        self._log = log.bind(lot=settings.lot_id)

    # ------------------------------------------------------------------ operator interface
    def send(self, cmd: Command) -> asyncio.Future:
        """Queue an operator command; the future resolves to None when performed or raises CommandRefused."""
        fut: asyncio.Future = asyncio.get_running_loop().create_future()
        self._commands.put_nowait((cmd, fut))
        return fut

    def pallet_exchanged(self) -> None:
        """The operator has put an empty pallet in place (clears a blocked suspension)."""
        self._pallet_exchanged = True

    def shutdown(self) -> None:
        self.finished.set()

    @property
    def state(self) -> State:
        return self.machine.state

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
                    await self._guard(self._run_step())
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
        # One command per acting state: a command queued behind Reset waits until Resetting has finished.
        while not self._commands.empty() and self.machine.state not in ACTING_STATES:
            cmd, fut = self._commands.get_nowait()
            if cmd is None:
                continue  # a wake-up (an interlock changed): the reaction above has been applied
            try:
                reason = await self.interlocks.refusal(cmd)
                if reason is not None:
                    raise CommandRefused(self.machine.state, cmd, reason)
                self.machine.command(cmd)
                self._log.info("cell.command", command=cmd.label, state=self.machine.state.label)
                if not fut.done():
                    fut.set_result(None)
            except CommandRefused as exc:
                self._log.warning("cell.command_refused", command=cmd.label, reason=exc.reason)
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
        except DeviceError as exc:
            await self._cancel_lookahead()
            if await self.interlocks.handles(exc):
                return  # an open interlock: its alarm and reaction (hold/abort) replace the device alarm
            code = exc.kind.upper() if exc.kind != "device_error" else (exc.code or "ERROR")
            self._alarm(f"DEVICE_{code}", "fault", str(exc))
            if self.machine.accepts("abort"):
                self.machine.event("abort")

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
        if self.in_flight is None and (await d.io.read_inputs()).part_present:
            self._adopt_found_part()  # never open the fingers on a washer nobody accounted for
        if self.in_flight is None:
            await d.robot.gripper(open_=not s.grip_with_open)  # fingers in the "not holding" position

    async def _starting(self) -> None:
        if not self._lot_started:
            self.trace.start_lot(
                self.settings.lot_id,
                recipe_name=self.recipe_name,
                recipe_digest=self.recipe_digest,
                model_version=self.model_version,
                target_parts=self.settings.target_parts,
            )
            self._lot_started = True
        self._decision = self._target = None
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
        if self.in_flight is not None:
            # A held washer is finished, never abandoned: inspect it if needed, then pallet or reject bin.
            if not self.in_flight.inspected:
                await self._do_inspect()
            await self._do_palletize(allow_suspend=False)
        await self.devices.robot.move_to(self.poses.safe)
        await self._light(Light.OFF)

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
        inputs = await d.io.read_inputs()
        if self.in_flight is not None and not inputs.part_present:
            part = self.in_flight
            self.in_flight = None
            self.stats.lost += 1
            self.trace.update_part(part.part_id, verdict="lost", status="lost", t_done=time.time())
            self._alarm(
                "PART_LOST", "fault", f"part {part.part_id} is no longer in the gripper after the abort"
            )
        elif self.in_flight is None and inputs.part_present:
            self._adopt_found_part()
        await self._light(Light.OFF)

    def _adopt_found_part(self) -> None:
        """A washer in the gripper that no record accounts for (manual intervention, a restart after a crash):
        trace it now; it is inspected like any other part once the lot runs."""
        if not self._lot_started:
            self.trace.start_lot(
                self.settings.lot_id,
                recipe_name=self.recipe_name,
                recipe_digest=self.recipe_digest,
                model_version=self.model_version,
                target_parts=self.settings.target_parts,
            )
            self._lot_started = True
        pid = self._new_part_id()
        self.trace.new_part(
            self.settings.lot_id,
            part_id=pid,
            recipe_name=self.recipe_name,
            recipe_digest=self.recipe_digest,
            model_version=self.model_version,
            status="found_in_gripper",
        )
        self._alarm("PART_FOUND", "warning", f"a washer was in the gripper with no record: traced as {pid}")
        self._clear_alarm()
        self.in_flight = PartInFlight(pid, Target.unknown(), inspected=False)

    async def _completing(self) -> None:
        await self._settle_lookahead()
        await self.devices.robot.move_to(self.poses.safe)
        self.trace.end_lot(self.settings.lot_id, end_state="complete")
        await self._light(Light.OFF)

    # ------------------------------------------------------------------ suspended (starved / blocked)
    async def _suspended(self) -> None:
        reason = self._suspend_reason
        if reason == "blocked":
            if self.pallet_operator is not None and self.pallet_operator():
                self._pallet_exchanged = True
            if self._pallet_exchanged:
                self._pallet_exchanged = False
                self.pallet.exchange()
                self.pallet.empty_reject_bin()
                self._unsuspend("pallet exchanged")
                return
            await self._wait_command(0.05)
            return
        # starved: try to dispense again now and then; unsuspend as soon as washers show up
        await self._wait_command(self.settings.starved_retry_s * max(self._time_scale(), 0.0))
        if not self._commands.empty() or self.machine.state != State.SUSPENDED:
            return

        async def probe():
            decision = self.strategy.decide(FeederCounts(total=0, empty_dispenses=self._empty_dispenses))
            await self._feeder(decision)
            view = await self._see_feeder(fresh=True)
            if view.counts.total > 0:
                self._empty_dispenses = 0
                self._unsuspend("washers on the surface again")

        await self._guard(probe())

    def _time_scale(self) -> float:
        return float(getattr(getattr(self.raw_devices.robot, "clock", None), "time_scale", 1.0))

    def _unsuspend(self, why: str) -> None:
        self._log.info("cell.unsuspend", reason=self._suspend_reason, why=why)
        self._clear_alarm()
        self._suspend_reason = None
        self.machine.event("unsuspend")

    def _suspend(self, reason: str, code: str, message: str) -> None:
        self._suspend_reason = reason
        self._alarm(code, "warning", message)
        self.machine.event("suspend")

    # ------------------------------------------------------------------ Execute steps
    async def _run_step(self) -> None:
        step = self.machine.step
        if self.in_flight is not None and step in ("feed", "flip", "identify", "pick"):
            # resuming with a washer in the gripper: its next step comes first
            self.machine.goto_step("palletize" if self.in_flight.inspected else "inspect")
            return
        handler = {
            "feed": self._step_feed,
            "flip": self._step_feed,
            "identify": self._step_identify,
            "pick": self._step_pick,
            "inspect": self._step_inspect,
            "palletize": self._step_palletize,
        }[step]
        with structlog.contextvars.bound_contextvars(
            lot=self.settings.lot_id,
            state="Execute",
            step=step,
            part=self.in_flight.part_id if self.in_flight else None,
        ):
            await handler()

    def _goto(self, step: str) -> None:
        if self.machine.state == State.EXECUTE:
            self.machine.goto_step(step)

    async def _step_feed(self) -> None:
        decision = self._decision
        if decision is None or decision.action is Action.PICK:
            self._goto("identify")  # nothing decided yet (start of Execute): look first
            return
        await self._feeder(decision)
        self._decision = None
        self._goto("identify")

    async def _feeder(self, decision: Decision) -> None:
        await self._settle_lookahead()  # the surface is about to change: a look-ahead image would be stale
        await self._run_feeder(decision)

    async def _run_feeder(self, decision: Decision) -> None:
        action = decision.feeder_action
        await self.devices.feeder.run(action, decision.reps, decision.speed)
        self.stats.feeder_actions[action.value] = self.stats.feeder_actions.get(action.value, 0) + 1
        self._moves_since_pick += 1
        if decision.action in (Action.FLIP, Action.FLIP_FORWARD, Action.FLIP_BACKWARD):
            self._flips_since_pick += 1
        self._last_feeder_action = decision.action

    async def _step_identify(self) -> None:
        view = await self._see_feeder()
        if view is None:
            return
        if self._last_feeder_action is Action.DISPENSE and view.counts.total == 0:
            self._empty_dispenses += 1
        elif view.counts.total > 0:
            self._empty_dispenses = 0
        self._last_feeder_action = None
        counts = self._counts(view)
        s = self.settings
        if self._empty_dispenses >= s.max_empty_dispenses:
            self._suspend(
                "starved",
                "HOPPER_EMPTY",
                f"no washers after {self._empty_dispenses} dispenses: refill the hopper",
            )
            return
        decision = self.strategy.decide(counts)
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
        if decision.action is not Action.PICK and self._flips_since_pick >= s.max_flips_without_pick:
            self._hold_alarm(
                "FLIP_BUDGET", f"{self._flips_since_pick} feeder motions without a pickable washer"
            )
            return
        self._decision = decision
        if decision.action is Action.PICK:
            self._target = view.targets[0]
            self._goto("pick")
        elif decision.action in (Action.FLIP, Action.FLIP_FORWARD, Action.FLIP_BACKWARD):
            self._goto("flip")
        else:
            self._goto("feed")

    def _counts(self, view: FeederView) -> FeederCounts:
        return dataclasses.replace(
            view.counts, flips_since_pick=self._flips_since_pick, empty_dispenses=self._empty_dispenses
        )

    async def _see_feeder(self, fresh: bool = False) -> FeederView | None:
        """The current feeder view: the look-ahead result if one is ready, else a new image (with retries)."""
        if not fresh and self._lookahead is not None:
            task, self._lookahead = self._lookahead, None
            try:
                view = await task
                self.stats.lookahead_used += 1
                return view
            except DeviceError as exc:
                if exc.device != self.devices.feeder_camera.name:
                    raise  # a feeder fault during background feeding is a fault of the cell
                self._log.warning("cell.lookahead_failed", error=str(exc))
        retries = self.settings.max_vision_retries
        for attempt in range(retries + 1):
            try:
                return await self._grab_and_see()
            except DeviceError as exc:
                if attempt == retries or exc.kind in ("disconnected",):
                    raise
                self._log.warning("cell.feeder_image_retry", attempt=attempt + 1, error=str(exc))
        return None

    async def _grab_and_see(self) -> FeederView:
        frame = await self.devices.feeder_camera.grab(self.settings.camera_timeout_s)
        t0 = time.perf_counter()
        view = await asyncio.to_thread(self.vision.see_feeder, frame.image, frame.frame_id)
        self.stats.vision_s += time.perf_counter() - t0
        return view

    def _start_lookahead(self) -> None:
        if self.settings.lookahead and self._lookahead is None:
            self._lookahead = asyncio.create_task(self._prepare_next())

    async def _prepare_next(self) -> FeederView:
        """Runs while the robot is away from the feeder (inspection, pallet): image the feeder and, when the
        decision table asks for a feeder motion, perform it now instead of when the robot is back."""
        for _ in range(self.settings.background_feeder_actions):
            view = await self._grab_and_see()
            if view.counts.total == 0 and self._last_feeder_action is Action.DISPENSE:
                return view  # an empty dispense: the main path counts it (starvation)
            decision = self.strategy.decide(self._counts(view))
            if (
                decision.action is Action.PICK
                or self._flips_since_pick + 1 >= self.settings.max_flips_without_pick
            ):
                return view
            self._log.info("cell.background_feeder", action=decision.action.value, rule=decision.rule_index)
            await self._run_feeder(decision)
            self.stats.background_feeder_actions += 1
        return await self._grab_and_see()

    async def _settle_lookahead(self) -> None:
        """Let a running look-ahead finish (a feeder motion is never cut short); its image is dropped."""
        task, self._lookahead = self._lookahead, None
        if task is not None:
            with contextlib.suppress(DeviceError):
                await task

    async def _cancel_lookahead(self) -> None:
        task, self._lookahead = self._lookahead, None
        if task is not None:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError, DeviceError, Exception):
                await task

    def _new_part_id(self) -> str:
        self._part_seq += 1
        return f"{self.settings.lot_id}-{self._part_seq:05d}"

    async def _step_pick(self) -> None:
        target = self._target
        if target is None:
            self._goto("identify")  # resumed after a hold: look again before picking
            return
        d, s = self.devices, self.settings
        t0 = time.time()
        pose = target.robot_pose.offset(dz_mm=s.pick_dz_mm)
        await d.robot.approach(pose, s.approach_dz_mm)
        await d.robot.move_to(pose, straight=True)
        await d.robot.gripper(open_=s.grip_with_open)
        await d.robot.depart(s.approach_dz_mm)
        inputs = await d.io.read_inputs()
        self._target = None
        self._decision = None
        if not inputs.part_present:
            self.stats.picks_failed += 1
            self._failed_picks += 1
            await d.robot.gripper(open_=not s.grip_with_open)
            self._log.warning(
                "cell.pick_failed", x_px=target.x_px, y_px=target.y_px, failed=self._failed_picks
            )
            if self._failed_picks >= s.max_failed_picks:
                self._hold_alarm(
                    "PICK_BUDGET", f"{self._failed_picks} picks in a row found no part in the gripper"
                )
                return
            self._goto("identify")
            return
        attempts, flips, moves = self._failed_picks + 1, self._flips_since_pick, self._moves_since_pick
        self._failed_picks = self._flips_since_pick = self._moves_since_pick = 0
        pid = self._new_part_id()
        with self.trace.transaction():
            self._trace_pick(pid, target, pose, t0, attempts, flips, moves)
        self.in_flight = PartInFlight(pid, target)
        self._goto("inspect")

    def _trace_pick(
        self, pid: str, target: Target, pose: Pose, t0: float, attempts: int, flips: int, moves: int
    ) -> None:
        s = self.settings
        self.trace.new_part(
            s.lot_id,
            part_id=pid,
            recipe_name=self.recipe_name,
            recipe_digest=self.recipe_digest,
            model_version=self.model_version,
            feeder_image_ref=target.image_ref,
            pick_px=(target.x_px, target.y_px),
            pick_feeder_mm=target.feeder_mm,
            pick_robot=list(pose.as_tuple()),
            orientation_label=target.orientation,
            orientation_score=target.score,
            pick_attempts=attempts,
            flips=flips,
            feeder_moves=moves,
            status="picked",
        )
        self.trace.step(pid, "identify", target.t_seen, target.t_seen)
        self.trace.step(pid, "pick", t0, time.time())

    async def _step_inspect(self) -> None:
        await self._do_inspect()
        self._goto("palletize")

    async def _do_inspect(self) -> None:
        part = self.in_flight
        assert part is not None
        d = self.devices
        t0 = time.time()
        await d.robot.move_to(self.poses.inspection)
        self._start_lookahead()  # the arm is away from the feeder: image it while we inspect and place
        view: InspectionView | None = None
        last_error = "no washer found in the close-up"
        for attempt in range(self.settings.max_vision_retries + 1):
            frame = await d.inspection_camera.grab(self.settings.camera_timeout_s)
            t_v = time.perf_counter()
            view = await asyncio.to_thread(self.vision.inspect, frame.image)
            self.stats.vision_s += time.perf_counter() - t_v
            if view.ok_image:
                break
            last_error = view.error or last_error
            self._log.warning("cell.inspect_retry", attempt=attempt + 1, error=last_error)
        assert view is not None
        if not view.ok_image:
            part.verdict, part.defects = "reject", ("not_inspectable",)
            self._alarm("INSPECTION_FAILED", "warning", f"part {part.part_id}: {last_error}")
            self._clear_alarm()
        else:
            part.verdict = "good" if view.verdict == "ok" else "reject"
            part.defects = tuple(view.defect_kinds)
        part.inspected = True
        with self.trace.transaction():
            self.trace.update_part(
                part.part_id,
                verdict=part.verdict,
                defects=view.defects_json,
                teeth=view.teeth_json,
                tooth_count=view.tooth_count,
                status="inspected",
            )
            self.trace.step(part.part_id, "inspect", t0, time.time())

    async def _step_palletize(self) -> None:
        done = await self._do_palletize(allow_suspend=True)
        if not done:
            return
        if self.stats.parts_done >= self.settings.target_parts:
            await self._settle_lookahead()
            self.machine.event("complete")
        else:
            self._goto("identify")

    async def _do_palletize(self, *, allow_suspend: bool) -> bool:
        part = self.in_flight
        assert part is not None
        d, s = self.devices, self.settings
        t0 = time.time()
        if part.verdict == "good":
            slot = self.pallet.next_slot()
            if slot is None:
                if allow_suspend:
                    self._suspend(
                        "blocked", "PALLET_FULL", f"pallet {self.pallet.number} is full: exchange it"
                    )
                    return False
                part.verdict, part.defects = "reject", (*part.defects, "pallet_full_at_stop")
            else:
                pose = self._slot_pose(*slot)
                await d.robot.approach(pose, s.approach_dz_mm)
                await d.robot.move_to(pose, straight=True)
                await d.robot.gripper(open_=not s.grip_with_open)
                await d.robot.depart(s.approach_dz_mm)
                self.pallet.used.add(slot)
                part.destination = f"pallet {self.pallet.number} slot {slot[0]},{slot[1]}"
                self.trace.update_part(
                    part.part_id, pallet_id=str(self.pallet.number), slot_row=slot[0], slot_col=slot[1]
                )
        if part.verdict != "good":
            if self.pallet.rejects >= self.pallet.reject_capacity and allow_suspend:
                self._suspend("blocked", "REJECT_BIN_FULL", "reject bin is full: empty it")
                return False
            await d.robot.move_to(self.poses.reject_drop)
            await d.robot.gripper(open_=not s.grip_with_open)
            self.pallet.rejects += 1
            part.destination = "reject bin"
            self.trace.update_part(part.part_id, reject_bin="reject")
        inputs = await d.io.read_inputs()
        if inputs.part_present:
            raise DeviceError(
                d.io.name, f"part {part.part_id} still in the gripper after release", code="PART_STUCK"
            )
        with self.trace.transaction():
            self.trace.update_part(part.part_id, status="done", t_done=time.time())
            self.trace.step(part.part_id, "palletize", t0, time.time(), detail=part.destination)
        self.in_flight = None
        self.stats.parts_done += 1
        if part.verdict == "good":
            self.stats.good += 1
        else:
            self.stats.reject += 1
        self._log.info(
            "cell.part_done",
            part=part.part_id,
            verdict=part.verdict,
            defects=list(part.defects),
            destination=part.destination,
        )
        if self.on_progress:
            self.on_progress(self)
        return True

    def _slot_pose(self, row: int, col: int) -> Pose:
        o = self.poses.pallet_origin
        R = zyz_to_matrix(o.yaw_deg, o.pitch_deg, o.roll_deg)
        dx, dy, dz = R @ np.array(
            [col * self.settings.pallet_pitch_x_mm, row * self.settings.pallet_pitch_y_mm, 0.0]
        )
        return o.offset(dx, dy, dz)

    # ------------------------------------------------------------------ alarms, lights, trace
    def _alarm(self, code: str, category: str, message: str) -> None:
        self.alarms.append((code, message))
        part = self.in_flight.part_id if self.in_flight else None
        lot = self.settings.lot_id if self._lot_started else None  # a fault before Start belongs to no lot
        alarm_id = self.trace.raise_alarm(lot, code=code, category=category, message=message, part_id=part)
        self._active_alarm = (code, alarm_id)
        self._log.warning("cell.alarm", code=code, category=category, message=message)

    def _interlock_alarm(self, code: str, category: str, message: str, t_wall_s: float) -> int:
        self.alarms.append((code, message))
        part = self.in_flight.part_id if self.in_flight else None
        lot = self.settings.lot_id if self._lot_started else None
        self._log.warning("cell.alarm", code=code, category=category, message=message)
        return self.trace.raise_alarm(
            lot, code=code, category=category, message=message, part_id=part, t=t_wall_s
        )

    def _clear_alarm_id(self, alarm_id: int) -> None:
        self.trace.clear_alarm(alarm_id)

    def _clear_alarm(self) -> None:
        if self._active_alarm is not None:
            self.trace.clear_alarm(self._active_alarm[1])
            self._active_alarm = None

    def _hold_alarm(self, code: str, message: str) -> None:
        self._alarm(code, "warning", message)
        self._flips_since_pick = 0
        self._failed_picks = 0
        self.machine.event("hold")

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
        if (
            new in (State.STOPPED, State.IDLE, State.EXECUTE)
            and self._active_alarm
            and old in (State.CLEARING, State.RESETTING, State.UNHOLDING)
        ):
            self._clear_alarm()
        if self.on_progress:
            self.on_progress(self)
