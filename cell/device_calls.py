"""A device of each protocol (``adapters.protocols``) whose every command goes through one hook: how the runner
times its devices (``cell.runner.devices``) and the interlocks guard and tap them (``cell.interlock_monitor``).

The protocols' methods are spelled out here once (no attribute forwarding), so a wrapped device offers what
``Feeder``, ``Robot``, ``Camera`` and ``CellIO`` say and nothing else, and an IDE follows a call on it to the
protocol. The one optional command, ``halt`` (V+ ``BRAKE``, Anyfeed ``x=15``), is None where the device has none.
"""

from __future__ import annotations

from collections.abc import Awaitable, Callable
from typing import ParamSpec, Protocol, TypeVar

from adapters.protocols import (
    Camera,
    CellIO,
    Feeder,
    FeederAction,
    FeederResult,
    Frame,
    IOInputs,
    Light,
    Pose,
    Robot,
    RobotState,
)

P = ParamSpec("P")
T = TypeVar("T")


class Hook(Protocol):
    """Called for every command: ``await hook(device name, command, method, *args, **kwargs)`` performs
    ``method(*args, **kwargs)`` (the wrapped device's own, looked up at the call) with whatever goes around it."""

    def __call__(
        self,
        device: str,
        command: str,
        method: Callable[P, Awaitable[T]],
        /,
        *args: P.args,
        **kwargs: P.kwargs,
    ) -> Awaitable[T]: ...


class _Calls:
    def __init__(self, device, hook: Hook) -> None:
        self._device = device
        self._hook = hook
        self.name: str = getattr(device, "name", type(device).__name__)

    def _optional(self, command: str) -> Callable[[], Awaitable] | None:
        """The device's optional no-argument command ``command`` through the hook, or None where it has none."""
        method = getattr(self._device, command, None)
        if method is None:
            return None

        async def call():
            return await self._hook(self.name, command, method)

        return call


class FeederCalls(_Calls):
    def __init__(self, device: Feeder, hook: Hook) -> None:
        super().__init__(device, hook)
        self._feeder = device

    async def init(self) -> None:
        return await self._hook(self.name, "init", self._feeder.init)

    async def reset(self) -> None:
        return await self._hook(self.name, "reset", self._feeder.reset)

    async def run(
        self, action: FeederAction, reps: int | None = None, speed: int | None = None
    ) -> FeederResult:
        return await self._hook(self.name, "run", self._feeder.run, action, reps, speed)

    async def close(self) -> None:
        return await self._hook(self.name, "close", self._feeder.close)

    @property
    def halt(self) -> Callable[[], Awaitable[None]] | None:
        """Stop a running motion (Anyfeed ``x=15``), where the feeder has it."""
        return self._optional("halt")


class RobotCalls(_Calls):
    def __init__(self, device: Robot, hook: Hook) -> None:
        super().__init__(device, hook)
        self._robot = device

    async def connect(self) -> None:
        return await self._hook(self.name, "connect", self._robot.connect)

    async def move_to(self, pose: Pose, *, straight: bool = False) -> Pose:
        return await self._hook(self.name, "move_to", self._robot.move_to, pose, straight=straight)

    async def approach(self, pose: Pose, dz_mm: float) -> Pose:
        return await self._hook(self.name, "approach", self._robot.approach, pose, dz_mm)

    async def depart(self, dz_mm: float) -> Pose:
        return await self._hook(self.name, "depart", self._robot.depart, dz_mm)

    async def gripper(self, open_: bool) -> None:
        return await self._hook(self.name, "gripper", self._robot.gripper, open_)

    async def set_speed(self, speed_pct: int) -> None:
        return await self._hook(self.name, "set_speed", self._robot.set_speed, speed_pct)

    async def pose(self) -> Pose:
        return await self._hook(self.name, "pose", self._robot.pose)

    async def state(self) -> RobotState:
        return await self._hook(self.name, "state", self._robot.state)

    async def close(self) -> None:
        return await self._hook(self.name, "close", self._robot.close)

    @property
    def halt(self) -> Callable[[], Awaitable[Pose | None]] | None:
        """Stop a running motion at once (V+ ``BRAKE``), where the robot has it."""
        return self._optional("halt")


class CameraCalls(_Calls):
    def __init__(self, device: Camera, hook: Hook) -> None:
        super().__init__(device, hook)
        self._camera = device

    async def open(self) -> None:
        return await self._hook(self.name, "open", self._camera.open)

    async def grab(self, timeout_s: float = 2.0) -> Frame:
        return await self._hook(self.name, "grab", self._camera.grab, timeout_s)

    async def close(self) -> None:
        return await self._hook(self.name, "close", self._camera.close)


class IOCalls(_Calls):
    def __init__(self, device: CellIO, hook: Hook) -> None:
        super().__init__(device, hook)
        self._io = device

    async def connect(self) -> None:
        return await self._hook(self.name, "connect", self._io.connect)

    async def read_inputs(self) -> IOInputs:
        return await self._hook(self.name, "read_inputs", self._io.read_inputs)

    async def set_gripper_valve(self, open_: bool) -> None:
        return await self._hook(self.name, "set_gripper_valve", self._io.set_gripper_valve, open_)

    async def set_light_tower(self, light: Light, buzzer: bool = False) -> None:
        return await self._hook(self.name, "set_light_tower", self._io.set_light_tower, light, buzzer)

    async def close(self) -> None:
        return await self._hook(self.name, "close", self._io.close)
