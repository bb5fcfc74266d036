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
from dataclasses import dataclass, field

from adapters.errors import DeviceFault, DeviceTimeout, Disconnected, InvalidCommand, NotInitialized
from adapters.protocols import FeederAction, FeederResult, Frame, IOInputs, Light, Pose, RobotState
from sim_adapters import timing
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
class FaultPlan:
    """One-shot faults armed by tests: the next matching call raises, then the plan entry is consumed."""

    pending: dict[str, Exception] = field(default_factory=dict)

    def arm(self, op: str, exc: Exception) -> None:
        self.pending[op] = exc

    def check(self, op: str) -> None:
        exc = self.pending.pop(op, None) or self.pending.pop("*", None)
        if exc is not None:
            raise exc


class SimFeeder:
    REPS_RANGE = {FeederAction.PURGE: (1, 127)}

    def __init__(self, twin: Twin, clock: SimClock, name: str = "feeder") -> None:
        self.name = name
        self.twin = twin
        self.clock = clock
        self.faults = FaultPlan()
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
        self.faults = FaultPlan()
        self._pose = home or Pose(0.0, -400.0, 400.0, 0.0, 180.0, 0.0)
        self._speed_pct = 50
        self.connected = False
        self.known = False
        self.estop = False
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
            power_on=not self.estop,
            estop=self.estop,
            moving=False,
            program_running=True,
            speed_pct=self._speed_pct,
            error_code="E_ESTOP" if self.estop else None,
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
        self.faults = FaultPlan()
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
        image = self.twin.render(self.camera)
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
        self.faults = FaultPlan()
        self.light = Light.OFF
        self.buzzer = False
        self.connected = False

    async def connect(self) -> None:
        self.faults.check("connect")
        self.connected = True

    async def read_inputs(self) -> IOInputs:
        if not self.connected:
            raise Disconnected(self.name, "not connected")
        self.faults.check("read_inputs")
        d = self.twin.io_inputs()
        return IOInputs(part_present=d["part_present"], door_closed=d["door_closed"], estop_ok=d["estop_ok"])

    async def set_gripper_valve(self, open_: bool) -> None:
        self.faults.check("set_gripper_valve")

    async def set_light_tower(self, light: Light, buzzer: bool = False) -> None:
        self.light, self.buzzer = Light(light), buzzer

    async def close(self) -> None:
        self.connected = False
