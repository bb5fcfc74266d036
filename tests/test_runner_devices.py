"""The devices the runner holds (cell.device_calls, cell.runner.devices) and the interlock guards over them:
every protocol method spelled out, the awaited time accounted, motions announced, the guard's check before
the device hears of it."""

from __future__ import annotations

import asyncio
import inspect
from types import SimpleNamespace

import pytest

from adapters.protocols import (
    Camera,
    CellIO,
    Feeder,
    FeederAction,
    FeederResult,
    IOInputs,
    Light,
    Pose,
    Robot,
)
from cell.core.interlocks import MOTION_METHODS, InterlockOpen
from cell.core.workflow import Counts
from cell.device_calls import CameraCalls, FeederCalls, IOCalls, RobotCalls
from cell.interlock_monitor import feeder_guard, input_tap, robot_guard
from cell.runner.devices import MOTIONS, Devices, timed

PAUSE_S = 0.02


def _methods(cls) -> set[str]:
    return {n for n, v in vars(cls).items() if inspect.iscoroutinefunction(v) and not n.startswith("_")}


@pytest.mark.parametrize(
    "protocol, wrapper",
    [(Feeder, FeederCalls), (Robot, RobotCalls), (Camera, CameraCalls), (CellIO, IOCalls)],
)
def test_every_wrapper_spells_out_its_protocol_and_nothing_else(protocol, wrapper):
    assert _methods(wrapper) == _methods(protocol)
    assert not hasattr(wrapper, "__getattr__")


class _Log:
    """Devices that record each call and take PAUSE_S over it."""

    def __init__(self) -> None:
        self.calls: list[tuple[str, str, tuple]] = []

    def device(self, name: str, methods: dict[str, object], *, halt: bool = False):
        log = self

        def make(method: str, result: object):
            async def call(self, *args, **kwargs):
                log.calls.append((name, method, args + tuple(kwargs.values())))
                await asyncio.sleep(PAUSE_S)
                return result

            return call

        body = {m: make(m, r) for m, r in methods.items()} | {"name": name}
        if halt:
            body["halt"] = make("halt", None)
        return type(name, (), body)()


def _devices(log: _Log) -> Devices:
    pose = Pose(1.0, 2.0, 3.0)
    common = {"close": None}
    return Devices(
        log.device(
            "feeder",
            common | {"init": None, "reset": None, "run": FeederResult(FeederAction.FLIP, 1, 5, 0.1)},
            halt=True,
        ),
        log.device(
            "robot",
            common
            | {
                "connect": None,
                "move_to": pose,
                "approach": pose,
                "depart": pose,
                "gripper": None,
                "set_speed": None,
                "pose": pose,
                "state": None,
            },
        ),
        log.device("feeder_camera", common | {"open": None, "grab": "frame"}),
        log.device("inspection_camera", common | {"open": None, "grab": "frame"}),
        log.device(
            "io",
            common
            | {
                "connect": None,
                "read_inputs": IOInputs(True, True, True),
                "set_gripper_valve": None,
                "set_light_tower": None,
            },
        ),
    )


def test_timed_devices_account_the_awaited_time_and_announce_each_motion():
    log, counts, motions = _Log(), Counts(), []
    d = timed(_devices(log), lambda: counts, lambda device, command: motions.append((device, command)))
    for dev, protocol in zip(d.all(), (Feeder, Robot, Camera, Camera, CellIO), strict=True):
        assert isinstance(dev, protocol)

    async def go():
        pose = Pose(0.0, 0.0, 0.0)
        assert await d.robot.move_to(pose, straight=True) == Pose(1.0, 2.0, 3.0)
        await d.robot.approach(pose, 5.0)
        await d.robot.gripper(open_=True)
        await d.robot.state()
        await d.feeder.run(FeederAction.FLIP, 2, 3)
        assert await d.io.read_inputs() == IOInputs(True, True, True)
        await d.io.set_light_tower(Light.GREEN, True)
        assert await d.feeder_camera.grab(1.5) == "frame"
        await d.feeder.halt()

    asyncio.run(go())
    # the arguments reach the device as given
    assert log.calls == [
        ("robot", "move_to", (Pose(0.0, 0.0, 0.0), True)),
        ("robot", "approach", (Pose(0.0, 0.0, 0.0), 5.0)),
        ("robot", "gripper", (True,)),
        ("robot", "state", ()),
        ("feeder", "run", (FeederAction.FLIP, 2, 3)),
        ("io", "read_inputs", ()),
        ("io", "set_light_tower", (Light.GREEN, True)),
        ("feeder_camera", "grab", (1.5,)),
        ("feeder", "halt", ()),
    ]
    # only the motions are announced; every awaited command is accounted
    assert motions == [("robot", "move_to"), ("robot", "approach"), ("robot", "gripper"), ("feeder", "run")]
    assert {c for _, c in motions} <= MOTIONS
    assert counts.device_s >= len(log.calls) * PAUSE_S * 0.9
    assert d.robot.halt is None  # this robot has none: the command queue keeps its safe-point behaviour


