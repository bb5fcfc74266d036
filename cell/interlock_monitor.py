"""Interlocks at run time: a polling monitor, a motion guard over the devices, and the runner's supervisor.

The decisions are ``cell.core.interlocks`` (pure); this module does the reading and the waiting.

* :class:`InterlockMonitor` polls ``CellIO.read_inputs()`` and ``Robot.state()`` every poll period (one task
  per read: a robot query that waits behind a long motion never delays the door), keeps the latest
  :class:`~cell.core.interlocks.Snapshot` and calls ``on_trip(trip)`` when an interlock opens and
  ``on_close(trip)`` when it closes (edges).
* :class:`MotionGuard` guards a device (``robot_guard``, ``feeder_guard``; ``cell.device_calls``): every
  motion method (``MOTION_METHODS``) first checks the snapshot, re-reads a source older than
  ``MOTION_READ_MAX_AGE_S`` (the I/O inputs: a few ms, i.e. every motion), and raises ``InterlockOpen``
  instead of sending. A robot motion in progress when an interlock opens is stopped
  (the robot's ``halt()``, where it has one); the motion then fails with ``STOPPED_CODE`` and the
  interlock's reaction applies.
  :class:`InputTap` taps the I/O device (``input_tap``): the runner's own input reads (part present) update the snapshot too.
* :class:`InterlockSupervisor` is what a runner holds: the monitor and guard for its devices, the alarms raised
  at once on a trip, and the PackML reaction applied when the runner calls :meth:`~InterlockSupervisor.react`
  at a safe point.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections.abc import Awaitable, Callable, Sequence
from typing import ParamSpec, TypeVar

import structlog

from adapters.errors import DeviceError
from adapters.protocols import CellIO, Feeder, Robot
from cell.core.interlocks import (
    MOTION_METHODS,
    STOPPED_CODE,
    InterlockOpen,
    InterlockSettings,
    Reaction,
    Snapshot,
    Trip,
    command_refusal,
    evaluate,
    io_values,
    motion_read_ages,
    motion_refusal,
    respond,
    robot_values,
    trip_for_fault,
)
from cell.core.packml import Command, PackMLMachine, State
from cell.device_calls import FeederCalls, IOCalls, RobotCalls

log = structlog.get_logger("cell.interlocks")

P = ParamSpec("P")
T = TypeVar("T")


class InterlockMonitor:
    """Continuous reading of the interlock inputs.

    ``io`` and ``robot`` are the raw devices (``CellIO``, ``Robot``); ``clock`` returns monotonic seconds.
    ``on_trip`` / ``on_close`` run in the task that made the read (the monitor's, or a guard's fresh read);
    they must not block.
    """

    def __init__(
        self,
        io,
        robot,
        settings: InterlockSettings,
        *,
        on_trip: Callable[[Trip], None] | None = None,
        on_close: Callable[[Trip], None] | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.io, self.robot = io, robot
        self.settings = settings
        self.on_trip, self.on_close = on_trip, on_close
        self.clock = clock
        self.snapshot = Snapshot()
        self.reads = dict.fromkeys(settings.groups(), 0)
        self._open: dict[str, Trip] = {}
        self._tasks: list[asyncio.Task] = []
        self._stopping = False
        self._failing: set[str] = set()
        self.in_motion: dict[str, int] = {}  # device name -> motion commands in flight (the guard's count)

    @property
    def period_s(self) -> float:
        return self.settings.poll_period_s

    def open_trips(self) -> list[Trip]:
        return evaluate(self.snapshot, self.settings.table)

    # -- reading --------------------------------------------------------------------------------------

    async def read(self, group: str) -> Snapshot:
        """Read one group now (raises the device's error) and update the snapshot and the edges."""
        if group == "io":
            self.observe_io(await self.io.read_inputs())
        else:
            self._observe(group, robot_values(await self.robot.state()))
        return self.snapshot

    def observe_io(self, inputs) -> None:
        """An inputs reading, the monitor's own or one the runner made (its part-present checks): the
        snapshot and the edges follow it at once, so that a door seen open by any read stops the next motion."""
        self._observe("io", io_values(inputs))

    def _observe(self, group: str, values) -> None:
        self.reads[group] += 1
        self._update(self.snapshot.with_group(group, values, self.clock()))

    async def fresh(self, *, before_motion: bool = False) -> Snapshot:
        """The snapshot with every group read within one poll period (stale groups are read now); before a
        motion, within the ages of ``MOTION_READ_MAX_AGE_S`` (the I/O inputs: a few milliseconds)."""
        ages = motion_read_ages(self.settings) if before_motion else self.period_s
        stale = self.snapshot.stale_groups(self.settings.groups(), self.clock(), ages)
        for group in stale:
            await self.read(group)
        return self.snapshot

    def _update(self, snapshot: Snapshot) -> None:
        self.snapshot = snapshot
        now_open = {t.name: t for t in evaluate(snapshot, self.settings.table)}
        opened = [t for n, t in now_open.items() if n not in self._open]
        closed = [t for n, t in self._open.items() if n not in now_open]
        self._open = now_open
        for trip in opened:
            log.warning("interlock.open", interlock=trip.name, input=trip.row.input, value=trip.value)
            if self.on_trip:
                self.on_trip(trip)
        for trip in closed:
            log.info("interlock.closed", interlock=trip.name, input=trip.row.input)
            if self.on_close:
                self.on_close(trip)

    # -- polling --------------------------------------------------------------------------------------

    async def start(self) -> None:
        """Read every group once (errors propagate: a cell that cannot read its interlocks does not start),
        then poll each group in its own task."""
        if self._tasks:
            return
        self._stopping = False
        for group in self.settings.groups():
            await self.read(group)
        self._tasks = [
            asyncio.create_task(self._poll(group), name=f"interlocks-{group}")
            for group in self.settings.groups()
        ]

    async def stop(self) -> None:
        # The flag ends each poll loop at its next turn even when a cancellation is lost inside a device call
        # (asyncio.wait_for before Python 3.12 can swallow one when its inner call completes at that moment):
        # a run must never hang in its shutdown waiting for a poller that did not notice.
        self._stopping = True
        tasks, self._tasks = self._tasks, []
        for t in tasks:
            t.cancel()
        if tasks:
            await asyncio.wait(tasks)
        for t in tasks:
            if not t.cancelled() and t.exception() is not None:
                log.warning("interlock.poll_ended", task=t.get_name(), error=str(t.exception()))

    async def _poll(self, group: str) -> None:
        next_t = self.clock()
        while not self._stopping:
            next_t += self.period_s
            await asyncio.sleep(max(0.0, next_t - self.clock()))
            try:
                await self.read(group)
            except DeviceError as exc:
                # The snapshot of this group goes stale; the guard then reads it itself and the device's
                # error stops the motion. Logged once per failure streak.
                if group not in self._failing:
                    log.warning("interlock.read_failed", group=group, error=str(exc))
                    self._failing.add(group)
                continue
            self._failing.discard(group)
            next_t = max(next_t, self.clock() - self.period_s)  # after a long wait do not burst to catch up

    # -- the guard's check ----------------------------------------------------------------------------

    async def check_motion(self, device: str, command: str) -> None:
        """Raise ``InterlockOpen`` unless every interlock is known and closed, read just now (the caller
        writes the motion command right after, with no wait in between)."""
        snapshot = await self.fresh(before_motion=True)
        reason = motion_refusal(snapshot, self.settings.table)
        if reason is not None:
            trips = evaluate(snapshot, self.settings.table)
            log.warning("interlock.motion_refused", device=device, command=command, reason=reason)
            raise InterlockOpen(device, command, trips, None if trips else reason)


class MotionGuard:
    """The hook of a guarded device: a command in ``motions`` asks the monitor first and is counted as in motion
    while it runs (a trip then halts it); any other command (``halt`` too) goes straight to the device."""

    def __init__(self, monitor: InterlockMonitor, motions: frozenset[str]) -> None:
        self._monitor = monitor
        self._motions = motions

    async def __call__(
        self,
        device: str,
        command: str,
        method: Callable[P, Awaitable[T]],
        /,
        *args: P.args,
        **kwargs: P.kwargs,
    ) -> T:
        if command not in self._motions:
            return await method(*args, **kwargs)
        await self._monitor.check_motion(device, command)
        moving = self._monitor.in_motion
        moving[device] = moving.get(device, 0) + 1
        try:
            return await method(*args, **kwargs)
        finally:
            moving[device] -= 1


def robot_guard(
    device: Robot, monitor: InterlockMonitor, motions: frozenset[str] | None = None
) -> RobotCalls:
    """The robot, its motions (``MOTION_METHODS["robot"]`` unless told) checked against the interlocks."""
    return RobotCalls(device, MotionGuard(monitor, MOTION_METHODS["robot"] if motions is None else motions))


def feeder_guard(
    device: Feeder, monitor: InterlockMonitor, motions: frozenset[str] | None = None
) -> FeederCalls:
    """The feeder, its motions (``MOTION_METHODS["feeder"]`` unless told) checked against the interlocks."""
    return FeederCalls(device, MotionGuard(monitor, MOTION_METHODS["feeder"] if motions is None else motions))


class InputTap:
    """The hook of the runner's I/O device: every ``read_inputs`` result also goes to the monitor
    (:meth:`InterlockMonitor.observe_io`). Without it, a reading taken for the part-present check that saw the
    door open would leave the snapshot at its older, closed reading, and the guard would let a motion start
    within the poll period."""

    def __init__(self, monitor: InterlockMonitor) -> None:
        self._monitor = monitor

    async def __call__(
        self,
        device: str,
        command: str,
        method: Callable[P, Awaitable[T]],
        /,
        *args: P.args,
        **kwargs: P.kwargs,
    ) -> T:
        result = await method(*args, **kwargs)
        if command == "read_inputs" and "io" in self._monitor.settings.groups():
            self._monitor.observe_io(result)
        return result


def input_tap(device: CellIO, monitor: InterlockMonitor) -> IOCalls:
    """The I/O device, its input readings told to the monitor (:class:`InputTap`)."""
    return IOCalls(device, InputTap(monitor))


class InterlockSupervisor:
    """The interlocks of one runner.

    ``io``/``robot``: the raw devices the monitor reads. ``machine``: the runner's PackML machine (only
    :meth:`react` touches it, from the runner's own task). ``raise_alarm(code, category, message, t_wall_s)`` returns an
    alarm id and ``clear_alarm(id)`` clears it (the runner's trace). ``wake()`` asks the runner to reach its
    next safe point soon (e.g. put a no-op on its command queue); it is called on every trip.

    A runner calls: :meth:`guard` on the robot and the feeder, :meth:`start`/:meth:`stop` around the run,
    :meth:`refusal` before performing an operator command, :meth:`react` at every safe point, and
    :meth:`handles` with a device error that ended a step (True: the interlock's reaction was applied, no
    device alarm needed).
    """

    def __init__(
        self,
        io,
        robot,
        settings: InterlockSettings,
        *,
        machine: PackMLMachine,
        raise_alarm: Callable[[str, str, str, float], int],
        clear_alarm: Callable[[int], None],
        wake: Callable[[], None] = lambda: None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.settings = settings
        self.machine = machine
        self._raise_alarm, self._clear_alarm, self._wake = raise_alarm, clear_alarm, wake
        self.monitor = InterlockMonitor(
            io, robot, settings, on_trip=self._on_trip, on_close=self._on_close, clock=clock
        )
        self.robot = robot
        self._stopping: asyncio.Task | None = None
        self.active_alarms: dict[str, int] = {}  # alarm code -> alarm id
        self.trip_times: list[tuple[str, float]] = []  # (interlock, wall time of the trip) for latency checks
        machine.add_listener(self._on_state_change)

    def guard(self, device, role: str):
        """``device`` wrapped by the motion guard when ``role`` (``robot``/``feeder``) has motion methods, and
        the ``io`` device by the input tap (its readings update the snapshot)."""
        if role == "io":
            return input_tap(device, self.monitor)
        if role == "robot":
            return robot_guard(device, self.monitor)
        if role == "feeder":
            return feeder_guard(device, self.monitor)
        return device

    async def start(self) -> None:
        await self.monitor.start()

    async def stop(self) -> None:
        await self.monitor.stop()

    async def refusal(self, command: Command) -> str | None:
        """Why the operator ``command`` is refused now (e.g. Unhold with the door open), or None. A refusal is
        confirmed by a fresh read: the operator who just closed the door is not refused by a stale snapshot."""
        if command_refusal(command, self.monitor.open_trips()) is None:
            return None
        await self._read_all()
        return command_refusal(command, self.monitor.open_trips())

    async def _read_all(self) -> None:
        with contextlib.suppress(DeviceError):  # an unreadable input keeps its last value (and stays open)
            for group in self.settings.groups():
                await self.monitor.read(group)

    def react(self) -> None:
        """At a safe point of the runner: apply the PackML reaction to the open interlocks."""
        self._apply(self.monitor.open_trips())

    async def handles(self, exc: DeviceError) -> bool:
        """A device error ended a step: if an interlock explains it (a refused motion, a robot motion answered
        ``E_ESTOP``), re-read the inputs, apply the reaction and return True."""
        stopped = exc.code == STOPPED_CODE  # a motion the interlocks halted (see _on_trip)
        if (
            not (isinstance(exc, InterlockOpen) or stopped)
            and trip_for_fault(exc, self.settings.table) is None
        ):
            return False
        await self._read_all()
        trips = self.monitor.open_trips()
        if not trips:
            return False  # the fault stands on its own: the runner's device-fault path handles it
        self._apply(trips)
        return True

    # -- internals ------------------------------------------------------------------------------------

    def _apply(self, trips: Sequence[Trip]) -> None:
        response = respond(trips, self.machine.state)
        for trip in response.alarms:
            self._alarm(trip)
        if response.event is not None and self.machine.accepts(response.event):
            log.warning(
                "interlock.reaction",
                packml_event=response.event,
                state=self.machine.state.label,
                interlocks=[t.name for t in trips],
            )
            self.machine.event(response.event)

    def _alarm(self, trip: Trip) -> None:
        if trip.alarm not in self.active_alarms:
            category = "fault" if trip.reaction is Reaction.ABORT else "warning"
            self.active_alarms[trip.alarm] = self._raise_alarm(
                trip.alarm, category, trip.message, time.time()
            )

    def _on_trip(self, trip: Trip) -> None:
        self.trip_times.append((trip.name, time.time()))
        # raised now, not at the next safe point: the operator sees it while the step still runs
        for t in respond(self.monitor.open_trips(), self.machine.state).alarms:
            self._alarm(t)
        robot = getattr(self.robot, "name", "robot")
        halt = getattr(
            self.robot, "halt", None
        )  # optional: V+ BRAKE; the in-process sim and legacy have none
        if halt and self.monitor.in_motion.get(robot) and (self._stopping is None or self._stopping.done()):
            # a motion in progress is stopped now, not at its end: the arm must not go on with the door open
            self._stopping = asyncio.ensure_future(self._halt_robot(halt, trip))
        self._wake()

    async def _halt_robot(self, halt, trip: Trip) -> None:
        try:
            where = await halt()
        except DeviceError as exc:
            log.warning("interlock.halt_failed", interlock=trip.name, error=str(exc))
            return
        log.warning("interlock.robot_halted", interlock=trip.name, at=where)

    def _on_close(self, trip: Trip) -> None:
        self._wake()

    def _on_state_change(self, old: State, new: State, t: float, duration_s: float) -> None:
        # An interlock alarm ends with the recovery it asked for, once its input is safe again.
        if old in (State.CLEARING, State.RESETTING, State.UNHOLDING) and new in (
            State.STOPPED,
            State.IDLE,
            State.EXECUTE,
        ):
            still_open = {t.alarm for t in self.monitor.open_trips()}
            for code in [c for c in self.active_alarms if c not in still_open]:
                self._clear_alarm(self.active_alarms.pop(code))
