"""cellserver.V2 run in the V+ interpreter (sim_adapters.vplus_vm): the parser takes the shipped module
unmodified, and each day-one fault of the program of d2e7f4b (tests/data/cellserver_d2e7f4b.V2, kept only as
test data) fails its test while the shipped program passes it.

The d2e7f4b program refuses every client unless its site parameters name the client's address and FCMND 611
answers as it assumed; the tests that isolate one fault give it those site edits (and STATE(1) 7), the way a
commissioning engineer would, so that each fails for its own reason.
"""

from __future__ import annotations

import asyncio
import contextlib
import socket
import time
from pathlib import Path

import pytest

from adapters.errors import DeviceFault, Disconnected, ProtocolError
from adapters.protocols import Pose
from adapters.vplus import VPlusRobot, VPlusTimeouts, parse_reply
from sim_adapters import vplus_model
from sim_adapters.vplus_lang import VPlusSyntaxError, parse_module
from sim_adapters.vplus_vm import DEFAULT_PROGRAM, Task, TaskStopped, VPlusVM

REPO = Path(__file__).resolve().parents[1]
SHIPPED = DEFAULT_PROGRAM.read_text()
OLD = (Path(__file__).resolve().parent / "data" / "cellserver_d2e7f4b.V2").read_text()
# commissioning edits of the old program: the cell PC's address; the STATE(1) fix, to isolate other faults
OLD_SITE = OLD.replace('"192.0.2.1"', '"127.0.0.1"')
OLD_SITE7 = OLD_SITE.replace("cs.st.comp = 4", "cs.st.comp = 7")
FAST = VPlusTimeouts(command_s=1.0, connect_s=1.0, break_margin_s=2.0)
DAY_ONE = pytest.mark.xfail(strict=True, reason="a day-one fault of the d2e7f4b program")


def run(coro, timeout_s: float = 20.0):
    async def bounded():
        return await asyncio.wait_for(coro, timeout_s)

    return asyncio.run(bounded())


@contextlib.asynccontextmanager
async def controller(program: str, **kw):
    vm = VPlusVM(program=program, peer_fcmnd=program is not SHIPPED, **kw)
    await vm.start()
    try:
        yield vm
    finally:
        await vm.stop()


class Line:
    """A raw client: one request line, one reply line."""

    def __init__(self, port: int) -> None:
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=3)
        self.file = self.sock.makefile("rb")

    def ask(self, line: str, timeout_s: float = 3.0) -> str:
        self.sock.settimeout(timeout_s)
        self.sock.sendall(line.encode() + b"\r\n")
        return self.file.readline().decode().strip()

    def close(self) -> None:
        self.file.close()
        self.sock.close()


# ------------------------------------------------------------------------------------------- the language


def test_the_shipped_module_parses_unmodified_and_so_does_d2e7f4b():
    for text in (SHIPPED, OLD):
        module = parse_module(text)
        assert {"cellserver", "cs_config", "cs_loop", "cs_dispatch", "cs_trap"} <= set(module.programs)


@pytest.mark.parametrize(
    ("line", "message"),
    [
        ("    JMOVE #p", "line 3: statement 'JMOVE' is outside the interpreted V+ subset"),
        ("    x = FOO(1)", "line 3: function FOO is outside the interpreted V+ subset"),
        ("    CALLS $name()", "line 3: statement 'CALLS' is outside the interpreted V+ subset"),
    ],
)
def test_a_statement_outside_the_subset_is_an_error_naming_its_line(line, message):
    with pytest.raises(VPlusSyntaxError) as info:
        parse_module(f".PROGRAM p()\n; a comment\n{line}\n.END\n")
    assert str(info.value) == message


def test_the_model_table_cites_a_source_or_says_unverified():
    assert all(r.behaviour and r.item for r in vplus_model.CONTROLLER_MODEL)
    unverified = {r.item for r in vplus_model.unverified_rows()}
    assert "FCMND (lun, 611)" in unverified and "STATE(1)" not in unverified
    readme = (REPO / "README.md").read_text()
    checklist = readme.split("<!-- controller-checklist -->")[1].split("<!-- /controller-checklist -->")[0]
    listed = {line.split("`")[1] for line in checklist.splitlines() if line.startswith("| `")}
    assert listed == unverified  # the README's controller checklist lists exactly these rows


# --------------------------------------------------------------------------------------- day-one faults


