"""In-process simulated devices over the digital twin, for fast full-cycle tests of the cell logic.

They implement the ``adapters.protocols`` roles directly (no wire), with the timing model of
``sim_adapters.timing`` (shared with the wire-level simulators) and the same fault knobs, so a lot of
hundreds of parts runs in seconds. The wire-level simulators
(``anyfeed_sim``, ``vplus_sim``, ``gige_sim``, ``modbus_sim``) are what the real adapters are tested against;
these exist so that the cell's decisions can be tested quickly and deterministically.

``SimClock.time_scale``: 1.0 runs motions in real time, 0.1 ten times faster, 0 as fast as possible.
"""

from __future__ import annotations

import asyncio
import itertools
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from adapters.errors import (
    DeviceError,
    DeviceFault,
    DeviceTimeout,
    Disconnected,
    IncompleteFrame,
    InvalidCommand,
    NotInitialized,
    ProtocolError,
)
from adapters.protocols import FeederAction, FeederResult, Frame, IOInputs, Light, Pose, RobotState
from sim_adapters import fault_plan, timing
from sim_adapters.twin import Twin


@dataclass
class SimClock:
    """Scaled sleeping; ``device_time_s`` accumulates the modelled (unscaled) durations of device operations."""

    time_scale: float = 0.0
    device_time_s: float = 0.0
    device_wall_s: float = 0.0

    async def device_op(self, duration_s: float) -> None:
        self.device_time_s += duration_s
        t0 = time.perf_counter()
        await asyncio.sleep(duration_s * self.time_scale if self.time_scale > 0 else 0)
        self.device_wall_s += time.perf_counter() - t0


@dataclass
class ArmedFaults:
    """One device's one-shot faults armed by tests (the next matching call raises, then the entry is consumed) and
    its dispatch point for a declarative :class:`sim_adapters.fault_plan.FaultPlan` (``hook``)."""

    pending: dict[str, Exception] = field(default_factory=dict)
    #: the declarative plan's dispatch point (``PlanInjector.hook``): called with every operation
    hook: Callable[[str], None] | None = None

    def arm(self, op: str, exc: Exception) -> None:
        self.pending[op] = exc

    def check(self, op: str) -> None:
        exc = self.pending.pop(op, None) or self.pending.pop("*", None)
        if exc is not None:
            raise exc
        if self.hook is not None:
            self.hook(op)


class SimFeeder:
    REPS_RANGE = {FeederAction.PURGE: (1, 127)}

    def __init__(self, twin: Twin, clock: SimClock, name: str = "feeder") -> None:
        self.name = name
        self.twin = twin
        self.clock = clock
        self.faults = ArmedFaults()
        self.initialized = False
        self.latched: str | None = None
        self.reps = {a: 3 for a in FeederAction} | {FeederAction.PURGE: 64}
        self.speed = {a: 1 for a in FeederAction}
        self.commands: list[tuple[str, int, int]] = []

    async def init(self) -> None:
        if self.latched:
            raise DeviceFault(self.name, "error state: reset required before init", code=self.latched)
        self.faults.check("init")
        await self.clock.device_op(timing.FEEDER_INIT_S)
        self.initialized = True

    async def reset(self) -> None:
        self.faults.check("reset")
        self.latched = None
        await self.clock.device_op(timing.FEEDER_RESET_S)
        await self.init()

    async def run(
        self, action: FeederAction, reps: int | None = None, speed: int | None = None
    ) -> FeederResult:
        action = FeederAction(action)
        lo, hi = self.REPS_RANGE.get(action, (1, 10))
        if reps is not None and not lo <= reps <= hi:
            raise InvalidCommand(self.name, f"{action} repetitions {reps} outside {lo}..{hi}")
        if speed is not None and not 1 <= speed <= 10:
            raise InvalidCommand(self.name, f"{action} speed {speed} outside 1..10")
        if not self.initialized:
            raise NotInitialized(self.name, "not initialized (send init first)", code="m16")
        if self.latched:
            raise DeviceFault(self.name, "error state: reset required", code=self.latched)
        try:
            self.faults.check(str(action))
        except DeviceFault as exc:
            self.latched = exc.code
            raise
        except DeviceTimeout:
            self.initialized = False
            raise
        self.reps[action] = reps or self.reps[action]
        self.speed[action] = speed or self.speed[action]
        r, s = self.reps[action], self.speed[action]
        duration = timing.feeder_command_s(action, r, s)
        await self.clock.device_op(duration)
        self.twin.feeder_action(str(action), r, s)
        self.commands.append((str(action), r, s))
        return FeederResult(action, r, s, duration)

    async def close(self) -> None:
        return None


