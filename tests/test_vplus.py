"""V+ robot adapter against the AdeptServer simulator over real TCP on 127.0.0.1, plus transcript replay.

Transcripts in ``tests/transcripts/vplus_*.txt`` are regenerated with
``.venv/bin/python tests/test_vplus.py --record-transcripts`` (only needed when the wire format changes).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import math
import subprocess
import sys
import time
from collections.abc import Awaitable, Callable
from pathlib import Path

import pytest
import yaml
from log_capture import captured_logs

from adapters.errors import (
    DeviceError,
    DeviceFault,
    DeviceTimeout,
    Disconnected,
    InvalidCommand,
    ProtocolError,
)
from adapters.protocols import Pose, Robot
from adapters.transport import (
    ScriptedTransport,
    TranscriptRecorder,
    WireEvent,
    parse_transcript,
    wire_events,
)
from adapters.vplus import (
    EOL,
    RobotStateUnknown,
    VPlusRobot,
    VPlusTimeouts,
    WorkspaceEnvelope,
    approach_pose,
    format_request,
    parse_reply,
    sequential_ids,
)
from cell.errors import InputError
from sim_adapters.control_channel import send_control
from sim_adapters.vplus_arm import ReachBox, compose_tool
from sim_adapters.vplus_bench import bench_roundtrip
from sim_adapters.vplus_sim import VPlusSim
from sim_adapters.vplus_vm import VPlusVM

REPO = Path(__file__).resolve().parents[1]
TRANSCRIPTS = Path(__file__).resolve().parent / "transcripts"
FAST = VPlusTimeouts(command_s=0.5, connect_s=0.5, break_margin_s=1.0)
HOME = (400.0, 0.0, 300.0, 0.0, 180.0, 0.0)


def run(coro: Awaitable, timeout_s: float = 10.0):
    async def bounded():
        return await asyncio.wait_for(coro, timeout_s)

    return asyncio.run(bounded())


class TwinRecorder:
    def __init__(self) -> None:
        self.calls: list[tuple] = []

    def robot_at(self, pose):
        self.calls.append(("robot_at", tuple(pose)))

    def robot_gripper(self, open_, pose):
        self.calls.append(("robot_gripper", open_, tuple(pose)))


#: The robot servers every driver test runs against: the simulator, and cellserver.V2 itself in the V+
#: interpreter (which runs the superset program only: legacy cases are the simulator's).
SERVERS = ("sim", "interp")


#: (legacy, server) pairs: the superset program on both servers, the legacy AdeptServer on the simulator
LEGACY_CASES = pytest.mark.parametrize(
    "legacy, server",
    [(False, "sim"), (False, "interp"), (True, "sim")],
    ids=["superset-sim", "superset-interp", "legacy-sim"],
)
#: the legacy AdeptServer is the simulator's alone
LEGACY_ONLY = pytest.mark.parametrize("server", ["sim"])


@pytest.fixture(params=SERVERS)
def server(request):
    return request.param


def make_server(server: str, *, legacy: bool = False, time_scale: float = 0.0, **kw):
    if server == "sim":
        return VPlusSim(legacy=legacy, time_scale=time_scale, **kw)
    if legacy:
        raise ValueError("the interpreter runs cellserver.V2; the legacy AdeptServer is the simulator's")
    return VPlusVM(time_scale=time_scale, **kw)


@contextlib.asynccontextmanager
async def sim_and_robot(server="sim", *, legacy=False, time_scale=0.0, timeouts=FAST, connect=True, **sim_kw):
    sim = make_server(server, legacy=legacy, time_scale=time_scale, **sim_kw)
    await sim.start()
    tr = TranscriptRecorder()
    robot = VPlusRobot(
        "127.0.0.1", sim.port, legacy=legacy, timeouts=timeouts, transcript=tr, ids=sequential_ids("t")
    )
    try:
        if connect:
            await robot.connect()
        yield sim, robot, tr
    finally:
        await robot.close()
        await sim.stop()


def sent(tr: TranscriptRecorder) -> list[str]:
    """Skills the adapter put on the wire, in order."""
    return [line.split(":")[1] for line in tr.lines("tx")]


# --------------------------------------------------------------------------------------------------------
# Grammar and geometry


def test_format_request_grammar_and_limits():
    assert format_request("ab12", "move_to", (1, -2.5, 3.0004, 0, 180, -0.0001)) == (
        "ab12:move_to:1.000,-2.500,3.000,0.000,180.000,0.000"
    )
    assert format_request("x", "break") == "x:break"
    with pytest.raises(ValueError, match="1-8 characters"):
        format_request("toolong123", "break")
    with pytest.raises(ValueError, match="takes 6 numbers"):
        format_request("a", "move_to", (1.0, 2.0))
    with pytest.raises(ValueError, match="unknown skill"):
        format_request("a", "rm_rf")
    with pytest.raises(ValueError, match="limit"):
        format_request("a", "appro", (1e12,) * 7)


def test_parse_reply_variants():
    d = parse_reply("id1:done:0.100,0.250:1.000,2.000,3.000,4.000,5.000,6.000")
    assert (d.req_id, d.t_recv_s, d.t_done_s) == ("id1", 0.1, 0.25)
    assert d.pose == Pose(1, 2, 3, 4, 5, 6)
    e = parse_reply("id2:error:E_VPLUS:-1002:Invalid hardware configuration")
    assert (e.code, e.text) == ("E_VPLUS:-1002", "Invalid hardware configuration")
    s = parse_reply("id3:state:power=1,estop=0,moving=1,prog=1,speed=35,err=E_ESTOP").to_state()
    assert (
        s.known
        and s.power_on
        and s.moving
        and not s.estop
        and s.speed_pct == 35
        and s.error_code == "E_ESTOP"
    )
    # The pose-less reply of an old simulator, garbage and a bad status are all refused with a reason.
    for bad in ("id:done:0.1,0.2", "garbage", "id:done:1,2:1,2,3", "id:ok:x", "id:state:power"):
        with pytest.raises(ValueError):
            parse_reply(bad)


def test_approach_pose_matches_simulator_tool_frame():
    down = Pose(500, 100, 200, 30, 180, 10)
    assert approach_pose(down, 50).as_tuple()[:3] == pytest.approx((500, 100, 250))
    side = Pose(500, 100, 200, 90, 90, 0)  # tool Z along world +Y
    assert approach_pose(side, 20).as_tuple()[:3] == pytest.approx((500, 80, 200))
    tilted = Pose(300, -50, 120, 45, 135, -20)
    sim_target = compose_tool(tilted.as_tuple(), (0, 0, -35, 0, 0, 0))
    assert approach_pose(tilted, 35).as_tuple() == pytest.approx(sim_target)


def test_envelope_from_csv_errors():
    env = WorkspaceEnvelope.from_csv("-1,1,-2,2,0,3")
    assert (env.x_min_mm, env.z_max_mm) == (-1, 3)
    with pytest.raises(ValueError, match="6 comma-separated"):
        WorkspaceEnvelope.from_csv("1,2,3")
    with pytest.raises(ValueError, match="not a number"):
        WorkspaceEnvelope.from_csv("a,1,2,3,4,5")
    with pytest.raises(ValueError, match="below max"):
        WorkspaceEnvelope.from_csv("5,1,0,1,0,1")


def test_adapter_satisfies_robot_protocol():
    assert isinstance(VPlusRobot("127.0.0.1", 1), Robot)


# --------------------------------------------------------------------------------------------------------
# Motion round trips


@LEGACY_CASES
def test_move_and_break_round_trip(legacy, server):
    async def scenario():
        twin = TwinRecorder()
        async with sim_and_robot(server, legacy=legacy, time_scale=0.25, twin=twin) as (sim, robot, tr):
            await robot.set_speed(50)
            target = Pose(500.0, 100.0, 250.0)
            reached = await robot.move_to(target)
            assert reached == target
            assert sim.current_pose() == target.as_tuple()
            assert sent(tr)[-2:] == ["move_to", "break"]
            replies = [parse_reply(line) for line in tr.lines("rx")]
            # done of move_to = motion started (pose still near home); done of break = arrival.
            assert replies[-2].pose != target and replies[-1].pose == target
            assert twin.calls == [("robot_at", target.as_tuple())]
            assert await robot.pose() == target
            assert sent(tr)[-1] == ("break" if legacy else "get_pose")
            state = await robot.state()
            assert state.known and state.program_running

    run(scenario())


def test_approach_depart_and_straight_superset(server):
    async def scenario():
        async with sim_and_robot(server) as (sim, robot, tr):
            pick = Pose(450.0, -60.0, 150.0, 15.0, 180.0, 0.0)
            assert await robot.approach(pick, 40.0) == Pose(450.0, -60.0, 190.0, 15.0, 180.0, 0.0)
            assert await robot.move_to(pick, straight=True) == pick
            assert await robot.depart(25.0) == Pose(450.0, -60.0, 175.0, 15.0, 180.0, 0.0)
            assert sent(tr)[1:] == ["appro", "break", "moves_to", "break", "depart", "break"]
            assert any(
                line.endswith(":appro:450.000,-60.000,150.000,15.000,180.000,0.000,40.000")
                for line in tr.lines("tx")
            )

    run(scenario())


@LEGACY_ONLY
def test_approach_depart_legacy_use_original_skills(server):
    async def scenario():
        async with sim_and_robot(server, legacy=True) as (sim, robot, tr):
            pick = Pose(450.0, -60.0, 150.0)
            assert await robot.approach(pick, 40.0) == Pose(450.0, -60.0, 190.0)
            assert await robot.depart(30.0) == Pose(450.0, -60.0, 220.0)
            host = tr.lines("tx")
            assert host[1].endswith(":move_to:450.000,-60.000,190.000,0.000,180.000,0.000")
            assert host[3].endswith(":move_rel_tool:0.000,0.000,-30.000,0.000,0.000,0.000")
            n = len(tr.events)
            with pytest.raises(InvalidCommand, match="straight-line"):
                await robot.move_to(pick, straight=True)
            assert len(tr.events) == n  # nothing sent

    run(scenario())


def test_gripper_signals_and_twin_only_on_change(server):
    async def scenario():
        twin = TwinRecorder()
        async with sim_and_robot(server, twin=twin) as (sim, robot, tr):
            await robot.gripper(True)
            await robot.gripper(True)
            assert sim.signals == {8: True, 99: False, 100: True} and sim.gripper_open is True
            await robot.gripper(False)
            assert sim.signals == {8: True, 99: True, 100: False}
            assert [c[:2] for c in twin.calls] == [("robot_gripper", True), ("robot_gripper", False)]
            assert twin.calls[0][2] == HOME
            assert sent(tr)[1:] == ["gripper_open", "gripper_open", "gripper_close"]

    run(scenario())


def test_set_speed_validated_and_scales_motion_time(server):
    async def scenario():
        async with sim_and_robot(server, time_scale=1.0, v_mm_s=1000.0) as (sim, robot, tr):
            with pytest.raises(InvalidCommand, match="speed_pct"):
                await robot.set_speed(0)
            await robot.set_speed(100)
            assert sim.speed_pct == 100 and sent(tr)[-1] == "set_speed"
            t = time.monotonic()
            await robot.move_to(Pose(400.0, 0.0, 200.0))  # 100 mm at 1000 mm/s
            fast = time.monotonic() - t
            await robot.set_speed(25)
            t = time.monotonic()
            await robot.move_to(Pose(400.0, 0.0, 300.0))  # 100 mm at 250 mm/s
            slow = time.monotonic() - t
            assert slow > fast  # break really waited for the (slower) motion

    run(scenario())


# --------------------------------------------------------------------------------------------------------
# Envelope


def test_envelope_rejects_before_sending(server):
    env = WorkspaceEnvelope(0, 600, -300, 300, 50, 500, pitch_min_deg=90)

    async def scenario():
        async with sim_and_robot(server, timeouts=FAST) as (sim, robot, tr):
            robot.envelope = env
            received = len(sim.received)
            cases = [
                (robot.move_to(Pose(700.0, 0.0, 200.0)), "x_mm = 700.000"),
                (robot.move_to(Pose(300.0, 0.0, 20.0)), "z_mm = 20.000"),
                (robot.move_to(Pose(300.0, 0.0, 200.0, 0.0, 45.0, 0.0)), "pitch_deg = 45.000"),
                (robot.approach(Pose(300.0, 0.0, 480.0), 40.0), "z_mm = 520.000"),
                (robot.move_rel_world(dy_mm=-400.0), "y_mm = -400.000"),
                (robot.depart(250.0), "z_mm = 550.000"),
                (robot.move_to(Pose(float("nan"), 0.0, 200.0)), "not a finite number"),
            ]
            for call, text in cases:
                with pytest.raises(InvalidCommand, match=text) as info:
                    await call
                assert "nothing sent" in str(info.value)
            # Only queries reached the robot (the relative moves read the current pose first), no motion.
            assert {line.split(":")[1] for line in sim.received[received:]} <= {"get_pose"}
            assert (
                sum(sim.executed[s] for s in ("move_to", "appro", "move_rel_world", "depart", "break")) == 0
            )

    run(scenario())


# --------------------------------------------------------------------------------------------------------
# Error replies -> typed errors


def test_estop_before_motion_maps_to_fault_and_state(server):
    async def scenario():
        async with sim_and_robot(server) as (sim, robot, tr):
            sim.set_estop(True)
            with pytest.raises(DeviceFault) as info:
                await robot.move_to(Pose(500.0, 0.0, 300.0))
            assert info.value.code == "E_ESTOP" and "E_ESTOP" in str(info.value)
            assert not robot.known and sent(tr)[-1] == "move_to"  # no break after a refused motion
            with pytest.raises(RobotStateUnknown):
                await robot.move_to(Pose(500.0, 0.0, 300.0))
            state = await robot.state()
            assert state.known and state.estop and not state.power_on and state.error_code == "E_ESTOP"
            sim.set_estop(False)
            sim.set_power(True)
            state = await robot.reset()
            assert state.known and state.error_code is None and not state.estop
            assert await robot.move_to(Pose(500.0, 0.0, 300.0)) == Pose(500.0, 0.0, 300.0)

    run(scenario())


def test_estop_during_motion_stops_arm_and_break_reports_it(server):
    async def scenario():
        twin = TwinRecorder()
        async with sim_and_robot(server, time_scale=1.0, twin=twin, v_mm_s=250.0) as (sim, robot, tr):
            await robot.set_speed(100)
            asyncio.get_running_loop().call_later(0.1, sim.set_estop, True)
            with pytest.raises(DeviceFault) as info:
                await robot.move_to(
                    Pose(400.0, 0.0, 690.0)
                )  # 1.6 s at 250 mm/s (cellserver.V2's box: z <= 700)
            assert info.value.code == "E_ESTOP" and sent(tr)[-1] == "break"
            assert 300.0 < sim.pose[2] < 690.0  # stopped on the way
            assert twin.calls == []  # the motion never completed
            assert not (await robot.state()).power_on

    run(scenario())


def test_power_off_and_unreachable_faults(server):
    async def scenario():
        async with sim_and_robot(server, reach=ReachBox(0, 600, -300, 300, 0, 600)) as (sim, robot, tr):
            with pytest.raises(DeviceFault) as info:
                await robot.move_to(Pose(700.0, 0.0, 300.0))  # inside the cell envelope, outside reach
            # the simulator's box is the reach here; cellserver.V2 has the cell's box and the reach is INRANGE's
            why = "outside the cell workspace box" if server == "sim" else "location out of range"
            assert info.value.code == "E_UNREACHABLE" and why in info.value.detail
            assert not robot.known
            await robot.state()
            sim.set_power(False)
            with pytest.raises(DeviceFault) as info:
                await robot.approach(Pose(500.0, 0.0, 300.0), 10.0)
            assert info.value.code == "E_POWER_OFF"
            assert sim.pose == HOME

    run(scenario())


def scripted(lines: list[tuple[str, str]]) -> ScriptedTransport:
    """The shared scripted transport with V+ framing, from ``(">"|"<", line)`` pairs."""
    return ScriptedTransport(
        [WireEvent("tx" if d == ">" else "rx", t) for d, t in lines], name="robot", eol=EOL
    )


@pytest.mark.parametrize(
    ("reply", "exc", "code", "unknown"),
    [
        ("E_BAD_ARGS:move_to takes 6 numbers", ProtocolError, "E_BAD_ARGS", False),
        ("E_UNKNOWN_CMD:unknown skill", ProtocolError, "E_UNKNOWN_CMD", False),
        ("E_ESTOP:emergency stop", DeviceFault, "E_ESTOP", True),
        ("E_POWER_OFF:high power is off", DeviceFault, "E_POWER_OFF", True),
        ("E_UNREACHABLE:location out of range", DeviceFault, "E_UNREACHABLE", True),
        ("E_NOT_CALIBRATED:robot not calibrated", DeviceFault, "E_NOT_CALIBRATED", True),
        ("E_BUSY:busy", DeviceFault, "E_BUSY", False),
        ("E_VPLUS:-1025:Illegal joint number", DeviceFault, "E_VPLUS:-1025", True),
        ("E_STRANGE:something new", DeviceFault, "E_STRANGE", True),
    ],
)
def test_every_error_reply_maps_to_typed_error(reply, exc, code, unknown):
    script = [
        (">", "s0000001:get_state"),
        ("<", "s0000001:state:power=1,estop=0,moving=0,prog=1,speed=20,err=0"),
        (">", "s0000002:move_to:500.000,0.000,300.000,0.000,180.000,0.000"),
        ("<", f"s0000002:error:{reply}"),
    ]
    transport = scripted(script)

    async def scenario():
        robot = VPlusRobot(transport=transport, ids=sequential_ids("s"))
        await robot.connect()
        with pytest.raises(exc) as info:
            await robot.move_to(Pose(500.0, 0.0, 300.0))
        assert info.value.code == code and code in str(info.value)
        assert robot.known is (not unknown)
        assert transport.done  # no break after the error

    run(scenario())


def test_garbage_and_mismatched_ids_are_protocol_errors():
    async def scenario():
        for bad in ("s0000002:done:0.1,0.2", "zzz9:done:0.1,0.2:1,2,3,4,5,6", "\x00\x01 noise"):
            transport = scripted(
                [
                    (">", "s0000001:get_state"),
                    ("<", "s0000001:state:power=1,estop=0,moving=0,prog=1,speed=20,err=0"),
                    (">", "s0000002:get_pose"),
                    ("<", bad),
                ]
            )
            robot = VPlusRobot(transport=transport, ids=sequential_ids("s"))
            await robot.connect()
            with pytest.raises(ProtocolError):
                await robot.pose()
            assert not robot.known

    run(scenario())


STATE_OK = "s0000001:state:power=1,estop=0,moving=0,prog=1,speed=20,err=0"
MOVE_500 = "s0000002:move_to:500.000,0.000,300.000,0.000,180.000,0.000"


@pytest.mark.parametrize("n", [5, 7, 12])
def test_done_reply_with_other_than_six_values_is_refused(n):
    values = ",".join(["1.000"] * n)
    with pytest.raises(ValueError, match=f"carries {n} values, expected 6"):
        parse_reply(f"id1:done:0.1,0.2:{values}")
    transport = scripted(
        [
            (">", "s0000001:get_state"),
            ("<", STATE_OK),
            (">", "s0000002:get_pose"),
            ("<", f"s0000002:done:0.1,0.2:{values}"),
        ]
    )

    async def scenario():
        robot = VPlusRobot(transport=transport, ids=sequential_ids("s"))
        await robot.connect()
        with pytest.raises(ProtocolError, match="values, expected 6"):
            await robot.pose()
        assert not robot.known and robot.last_pose is None

    run(scenario())


@pytest.mark.parametrize(
    ("err", "code"),
    [
        ("err=0", None),
        ("err=", None),
        ("err= ", None),
        ("err=E_ESTOP", "E_ESTOP"),
        ("err=E_VPLUS:-1002", "E_VPLUS:-1002"),  # a ':' inside the last field stays in the field
    ],
)
def test_state_error_field_empty_or_zero_means_no_error(err, code):
    state = parse_reply(f"i:state:power=1,estop=0,moving=0,prog=1,speed=20,{err}").to_state()
    assert state.error_code == code
    assert (state.power_on, state.estop, state.moving, state.program_running, state.speed_pct) == (
        True,
        False,
        False,
        True,
        20,
    )


def test_state_flags_are_0_or_1_a_missing_one_is_unknown_and_anything_else_is_refused():
    state = parse_reply("i:state:power=1,estop=0,moving=1,prog=0,speed=35").to_state()
    assert (state.power_on, state.estop, state.moving, state.program_running) == (True, False, True, False)
    assert state.speed_pct == 35 and state.error_code is None
    sparse = parse_reply("i:state:estop=1").to_state()
    assert (sparse.power_on, sparse.estop, sparse.moving, sparse.program_running, sparse.speed_pct) == (
        None,
        True,
        None,
        None,
        None,
    )
    for field in ("power=", "power=2", "estop=yes", "prog=-1", "speed=35.6", "speed=fast", "speed=101"):
        with pytest.raises(ValueError, match=f"state field {field.split('=')[0]}="):
            parse_reply(f"i:state:{field}").to_state()


@pytest.mark.parametrize(
    ("reply", "code", "unknown"),
    [
        ("E_ESTOP:emergency stop", "E_ESTOP", True),
        ("E_POWER_OFF:high power is off", "E_POWER_OFF", True),
        ("E_VPLUS:-603:Robot power off", "E_VPLUS:-603", True),
        ("E_BUSY:busy", "E_BUSY", False),
    ],
)
def test_fault_reply_to_break_marks_the_state_unknown_and_refuses_the_next_motion(reply, code, unknown):
    """The motion started (its done reply came) and the arm stopped somewhere: the pose is not known."""
    script = [
        (">", "s0000001:get_state"),
        ("<", STATE_OK),
        (">", MOVE_500),
        ("<", "s0000002:done:0.1,0.1:400.000,0.000,300.000,0.000,180.000,0.000"),
        (">", "s0000003:break"),
        ("<", f"s0000003:error:{reply}"),
    ]
    if not unknown:
        script += [(">", MOVE_500.replace("s0000002", "s0000004"))]
    transport = scripted(script)

    async def scenario():
        robot = VPlusRobot(transport=transport, ids=sequential_ids("s"))
        await robot.connect()
        with pytest.raises(DeviceFault) as info:
            await robot.move_to(Pose(500.0, 0.0, 300.0))
        assert info.value.code == code
        assert robot.known is (not unknown)
        if unknown:
            with pytest.raises(RobotStateUnknown, match=f"{code} during break"):
                await robot.move_to(Pose(500.0, 0.0, 300.0))
            assert transport.done  # nothing more went on the wire
        else:
            with pytest.raises(DeviceTimeout):  # sent: the script ends without a reply
                await robot.move_to(Pose(500.0, 0.0, 300.0))

    run(scenario())


# --------------------------------------------------------------------------------------------------------
# Timeouts, disconnects, reconnects: UNKNOWN state, never a resent motion


def test_timeout_marks_unknown_and_never_resends(server):
    async def scenario():
        async with sim_and_robot(server) as (sim, robot, tr):
            sim.silence_next("move_to")
            with pytest.raises(DeviceTimeout) as info:
                await robot.move_to(Pose(500.0, 0.0, 250.0))
            assert "state unknown" in str(info.value)
            assert not robot.known
            with pytest.raises(RobotStateUnknown, match="state\\(\\)"):
                await robot.move_to(Pose(500.0, 0.0, 250.0))
            with pytest.raises(RobotStateUnknown):
                await robot.gripper(True)
            assert sim.count("move_to") == 1 and sim.count("break") == 0
            state = await robot.state()  # re-read from the controller
            assert state.known and robot.known
            # The silenced move did run: a relative move starts from a freshly read pose, not a stale one.
            assert await robot.depart(10.0) == Pose(500.0, 0.0, 260.0)
            assert sent(tr)[-3:] == ["get_pose", "depart", "break"]
            assert await robot.move_to(Pose(500.0, 0.0, 200.0)) == Pose(500.0, 0.0, 200.0)
            assert sim.count("move_to") == 2

    run(scenario())


def test_late_reply_after_break_timeout_is_dropped(server):
    slow_break = VPlusTimeouts(command_s=2.0, break_margin_s=0.15, nominal_mm_s=1e9, nominal_deg_s=1e9)

    async def scenario():
        async with sim_and_robot(server, time_scale=1.0, timeouts=slow_break, v_mm_s=1000.0) as (
            sim,
            robot,
            tr,
        ):
            await robot.set_speed(100)
            with pytest.raises(DeviceTimeout):
                await robot.move_to(Pose(400.0, 0.0, 700.0))  # 0.4 s motion, 0.15 s budget
            state = await robot.state()  # the late break reply arrives first and is dropped
            assert state.known
            break_id = next(line for line in reversed(tr.lines("tx")) if line.endswith(":break")).split(":")[
                0
            ]
            query = ":get_state"
            if server == "interp":
                # cellserver.V2 serves the query while the break waits; the late break reply comes before
                # the next request's reply
                assert state.moving
                await asyncio.sleep(0.4)
                assert await robot.pose() == Pose(400.0, 0.0, 700.0)
                query = ":get_pose"
            (d1, l1), (d2, l2), (d3, l3) = [(e.direction, e.line) for e in tr.events[-3:]]
            assert (d1, d2, d3) == ("tx", "rx", "rx") and l1.endswith(query)
            assert l2.startswith(f"{break_id}:done:") and (":state:" in l3 or ":done:" in l3)
            assert sim.count("move_to") == 1 and sim.current_pose()[2] == pytest.approx(700.0)

    run(scenario())


def test_dropped_connection_mid_motion_then_reconnect(server):
    async def scenario():
        twin = TwinRecorder()
        async with sim_and_robot(server, time_scale=0.2, twin=twin) as (sim, robot, tr):
            sim.drop_next("break")
            with pytest.raises(Disconnected) as info:
                await robot.move_to(Pose(550.0, 50.0, 300.0))
            assert info.value.code == "EOF" and "state unknown" in str(info.value)
            with pytest.raises(RobotStateUnknown):
                await robot.move_to(Pose(550.0, 50.0, 300.0))
            assert sim.count("move_to") == 1
            state = await robot.state()  # reconnects, then get_state
            assert state.known
            for _ in range(200):  # the arm finishes the motion on its own
                if not (await robot.state()).moving:
                    break
                await asyncio.sleep(0.01)
            assert await robot.pose() == Pose(550.0, 50.0, 300.0)
            assert twin.calls == [("robot_at", (550.0, 50.0, 300.0, 0.0, 180.0, 0.0))]
            assert sim.count("move_to") == 1

    run(scenario())


@LEGACY_ONLY
def test_legacy_estop_is_silence_and_needs_operator_confirmation(server):
    async def scenario():
        quick = VPlusTimeouts(command_s=0.3, break_margin_s=0.3, nominal_mm_s=1000.0)
        async with sim_and_robot(server, legacy=True, time_scale=1.0, v_mm_s=1000.0, timeouts=quick) as (
            sim,
            robot,
            tr,
        ):
            await robot.set_speed(100)
            asyncio.get_running_loop().call_later(0.05, sim.set_estop, True)
            with pytest.raises(DeviceTimeout):
                await robot.move_to(Pose(400.0, 0.0, 700.0))
            with pytest.raises(DeviceTimeout):
                await robot.state()  # the V+ task is dead: the probe is not answered either
            # The operator releases the E-stop, enables power and restarts the server task.
            sim.set_estop(False)
            sim.set_power(True)
            await sim.set_program("running")
            state = await robot.state()  # reconnects (old connection gone) and probes with break
            assert not state.known and state.program_running
            with pytest.raises(RobotStateUnknown, match="confirm_state"):
                await robot.move_to(Pose(400.0, 0.0, 300.0))
            robot.confirm_state()
            assert await robot.move_to(Pose(400.0, 0.0, 300.0)) == Pose(400.0, 0.0, 300.0)
            assert sim.count("move_to") == 2
            assert all(skill in {"set_speed", "move_to", "break"} for skill in sent(tr))

    run(scenario())


@LEGACY_ONLY
def test_legacy_refuses_superset_only_commands(server):
    async def scenario():
        async with sim_and_robot(server, legacy=True) as (sim, robot, tr):
            n = len(sim.received)
            with pytest.raises(InvalidCommand, match="legacy"):
                await robot.joints()
            with pytest.raises(InvalidCommand):
                await robot.reset()
            with pytest.raises(InvalidCommand, match="state\\(\\)"):
                VPlusRobot(legacy=False).confirm_state()
            assert len(sim.received) == n

    run(scenario())


def test_program_not_running_refused_or_silent(server):
    async def scenario():
        sim = make_server(server, time_scale=0.0)
        await sim.start()
        try:
            await sim.set_program("refused")
            robot = VPlusRobot("127.0.0.1", sim.port, timeouts=FAST)
            with pytest.raises(Disconnected) as info:
                await robot.connect()
            assert info.value.code == "ECONNREFUSED" and "running" in info.value.detail
            await sim.set_program("silent")
            with pytest.raises(DeviceTimeout):
                await robot.connect()
            assert not robot.known
            await sim.set_program("running")
            state = await robot.state()
            assert state.known and state.program_running
            await robot.close()
        finally:
            await sim.stop()

    run(scenario())


# --------------------------------------------------------------------------------------------------------
# Simulator framing (raw socket: several commands per chunk, partial lines, bad requests)


@LEGACY_CASES
def test_server_splits_chunks_and_joins_partial_lines(legacy, server):
    async def scenario():
        sim = make_server(server, legacy=legacy, time_scale=0.0)
        await sim.start()
        try:
            reader, writer = await asyncio.open_connection("127.0.0.1", sim.port)
            writer.write(
                b"a1:set_speed:20.000\r\na2:move_to:450.000,0.000,280.000,0.000,180.000,0.000\r\na3:bre"
            )
            await writer.drain()
            await asyncio.sleep(0.05)
            writer.write(b"ak\r\n")
            await writer.drain()
            lines = [(await asyncio.wait_for(reader.readline(), 2)).decode() for _ in range(3)]
            assert all(line.endswith("\r\n") for line in lines)
            assert [line.split(":")[0] for line in lines] == ["a1", "a2", "a3"]
            assert parse_reply(lines[2].strip()).pose == Pose(450.0, 0.0, 280.0)
            assert sim.speed_pct == 20
            if not legacy:
                writer.write(b"b1:move_to:1,2\r\nb2:fly\r\nb3:get_state\r\n")
                await writer.drain()
                got = [(await asyncio.wait_for(reader.readline(), 2)).decode().strip() for _ in range(3)]
                assert got[0].startswith("b1:error:E_BAD_ARGS:") and got[1].startswith(
                    "b2:error:E_UNKNOWN_CMD:"
                )
                assert got[2] == "b3:state:power=1,estop=0,moving=0,prog=1,speed=20,err=0,mspeed=100"
            else:
                # The original server CALLS unknown names: the task dies and nothing answers any more.
                writer.write(b"b1:get_state\r\nb2:break\r\n")
                await writer.drain()
                with pytest.raises(TimeoutError):
                    await asyncio.wait_for(reader.readline(), 0.2)
                assert sim.program == "silent"
            writer.close()
        finally:
            await sim.stop()

    run(scenario())


# --------------------------------------------------------------------------------------------------------
# Recorded transcripts replayed through a scripted transport

Scenario = Callable[[VPlusRobot, "VPlusSim | None"], Awaitable[list]]


async def _cycle(robot: VPlusRobot, sim: VPlusSim | None) -> list:
    out: list = []
    await robot.connect()
    await robot.set_speed(40)
    out.append(await robot.move_to(Pose(500.0, 100.0, 250.0, 10.0, 180.0, 0.0)))
    out.append(await robot.approach(Pose(520.0, 80.0, 120.0, 10.0, 180.0, 0.0), 30.0))
    await robot.gripper(True)
    out.append(await robot.depart(50.0))
    await robot.gripper(False)
    out.append(await robot.pose())
    out.append(await robot.state())
    return out


async def _estop(robot: VPlusRobot, sim: VPlusSim | None) -> list:
    out: list = []
    await robot.connect()
    if sim is not None:
        sim.set_estop(True)
    try:
        await robot.move_to(Pose(450.0, 0.0, 300.0))
    except DeviceFault as exc:
        out.append(exc.code)
    out.append(await robot.state())
    return out


TRANSCRIPT_SCENARIOS: dict[str, tuple[bool, Scenario]] = {
    "vplus_superset_cycle": (False, _cycle),
    "vplus_legacy_cycle": (True, _cycle),
    "vplus_superset_estop": (False, _estop),
}


async def _record(name: str) -> None:
    legacy, scenario = TRANSCRIPT_SCENARIOS[name]
    sim = VPlusSim(legacy=legacy, time_scale=0.0)
    await sim.start()
    tr = TranscriptRecorder()
    robot = VPlusRobot("127.0.0.1", sim.port, legacy=legacy, transcript=tr, ids=sequential_ids("r"))
    try:
        await scenario(robot, sim)
    finally:
        await robot.close()
        await sim.stop()
    header = (
        f"{name}: AdeptServer wire transcript ({'legacy' if legacy else 'superset'} dialect)\n"
        "produced by: .venv/bin/python tests/test_vplus.py --record-transcripts\n"
        f"(VPlusRobot with sequential_ids('r') against sim_adapters.vplus_sim.VPlusSim(legacy={legacy}, time_scale=0);\n"
        f"scenario function {scenario.__name__} in tests/test_vplus.py). adapters.transport transcript format."
    )
    tr.write(TRANSCRIPTS / f"{name}.txt", header)


@pytest.mark.parametrize("name", sorted(TRANSCRIPT_SCENARIOS))
def test_transcript_replay(name):
    path = TRANSCRIPTS / f"{name}.txt"
    text = path.read_text(encoding="ascii")
    assert text.startswith(f"# {name}") and "produced by" in text
    events = wire_events(parse_transcript(text, source=path.name))
    legacy, scenario = TRANSCRIPT_SCENARIOS[name]
    transport = ScriptedTransport(events, name="robot", eol=EOL)
    robot = VPlusRobot(legacy=legacy, transport=transport, ids=sequential_ids("r"))
    results = run(scenario(robot, None))
    assert transport.done, f"adapter stopped with {len(transport.remaining)} events left"
    assert transport.sent == [e.line for e in events if e.direction == "tx"]
    # Each returned pose is the one in the recorded reply that ended its call.
    replies = [parse_reply(e.line) for e in events if e.direction == "rx"]
    poses = [r for r in results if isinstance(r, Pose)]
    done_poses = [r.pose for r in replies if hasattr(r, "pose")]
    for pose in poses:
        assert pose in done_poses
    state = [r for r in results if not isinstance(r, Pose | str)][-1]
    if legacy:
        assert state.known and state.program_running
    else:
        assert state == [r for r in replies if hasattr(r, "fields")][-1].to_state()
    if name == "vplus_superset_estop":
        assert results[0] == "E_ESTOP" and state.estop


# --------------------------------------------------------------------------------------------------------
# Simulator as a process (ready line, control channel) and the commissioning CLI


@pytest.fixture(scope="module")
def sim_process():
    proc = subprocess.Popen(
        [sys.executable, "-m", "sim_adapters.vplus_sim", "--port", "0", "--time-scale", "0"],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
    )
    try:
        ready = json.loads(proc.stdout.readline())
        assert ready["ready"] is True and ready["host"] == "127.0.0.1"
        yield ready
    finally:
        proc.terminate()
        try:
            proc.wait(5)
        except subprocess.TimeoutExpired:
            proc.kill()


def control(ready: dict, **command) -> dict:
    return send_control(ready["control_port"], ready["control_token"], command, timeout_s=2)


def robot_cli(argv: list[str]) -> int:
    """``cell device robot ...`` through the module's own register(), with ``cell``'s exit-code mapping."""
    from cell.cli import device_robot

    parser = argparse.ArgumentParser(prog="cell device")
    device_robot.register(parser.add_subparsers(dest="device"))
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # an option refused by its argparse type (cell.cli.argtypes)
        return exc.code
    try:
        return args.func(args)
    except InputError:
        return 2
    except DeviceError:
        return 1


def test_cli_state_pose_move_gripper(sim_process, capsys):
    base = ["robot", "--host", "127.0.0.1", "--port", str(sim_process["port"])]
    assert robot_cli([*base, "state", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["state"]["known"] and out["state"]["power_on"] and out["mode"] == "superset"
    assert robot_cli([*base, "move-to", "480,20,260,0,180,0", "--speed", "30", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["pose"] == {
        "x_mm": 480.0,
        "y_mm": 20.0,
        "z_mm": 260.0,
        "yaw_deg": 0.0,
        "pitch_deg": 180.0,
        "roll_deg": 0.0,
    }
    assert out["speed_pct"] == 30
    assert robot_cli([*base, "pose"]) == 0
    assert "x=480.000 y=20.000 z=260.000" in capsys.readouterr().out
    assert robot_cli([*base, "gripper", "open"]) == 0
    assert capsys.readouterr().out.strip() == "robot gripper open"
    status = control(sim_process, cmd="status")
    assert status["gripper_open"] is True and status["speed_pct"] == 30 and status["executed"]["move_to"] == 1


def test_cli_bad_input_and_device_fault(sim_process, capsys):
    base = ["robot", "--host", "127.0.0.1", "--port", str(sim_process["port"])]
    before = control(sim_process, cmd="status")["received"]
    for argv in (
        [*base, "move-to", "480,20"],
        [*base, "move-to", "480,20,abc,0,180,0"],
        [*base, "move-to", "4800,20,260,0,180,0"],
        [*base, "--envelope", "1,2,3", "state"],
        [*base, "move-to", "480,20,260,0,180,0", "--speed", "150"],
    ):
        assert robot_cli(argv) == 2, argv
    assert control(sim_process, cmd="status")["received"] == before  # nothing reached the robot
    with pytest.raises(InputError, match="Z = 'abc'"):
        from cell.cli.device_robot import parse_pose

        parse_pose("480,20,abc,0,180,0")
    assert control(sim_process, cmd="estop", on=True)["estop"] is True
    try:
        # the robot's own state is read first: E-stop pressed -> refused with exit 2, no motion on the wire
        sent_before = control(sim_process, cmd="status")["received_skills"]
        assert robot_cli([*base, "move-to", "480,20,200,0,180,0"]) == 2
        assert robot_cli([*base, "gripper", "open"]) == 2
        from cell.cli import device_robot

        parser = argparse.ArgumentParser()
        device_robot.register(parser.add_subparsers())
        args = parser.parse_args([*base, "move-to", "480,20,200,0,180,0"])
        with pytest.raises(InputError, match="E-stop pressed.*high power off"):
            args.func(args)
        control(sim_process, cmd="estop", on=False)  # released, but high power still off
        with pytest.raises(InputError, match="refused, nothing sent: .*high power off"):
            args.func(args)
        sent = control(sim_process, cmd="status")["received_skills"]
        for skill in ("move_to", "break", "gripper_open", "set_speed"):
            assert sent.get(skill, 0) == sent_before.get(skill, 0), skill
        control(sim_process, cmd="power", on=True)
        assert robot_cli([*base, "move-to", "480,20,200,0,180,0"]) == 0
        assert control(sim_process, cmd="status")["received_skills"]["move_to"] == sent.get("move_to", 0) + 1
    finally:
        control(sim_process, cmd="estop", on=False)
        control(sim_process, cmd="power", on=True)
    assert control(sim_process, cmd="bogus")["ok"] is False


def test_cli_through_cell_main(sim_process, capsys):
    from cell.cli import main

    # a parse failure (SystemExit) fails the test: the robot sub-command is part of the shipped CLI
    code = main(
        ["device", "robot", "--host", "127.0.0.1", "--port", str(sim_process["port"]), "pose", "--json"]
    )
    assert code == 0 and "pose" in json.loads(capsys.readouterr().out)
    assert main(["device", "robot", "--host", "127.0.0.1", "--port", "1", "state"]) == 1
    assert "robot" in capsys.readouterr().err


def test_process_with_twin_address(tmp_path):
    from sim_adapters.twin_link import serve_twin, stop_twin

    twin = TwinRecorder()
    address = str(tmp_path / "twin.sock")
    server = serve_twin(twin, address)
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "sim_adapters.vplus_sim",
            "--port",
            "0",
            "--time-scale",
            "0",
            "--twin",
            address,
        ],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
    )
    try:
        ready = json.loads(proc.stdout.readline())

        async def scenario():
            robot = VPlusRobot("127.0.0.1", ready["port"], timeouts=FAST)
            await robot.connect()
            await robot.move_to(Pose(420.0, 10.0, 280.0))
            await robot.gripper(False)
            await robot.close()

        run(scenario())
        assert twin.calls == [
            ("robot_at", (420.0, 10.0, 280.0, 0.0, 180.0, 0.0)),
            ("robot_gripper", False, (420.0, 10.0, 280.0, 0.0, 180.0, 0.0)),
        ]
    finally:
        proc.terminate()
        proc.wait(5)
        stop_twin(server, address)


def test_bench_roundtrip_reports_numbers(server):
    result = bench_roundtrip(n=20, interpreter=server == "interp")
    assert result["n"] == 20
    for key in ("get_pose_median_ms", "get_pose_p95_ms", "move_break_median_ms", "move_break_p95_ms"):
        assert result[key] > 0
    assert result["get_pose_p95_ms"] >= result["get_pose_median_ms"]


if __name__ == "__main__":
    if "--record-transcripts" in sys.argv:
        TRANSCRIPTS.mkdir(exist_ok=True)
        for scenario_name in TRANSCRIPT_SCENARIOS:
            asyncio.run(_record(scenario_name))
            print(f"wrote {TRANSCRIPTS / (scenario_name + '.txt')}")
    else:
        print("usage: python tests/test_vplus.py --record-transcripts")


# --- exact error texts, the unknown state and the logs --------------------------------------------------------


@pytest.mark.parametrize(
    ("reply", "text", "state_unknown"),
    [
        ("E_ESTOP:", "robot: E_ESTOP move_to: emergency stop", True),  # no text: the table's meaning
        ("E_BUSY:another client", "robot: E_BUSY move_to: another client", False),
        ("E_VPLUS:-1002:", "robot: E_VPLUS:-1002 move_to: V+ system error", True),
        ("E_STRANGE:", "robot: E_STRANGE move_to: unknown error", True),
        ("E_STRANGE:something new", "robot: E_STRANGE move_to: something new", True),
    ],
)
def test_error_replies_give_the_device_text_or_the_meaning_and_are_logged(reply, text, state_unknown):
    transport = scripted(
        [
            (">", "s0000001:get_state"),
            ("<", STATE_OK),
            (">", "s0000002:move_to:500.000,0.000,300.000,0.000,180.000,0.000"),
            ("<", f"s0000002:error:{reply}"),
        ]
    )

    async def scenario():
        robot = VPlusRobot(transport=transport, ids=sequential_ids("s"))
        await robot.connect()
        with pytest.raises(DeviceError) as info:
            await robot.move_to(Pose(500.0, 0.0, 300.0))
        return robot, info.value

    with captured_logs() as logs:
        robot, err = run(scenario())
    assert str(err) == text and err.device == "robot"
    code = err.code
    warnings = [
        (e["event"], {k: v for k, v in e.items() if k in ("skill", "code", "text", "reason")})
        for e in logs
        if e["log_level"] == "warning"
    ]
    if code.startswith("E_STRANGE"):
        assert ("robot_state_unknown", {"reason": f"unknown error code {code} on move_to"}) in warnings
    else:
        assert (
            "vplus_error_reply",
            {
                "skill": "move_to",
                "code": code,
                "text": reply.split(":", 2 if code.startswith("E_VPLUS") else 1)[-1],
            },
        ) in warnings
        if state_unknown:
            assert ("robot_state_unknown", {"reason": f"{code} during move_to"}) in warnings
    assert robot.known is not state_unknown
    if state_unknown:
        assert robot.last_pose is None


def test_state_fields_at_their_limits():
    s = parse_reply("id1:state:power=1,speed=0").to_state()
    assert s.speed_pct == 0 and s.error_code is None  # no err field: no error, and nothing invented
    assert parse_reply("id1:state:speed=100").to_state().speed_pct == 100
    with pytest.raises(ValueError, match="speed='101' is not an integer 0..100"):
        parse_reply("id1:state:speed=101")


def test_a_pose_outside_is_named_by_its_first_bad_axis():
    env = WorkspaceEnvelope(0.0, 800.0, -400.0, 400.0, 0.0, 600.0)
    assert env.violation(Pose(math.nan, 0.0, 100.0)) == "x_mm = nan is not a finite number"
    assert env.violation(Pose(100.0, 0.0, 100.0, math.inf)) == "yaw_deg = inf is not a finite number"


def test_cli_legacy_motion_takes_the_interlocks_from_the_cell_io_or_the_operator(tmp_path, capsys):
    """The original AdeptServer reports no E-stop or power state: a commissioning motion reads the cell's
    I/O (door, E-stop chain) from --config, or needs the operator's --pendant-checked, and says which."""
    from sim_process import start_simulator

    from sim_adapters.modbus_sim import free_port

    data = yaml.safe_load((REPO / "cells" / "sim-wire.yaml").read_text())
    io_map = tmp_path / "io-map.yaml"
    io_map.write_text(yaml.safe_dump(data["devices"]["io"]["map"]))
    robot_proc, robot = start_simulator("vplus_sim", "--port", "0", "--time-scale", "0", "--legacy")
    io_port = free_port()
    io_proc, _ = start_simulator(
        "modbus_sim", "--quit-on-eof", "--port", str(io_port), "--map", str(io_map), stdin=True
    )
    try:
        data["devices"]["robot"] = {
            "kind": "vplus",
            "host": "127.0.0.1",
            "port": robot["port"],
            "legacy": True,
        }
        data["devices"]["io"]["port"] = io_port
        cfg = tmp_path / "legacy.yaml"
        cfg.write_text(yaml.safe_dump(data, sort_keys=False))
        bare = ["robot", "--host", "127.0.0.1", "--port", str(robot["port"]), "--legacy"]
        assert robot_cli([*bare, "move-to", "450,0,250,0,180,0"]) == 2  # no I/O, no acknowledgement
        assert robot_cli([*bare, "move-to", "450,0,250,0,180,0", "--pendant-checked"]) == 0
        assert "interlocks: the operator's --pendant-checked" in capsys.readouterr().out
        assert robot_cli(["robot", "--config", str(cfg), "move-to", "450,0,260,0,180,0", "--json"]) == 0
        out = json.loads(capsys.readouterr().out)
        assert out["interlocks"].startswith("the cell's I/O") and out["pose"]["z_mm"] == 260.0
        io_proc.stdin.write("door open\n")
        io_proc.stdin.flush()
        io_proc.stdout.readline()
        with captured_logs():
            assert robot_cli(["robot", "--config", str(cfg), "move-to", "450,0,270,0,180,0"]) == 2
        assert control(robot, cmd="status")["executed"]["move_to"] == 2  # the refused one never sent
    finally:
        for proc in (robot_proc, io_proc):
            proc.terminate()
            proc.wait(5)