class _RefusingMonitor:
    """A monitor whose interlocks are open: every motion is refused."""

    def __init__(self) -> None:
        self.checked: list[tuple[str, str]] = []
        self.in_motion: dict[str, int] = {}

    async def check_motion(self, device: str, command: str) -> None:
        self.checked.append((device, command))
        raise InterlockOpen(device, command, (), "door open")


def test_the_guard_refuses_a_motion_before_the_timed_device_hears_of_it():
    log, counts, motions = _Log(), Counts(), []
    d = timed(_devices(log), lambda: counts, lambda device, command: motions.append((device, command)))
    mon = _RefusingMonitor()
    robot, feeder = robot_guard(d.robot, mon), feeder_guard(d.feeder, mon)

    async def go():
        with pytest.raises(InterlockOpen):
            await robot.move_to(Pose(0.0, 0.0, 0.0))
        with pytest.raises(InterlockOpen):
            await feeder.init()
        await robot.state()  # not a motion: not checked
        assert feeder.halt is not None and robot.halt is None
        await feeder.halt()  # a halt stops a motion: never refused

    asyncio.run(go())
    assert mon.checked == [("robot", "move_to"), ("feeder", "init")]
    assert [c[1] for c in log.calls] == ["state", "halt"] and motions == []
    assert MOTION_METHODS["feeder"] >= {"init"}


class _OpenMonitor:
    """A monitor whose interlocks are closed (every motion may go), with the I/O group read."""

    def __init__(self, groups=("io", "robot")) -> None:
        self.settings = SimpleNamespace(groups=lambda: set(groups))
        self.in_motion: dict[str, int] = {}
        self.seen: list[IOInputs] = []
        self.checked: list[tuple[str, str]] = []

    async def check_motion(self, device: str, command: str) -> None:
        self.checked.append((device, command))

    def observe_io(self, inputs: IOInputs) -> None:
        self.seen.append(inputs)


def test_the_guard_passes_every_argument_and_counts_the_motions_in_flight():
    log, mon = _Log(), _OpenMonitor()
    robot = robot_guard(_devices(log).robot, mon)
    pose = Pose(0.0, 0.0, 0.0)

    async def go():
        await robot.move_to(pose, straight=True)
        await robot.approach(pose, 5.0)
        await robot.set_speed(30)  # not a motion: straight through, its argument too
        both = asyncio.gather(robot.depart(7.0), robot.depart(8.0))
        await asyncio.sleep(PAUSE_S / 2)
        in_flight = dict(mon.in_motion)
        await both
        return in_flight

    in_flight = asyncio.run(go())
    assert [c[1:] for c in log.calls] == [
        ("move_to", (pose, True)),
        ("approach", (pose, 5.0)),
        ("set_speed", (30,)),
        ("depart", (7.0,)),
        ("depart", (8.0,)),
    ]
    assert mon.checked == [
        ("robot", "move_to"),
        ("robot", "approach"),
        ("robot", "depart"),
        ("robot", "depart"),
    ]
    assert in_flight == {"robot": 2} and mon.in_motion == {"robot": 0}


@pytest.mark.parametrize("groups", [("io", "robot"), ("robot",)])
def test_the_input_tap_tells_the_monitor_each_input_reading_and_nothing_else(groups):
    log, mon = _Log(), _OpenMonitor(groups)
    io = input_tap(_devices(log).io, mon)

    async def go():
        await io.set_light_tower(Light.AMBER, True)
        await io.set_gripper_valve(False)
        return await io.read_inputs()

    inputs = asyncio.run(go())
    assert [c[1:] for c in log.calls] == [
        ("set_light_tower", (Light.AMBER, True)),
        ("set_gripper_valve", (False,)),
        ("read_inputs", ()),
    ]
    # only a reading, and only while the monitor reads the I/O group
    assert mon.seen == ([inputs] if "io" in groups else [])