class SimRobot:
    def __init__(self, twin: Twin, clock: SimClock, name: str = "robot", home: Pose | None = None) -> None:
        self.name = name
        self.twin = twin
        self.clock = clock
        self.faults = ArmedFaults()
        self._pose = home or Pose(0.0, -400.0, 400.0, 0.0, 180.0, 0.0)
        self._speed_pct = 50
        self.connected = False
        self.known = False
        self.estop = False
        self.power_on = True
        self.gripper_open: bool | None = None
        self.moves = 0
        self.motion_time_s = 0.0
        self.busy_s = 0.0  # modelled time of motions and gripper actuation

    async def connect(self) -> None:
        self.faults.check("connect")
        self.connected = True

    def _check(self, op: str) -> None:
        if not self.connected:
            raise Disconnected(self.name, "not connected")
        if self.estop:
            raise DeviceFault(self.name, "E-stop pressed", code="E_ESTOP")
        try:
            self.faults.check(op)
            if not self.power_on and op in ("move_to", "gripper"):
                raise DeviceFault(self.name, "high power is off", code="E_POWER_OFF")
        except (DeviceTimeout, Disconnected):
            self.known = False
            raise
        except DeviceFault as exc:
            if exc.code == "E_ESTOP":
                self.estop = True
            raise

    async def move_to(self, pose: Pose, *, straight: bool = False) -> Pose:
        self._check("move_to")
        if not self.known:
            raise DeviceFault(
                self.name, "robot state unknown: read the state before moving", code="E_UNKNOWN"
            )
        duration = timing.robot_motion_s(self._pose.as_tuple(), pose.as_tuple(), self._speed_pct)
        await self.clock.device_op(duration)
        self.motion_time_s += duration
        self.busy_s += duration
        self._pose = pose
        self.moves += 1
        self.twin.robot_at(pose.as_tuple())
        return pose

    async def approach(self, pose: Pose, dz_mm: float) -> Pose:
        return await self.move_to(pose.offset(dz_mm=dz_mm))

    async def depart(self, dz_mm: float) -> Pose:
        return await self.move_to(self._pose.offset(dz_mm=dz_mm), straight=True)

    async def gripper(self, open_: bool) -> None:
        self._check("gripper")
        if self.gripper_open is open_:
            return
        await self.clock.device_op(timing.GRIPPER_S)
        self.busy_s += timing.GRIPPER_S
        self.gripper_open = open_
        self.twin.robot_gripper(open_, self._pose.as_tuple())

    async def set_speed(self, speed_pct: int) -> None:
        self._check("set_speed")
        if not 1 <= speed_pct <= 100:
            raise InvalidCommand(self.name, f"speed {speed_pct} % outside 1..100")
        self._speed_pct = speed_pct

    async def pose(self) -> Pose:
        self._check("pose")
        return self._pose

    async def state(self) -> RobotState:
        if not self.connected:
            raise Disconnected(self.name, "not connected")
        self.faults.check("state")
        self.known = True
        return RobotState(
            True,
            power_on=self.power_on and not self.estop,
            estop=self.estop,
            moving=False,
            program_running=True,
            speed_pct=self._speed_pct,
            error_code="E_ESTOP" if self.estop else (None if self.power_on else "E_POWER_OFF"),
        )

    async def close(self) -> None:
        self.connected = False