@pytest.mark.parametrize(
    "program", [SHIPPED, pytest.param(OLD_SITE, marks=DAY_ONE)], ids=["shipped", "d2e7f4b"]
)
def test_the_robot_moves_under_program_control(program):
    async def go():
        async with controller(program, time_scale=0.0) as vm:
            robot = VPlusRobot("127.0.0.1", vm.port, timeouts=FAST)
            await robot.connect()
            state = await robot.state()
            assert state.power_on  # STATE(1) is 7 under program control
            assert await robot.move_to(Pose(450.0, 0.0, 250.0)) == Pose(450.0, 0.0, 250.0)
            await robot.close()

    run(go())


@pytest.mark.parametrize(
    "program", [SHIPPED, pytest.param(OLD_SITE7, marks=DAY_ONE)], ids=["shipped", "d2e7f4b"]
)
def test_half_open_connections_do_not_keep_the_slots(program):
    async def go():
        async with controller(program, time_scale=0.0) as vm:
            # four clients that went away without a FIN (a PC crash, a pulled cable): open and silent
            ghosts = [socket.create_connection(("127.0.0.1", vm.port)) for _ in range(4)]
            await asyncio.sleep(0.1)
            try:
                robot = VPlusRobot("127.0.0.1", vm.port, timeouts=FAST)
                await robot.connect()
                assert (await robot.state()).known
                await robot.close()
            finally:
                for g in ghosts:
                    g.close()

    run(go())


def test_a_slot_silent_for_the_idle_time_is_freed():
    program = SHIPPED.replace("cs.idle.s = 600 ", "cs.idle.s = 0.3 ")  # the site parameter, shortened
    assert program != SHIPPED

    async def go():
        async with controller(program, time_scale=0.0) as vm:
            ghost = socket.create_connection(("127.0.0.1", vm.port))
            ghost.settimeout(3)
            await asyncio.sleep(0.5)
            c = await asyncio.to_thread(Line, vm.port)  # any event lets the loop look at the slots
            try:
                assert ":state:" in await asyncio.to_thread(c.ask, "i1:get_state")
                assert await asyncio.to_thread(ghost.recv, 16) == b""  # closed by the server
                assert any("idle, closed" in ln for ln in vm.console)
            finally:
                c.close()
                ghost.close()

    run(go())


@pytest.mark.parametrize(
    "program", [SHIPPED, pytest.param(OLD_SITE7, marks=DAY_ONE)], ids=["shipped", "d2e7f4b"]
)
def test_a_stop_brakes_a_running_motion_short_of_its_target(program):
    async def go():
        async with controller(program, time_scale=1.0, v_mm_s=250.0) as vm:
            robot = VPlusRobot("127.0.0.1", vm.port, timeouts=FAST)
            await robot.connect()
            await robot.set_speed(100)
            move = asyncio.ensure_future(robot.move_to(Pose(400.0, 0.0, 690.0)))  # 1.6 s
            await asyncio.sleep(0.3)
            t = time.monotonic()
            stopped = await robot.halt()
            assert time.monotonic() - t < 0.5  # at once, not at the end of the motion
            with pytest.raises(DeviceFault) as info:
                await move
            assert info.value.code == "E_STOPPED"
            assert stopped is not None and 300.0 < stopped.z_mm < 690.0
            assert vm.pose[2] == pytest.approx(stopped.z_mm, abs=0.01) and not vm.robot.moving
            assert (await robot.pose()).z_mm == pytest.approx(stopped.z_mm, abs=0.01)
            await robot.close()

    run(go())


@pytest.mark.parametrize(
    "program", [SHIPPED, pytest.param(OLD_SITE7, marks=DAY_ONE)], ids=["shipped", "d2e7f4b"]
)
def test_a_second_motion_while_one_runs_is_refused_busy(program):
    async def go():
        async with controller(program, time_scale=1.0, v_mm_s=250.0) as vm:
            c = await asyncio.to_thread(Line, vm.port)
            try:
                assert ":done:" in await asyncio.to_thread(c.ask, "m1:set_speed:100")
                assert ":done:" in await asyncio.to_thread(c.ask, "m2:move_to:400,0,690,0,180,0")
                t = time.monotonic()
                reply = await asyncio.to_thread(c.ask, "m3:move_to:450,0,300,0,180,0")
                assert reply.startswith("m3:error:E_BUSY:") and time.monotonic() - t < 0.5
                assert [k for k, _ in vm.motions] == ["MOVE"]
            finally:
                c.close()

    run(go())


@pytest.mark.parametrize(
    "program", [SHIPPED, pytest.param(OLD_SITE7, marks=DAY_ONE)], ids=["shipped", "d2e7f4b"]
)
def test_an_estop_while_idle_keeps_the_clients_connected(program):
    async def go():
        async with controller(program, time_scale=0.0) as vm:
            robot = VPlusRobot("127.0.0.1", vm.port, timeouts=FAST)
            await robot.connect()
            await asyncio.to_thread(vm.set_estop, True)
            await asyncio.sleep(0.05)
            state = await robot.state()  # on the same connection: no reconnect
            assert state.estop and not state.power_on
            # the server LUN was not closed and reopened: one connection, no READ error
            assert not any("READ error" in ln or "client 2" in ln for ln in vm.console)
            await robot.close()

    run(go())


