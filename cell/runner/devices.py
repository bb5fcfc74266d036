"""The runner's devices: one of each protocol (``adapters.protocols``), each wrapped so the time spent awaiting
its commands is accounted (benchmarks, OEE) and the first motion after a restart is announced."""

from __future__ import annotations

import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from typing import ParamSpec, TypeVar

from adapters.protocols import Camera, CellIO, Feeder, Robot
from cell.core.workflow import Counts
from cell.device_calls import CameraCalls, FeederCalls, IOCalls, RobotCalls

P = ParamSpec("P")
T = TypeVar("T")

#: device methods that move something physical (the first one after a restart is announced)
MOTIONS = frozenset({"move_to", "approach", "depart", "gripper", "run"})


@dataclass
class Devices:
    feeder: Feeder
    robot: Robot
    feeder_camera: Camera
    inspection_camera: Camera
    io: CellIO

    def all(self):
        return (self.feeder, self.robot, self.feeder_camera, self.inspection_camera, self.io)


class Timing:
    """The hook of a timed device: a motion is told to ``on_motion(device, command)`` before it is sent, and
    the time every command is awaited goes to ``stats().device_s``."""

    def __init__(self, stats: Callable[[], Counts], on_motion: Callable[[str, str], None]) -> None:
        self._stats = stats  # the current lot's counts (a served cell's next lot has its own)
        self._on_motion = on_motion

    async def __call__(
        self,
        device: str,
        command: str,
        method: Callable[P, Awaitable[T]],
        /,
        *args: P.args,
        **kwargs: P.kwargs,
    ) -> T:
        if command in MOTIONS:
            self._on_motion(device, command)
        t0 = time.perf_counter()
        try:
            return await method(*args, **kwargs)
        finally:
            self._stats().device_s += time.perf_counter() - t0


def timed(devices: Devices, stats: Callable[[], Counts], on_motion: Callable[[str, str], None]) -> Devices:
    """``devices``, each wrapped so its awaited time goes to ``stats().device_s`` and every motion is told to
    ``on_motion(device name, command)``."""
    hook = Timing(stats, on_motion)
    return Devices(
        FeederCalls(devices.feeder, hook),
        RobotCalls(devices.robot, hook),
        CameraCalls(devices.feeder_camera, hook),
        CameraCalls(devices.inspection_camera, hook),
        IOCalls(devices.io, hook),
    )