class SimCamera:
    def __init__(
        self, twin: Twin, clock: SimClock, camera: str, name: str | None = None, exposure_us: float = 5000.0
    ) -> None:
        self.name = name or f"camera.{camera}"
        self.twin = twin
        self.clock = clock
        self.camera = camera
        self.exposure_us = exposure_us
        self.faults = ArmedFaults()
        self._ids = itertools.count(1)
        self.opened = False

    async def open(self) -> None:
        self.faults.check("open")
        self.opened = True

    async def grab(self, timeout_s: float = 2.0) -> Frame:
        if not self.opened:
            raise Disconnected(self.name, "camera not open")
        self.faults.check("grab")
        # exposure + readout; the image itself is rendered from the twin at trigger time
        await self.clock.device_op(self.exposure_us * 1e-6 + 0.03)
        job = self.twin.render_job(self.camera)
        # a frame rendered in another process is awaited without holding up the cell (a real camera's
        # frame arrives while the cell goes on); one rendered already is taken at once, as before
        image = job.result() if job.done() else await asyncio.wrap_future(job)
        return Frame(
            image=image,
            camera=self.name,
            frame_id=next(self._ids),
            timestamp_s=time.time(),
            exposure_us=self.exposure_us,
        )

    async def close(self) -> None:
        self.opened = False


class SimIO:
    def __init__(self, twin: Twin, name: str = "io") -> None:
        self.name = name
        self.twin = twin
        self.faults = ArmedFaults()
        self.light = Light.OFF
        self.buzzer = False
        self.connected = False
        self.part_forced: bool | None = None  # a lying part-present sensor (fault plans)

    async def connect(self) -> None:
        self.faults.check("connect")
        self.connected = True

    async def read_inputs(self) -> IOInputs:
        if not self.connected:
            raise Disconnected(self.name, "not connected")
        self.faults.check("read_inputs")
        d = self.twin.io_inputs()
        part = d["part_present"] if self.part_forced is None else self.part_forced
        return IOInputs(part_present=part, door_closed=d["door_closed"], estop_ok=d["estop_ok"])

    async def set_gripper_valve(self, open_: bool) -> None:
        self.faults.check("set_gripper_valve")

    async def set_light_tower(self, light: Light, buzzer: bool = False) -> None:
        self.light, self.buzzer = Light(light), buzzer

    async def close(self) -> None:
        self.connected = False


# ----------------------------------------------------------------------------------- declarative fault plans

#: device role -> the in-process operation names, as the plan's command vocabulary (``fault_plan.COMMANDS``)
_OPS = {
    "robot": {
        "move_to": "move",
        "gripper": "gripper",
        "state": "state",
        "set_speed": "set_speed",
        "connect": "connect",
        "pose": "state",
    },
    "feeder_camera": {"grab": "grab", "open": "open"},
    "inspection_camera": {"grab": "grab", "open": "open"},
    "io": {"read_inputs": "read_inputs", "connect": "connect", "set_gripper_valve": "write"},
}