@pytest.mark.parametrize(
    "program", [SHIPPED, pytest.param(OLD_SITE7, marks=DAY_ONE)], ids=["shipped", "d2e7f4b"]
)
def test_the_program_sets_its_tool(program):
    """A tool left on the controller from teaching moves the real flange somewhere else than the cell asked."""

    async def go():
        async with controller(program, time_scale=0.0, initial_tool=(0.0, 0.0, 100.0, 0.0, 0.0, 0.0)) as vm:
            robot = VPlusRobot("127.0.0.1", vm.port, timeouts=FAST)
            await robot.connect()
            target = Pose(450.0, 0.0, 250.0)
            await robot.move_to(target)
            assert vm.pose == pytest.approx(target.as_tuple())  # the twin's arm is where the cell said
            await robot.close()

    run(go())


@pytest.mark.parametrize(
    "program", [SHIPPED, pytest.param(OLD_SITE7, marks=DAY_ONE)], ids=["shipped", "d2e7f4b"]
)
def test_the_gripper_reply_waits_for_the_fingers(program):
    async def go():
        async with controller(program, time_scale=1.0) as vm:
            c = await asyncio.to_thread(Line, vm.port)
            try:
                t = time.monotonic()
                assert ":done:" in await asyncio.to_thread(c.ask, "g1:gripper_close")
                assert time.monotonic() - t >= 0.2  # cs.grip.s
            finally:
                c.close()

    run(go())


def test_the_finger_sensor_is_reported_in_the_reply():
    program = SHIPPED.replace("cs.sig.grip = 0 ", "cs.sig.grip = 1001 ")
    assert program != SHIPPED

    async def go():
        async with controller(program, time_scale=0.0) as vm:
            c = await asyncio.to_thread(Line, vm.port)
            try:
                reply = await asyncio.to_thread(c.ask, "g1:gripper_close")
                assert reply == "g1:error:E_GRIPPER:finger sensor off after the dwell"
                await asyncio.to_thread(vm.set_input, 1001, True)
                assert ":done:" in await asyncio.to_thread(c.ask, "g2:gripper_open")
            finally:
                c.close()

    run(go())


@pytest.mark.parametrize(
    "program", [SHIPPED, pytest.param(OLD_SITE7, marks=DAY_ONE)], ids=["shipped", "d2e7f4b"]
)
def test_a_field_that_is_not_a_number_is_refused(program):
    async def go():
        async with controller(program, time_scale=0.0) as vm:
            c = await asyncio.to_thread(Line, vm.port)
            try:
                reply = await asyncio.to_thread(c.ask, "n1:move_rel_world:1x,0,0,0,0,0")
                assert reply.startswith("n1:error:E_BAD_ARGS:")  # VAL("1x") would be 1 and the arm moves
                reply = await asyncio.to_thread(c.ask, "n2:move_rel_world:1,,0,0,0,0")
                assert reply.startswith("n2:error:E_BAD_ARGS:")
                assert vm.motions == []
            finally:
                c.close()

    run(go())


@pytest.mark.parametrize(
    "program", [SHIPPED, pytest.param(OLD_SITE7, marks=DAY_ONE)], ids=["shipped", "d2e7f4b"]
)
def test_a_reply_never_passes_the_string_limit(program):
    async def go():
        async with controller(program, time_scale=0.0) as vm:
            c = await asyncio.to_thread(Line, vm.port)
            try:
                reply = await asyncio.to_thread(c.ask, "u1:" + "x" * 115, 1.0)
                assert reply.startswith("u1:error:E_UNKNOWN_CMD:unknown skill xxx")
                assert len(reply) < 120
            finally:
                c.close()

    run(go())


@pytest.mark.parametrize(
    "program", [SHIPPED, pytest.param(OLD_SITE7, marks=DAY_ONE)], ids=["shipped", "d2e7f4b"]
)
def test_a_straight_path_is_checked_along_its_length(program):
    """An arm left above the box (z 750 > cs.ws.zmax 700): a straight line to a target inside still crosses
    the outside; the box is convex, so both ends inside is the whole path inside."""

    async def go():
        async with controller(program, time_scale=0.0, home_pose=(400.0, 0.0, 750.0, 0.0, 180.0, 0.0)) as vm:
            c = await asyncio.to_thread(Line, vm.port)
            try:
                reply = await asyncio.to_thread(c.ask, "s1:moves_to:400,0,300,0,180,0")
                assert reply == "s1:error:E_UNREACHABLE:straight path starts outside the box"
                assert vm.motions == []
            finally:
                c.close()

    run(go())