class PlanInjector:
    """Applies a :class:`~sim_adapters.fault_plan.FaultPlan` to the in-process devices: each device's
    dispatch point (``ArmedFaults.check``) reports its command to the plan's :class:`TriggerEngine`, and what
    fires is applied here, through the devices' own fault state (latched feeder codes, E-stop, power, the
    part sensor) or as the exception the real adapter would raise. Lasting faults (a killed or frozen
    process, an open door, a stuck sensor) end ``duration_s`` of wall time after they fired."""

    def __init__(self, plan: fault_plan.FaultPlan, devices, twin: Twin, clock=time.monotonic) -> None:
        self.engine = fault_plan.TriggerEngine(plan)
        self.devices = devices  # the in-process Devices (feeder, robot, feeder_camera, inspection_camera, io)
        self.twin = twin
        self.clock = clock
        self.t0 = clock()
        self._skipped_s = 0.0  # time jumped over by skip_lasting (the injector's time = clock() + this)
        self._lasting: list[tuple[float, fault_plan.Fault]] = []  # (end time, fault)
        for role in fault_plan.DEVICES:
            getattr(devices, role).faults.hook = lambda op, role=role: self.command(role, op)

    def step_entered(self, step: str, part: int) -> None:
        self.engine.step_entered(step, part)

    def now(self) -> float:
        return self.clock() + self._skipped_s

    def command(self, role: str, op: str) -> None:
        now = self.now()
        self._expire(now)
        command = op if role == "feeder" else _OPS[role].get(op, op)
        for fault in self.engine.command(role, command, now - self.t0):
            if fault.row.lasting:
                self._lasting.append((now + fault.duration_s, fault))
                self._begin(fault)
            else:
                self._once(fault)
        for _, fault in self._lasting:
            if fault.device == role:
                self._during(fault, command)

    # -- what each kind does --------------------------------------------------------------------------

    def _dev(self, fault: fault_plan.Fault):
        return getattr(self.devices, fault.device)

    def _once(self, f: fault_plan.Fault) -> None:
        dev, name, k = self._dev(f), self._dev(f).name, f.kind
        row = f.row
        code = f.param("code", row.device_code)
        if f.device == "feeder" and k in ("servo_error", "error_state", "no_sync"):
            if k == "servo_error":
                code = f"m{f.param('motor', 2)}3"
            elif k == "error_state":
                code = f"m{f.param('motor', 1)}7"
            dev.latched = code
            raise DeviceFault(name, f"{row.effect} (fault plan)", code=code)
        if k == "not_initialized":
            dev.initialized = False
            raise NotInitialized(name, "not initialized (fault plan)", code=code)
        if k == "dropped_washer":
            self.twin.drop_held("fell off the gripper (fault plan)")
            return
        exc = {
            "timeout": DeviceTimeout,
            "garbage": ProtocolError,
            "invalid_reply": ProtocolError,
            "unreachable": DeviceFault,
            "disconnect": Disconnected,
            "lost_packets": IncompleteFrame,
        }[k]
        if f.device == "robot" and k in ("timeout", "disconnect"):
            self.devices.robot.known = False  # executed, never answered: where the arm stopped is unknown
        if f.device == "feeder" and k in ("timeout", "disconnect"):
            dev.initialized = False
        raise exc(name, f"{row.effect} (fault plan)", code=code)

    def _begin(self, f: fault_plan.Fault) -> None:
        k = f.kind
        if k == "power_off":
            self.devices.robot.power_on = False
        elif k == "door_open":
            self.twin.door_closed = False
        elif k == "estop":
            self.twin.estop_ok = False
            self.devices.robot.estop = True
        elif k in ("part_stuck_on", "part_stuck_off"):
            self.devices.io.part_forced = k == "part_stuck_on"

    def _end(self, f: fault_plan.Fault) -> None:
        k, dev = f.kind, self._dev(f)
        if k == "power_off":
            dev.power_on = True
        elif k == "door_open":
            self.twin.door_closed = True
        elif k == "estop":
            self.twin.estop_ok = True
            self.devices.robot.estop = False
        elif k in ("part_stuck_on", "part_stuck_off"):
            dev.part_forced = None
        elif k == "killed":  # the process was restarted: power-on state
            if f.device == "feeder":
                dev.initialized, dev.latched = False, None
            elif f.device == "robot":
                dev.known = False

    def _during(self, f: fault_plan.Fault, command: str) -> None:
        dev, k = self._dev(f), f.kind
        if k in ("killed", "disconnect"):
            raise Disconnected(dev.name, f"{f.row.effect} (fault plan)", code=f.param("code"))
        if k in ("frozen", "no_frames", "timeout"):
            if f.device == "robot":
                dev.known = False
            raise DeviceTimeout(dev.name, f"{f.row.effect} (fault plan)", code=f.param("code"))
        if k == "incomplete_frames":
            raise IncompleteFrame(dev.name, f"{f.row.effect} (fault plan)")
        if k in ("modbus_exception", "gateway_exception") and command == "read_inputs":
            raise (DeviceFault if k == "modbus_exception" else DeviceTimeout)(
                dev.name, f"{f.row.effect} (fault plan)", code=f.param("code", f.row.device_code)
            )

    def _expire(self, now: float) -> None:
        ended = [f for t, f in self._lasting if t <= now]
        self._lasting = [(t, f) for t, f in self._lasting if t > now]
        for f in ended:
            self._end(f)

    def tick(self) -> None:
        """Let lasting faults whose time is up end (the matrix's operator calls it while it waits)."""
        self._expire(self.now())

    def skip_lasting(self) -> None:
        """Wait until every lasting fault is over without spending the wall time: the injector's time jumps to
        the last one's end (the matrix's operator, once the unit rests, would only sit and wait)."""
        if self._lasting:
            self._skipped_s += max(0.0, max(t for t, _ in self._lasting) - self.now())
            self._expire(self.now())

    @property
    def active(self) -> bool:
        return bool(self._lasting)


__all__ = ["DeviceError", "PlanInjector", "SimCamera", "SimClock", "SimFeeder", "SimIO", "SimRobot"]