def test_errors_are_classified_by_number_not_by_text():
    trap = SHIPPED[SHIPPED.index(".PROGRAM cs_trap(") :]
    trap = trap[: trap.index(".END")]
    assert "POS($text" not in trap and "code == cs.reach[i]" in trap
    assert "POS($text" in OLD[OLD.index(".PROGRAM cs_trap(") :]


# ------------------------------------------------------------------------------------ the controller model


def test_today_s_program_refuses_every_client_when_fcmnd_611_is_not_what_it_assumed():
    async def go():
        vm = VPlusVM(program=OLD_SITE, time_scale=0.0)  # FCMND 611 as the model has it: refused
        await vm.start()
        try:
            robot = VPlusRobot("127.0.0.1", vm.port, timeouts=FAST)
            with pytest.raises((Disconnected, ProtocolError)):
                await robot.connect()
            assert any("refused client" in ln for ln in vm.console)
        finally:
            await vm.stop()

    run(go())


def test_a_monitor_speed_slows_every_motion_and_get_state_reports_it():
    async def go():
        async with controller(SHIPPED, time_scale=1.0, v_mm_s=1000.0) as vm:
            robot = VPlusRobot(
                "127.0.0.1", vm.port, timeouts=VPlusTimeouts(command_s=1.0, break_margin_s=0.3)
            )
            await robot.connect()
            await robot.set_speed(100)
            await asyncio.to_thread(vm.set_monitor_speed, 10)
            await robot.state()
            assert robot.monitor_speed_pct == 10
            t = time.monotonic()
            # 100 mm at 10 % of 1000 mm/s: 1 s; at 100 % monitor speed the budget would be 0.4 + 0.3 s
            await robot.move_to(Pose(400.0, 0.0, 400.0))
            assert time.monotonic() - t >= 0.9
            await robot.close()

    run(go())


def test_a_task_without_an_error_reaction_stops_and_goes_silent():
    program = ".PROGRAM main()\n    ATTACH ()\n    MOVE TRANS(5000, 0, 0, 0, 180, 0)\n.END\n"
    vm = VPlusVM(program=program, main="main", time_scale=0.0)
    task = Task(vm.module, vm)
    vm.task = task
    with pytest.raises(TaskStopped, match="line 3: -1010"):
        task.run("main")
    vm.device.close()


def test_replies_parse_with_the_adapter_grammar():
    async def go():
        async with controller(SHIPPED, time_scale=0.0) as vm:
            c = await asyncio.to_thread(Line, vm.port)
            try:
                for line in ("s1:get_state", "s2:get_pose", "s3:get_joints", "s4:stop", "s5:break"):
                    parse_reply(await asyncio.to_thread(c.ask, line))
            finally:
                c.close()

    run(go())


def test_the_wire_cell_can_take_the_interpreter_as_its_robot():
    from cell.config import load_config
    from cell.sim.wire_cell import child_specs

    cfg, _ = load_config("sim-wire")
    kw = {
        "twin_socket": "/x.sock",
        "time_scale": 0.0,
        "seed": 1,
        "io_map_path": "/m",
        "feeder_size_px": (8, 8),
    }
    assert {s.name: s.module for s in child_specs(cfg, **kw)}["robot"] == "sim_adapters.vplus_sim"
    cfg = cfg.model_copy(
        update={"simulation": cfg.simulation.model_copy(update={"robot_server": "interpreter"})}
    )
    (robot,) = [s for s in child_specs(cfg, **kw) if s.name == "robot"]
    assert robot.module == "sim_adapters.vplus_vm" and robot.knobs == "tcp"


def test_the_interpreter_process_prints_a_ready_line_and_takes_knobs():
    from sim_process import start_simulator

    from sim_adapters.control_channel import send_control

    proc, ready = start_simulator("vplus_vm", "--port", "0", "--time-scale", "0")
    try:
        assert ready["ready"] and ready["interpreter"] and ready["port"] > 0
        c = Line(ready["port"])
        try:
            assert c.ask("p1:get_state").startswith("p1:state:power=1,")
            status = send_control(
                ready["control_port"], ready["control_token"], {"cmd": "estop"}, timeout_s=2
            )
            assert status["ok"] and status["estop"]
            assert c.ask("p2:get_state").startswith("p2:state:power=0,estop=1,")
        finally:
            c.close()
    finally:
        proc.terminate()
        proc.wait(5)
