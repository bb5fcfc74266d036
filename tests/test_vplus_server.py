"""cellserver.V2, the V+ simulator and the adapter agree: the program text is held to the corrected V+
semantics and to the adapter's skill table; the simulator models the same semantics with its own table."""

from __future__ import annotations

import asyncio
import contextlib
import re
import socket
import struct
from pathlib import Path

import pytest

import adapters.vplus as adapter
import sim_adapters.vplus_sim as sim_tables
from sim_adapters.vplus_arm import ReachBox
from sim_adapters.vplus_sim import VPlusSim

PROGRAM = (Path(__file__).resolve().parents[1] / "adapters" / "vplus" / "cellserver.V2").read_text()
CODE = "\n".join(line.split(";", 1)[0] for line in PROGRAM.splitlines())  # comments stripped


def _program(name: str) -> str:
    m = re.search(rf"^\.PROGRAM {name}\(.*?^\.END", CODE, re.S | re.M)
    assert m, f"no program {name} in cellserver.V2"
    return m.group(0)


def _program_skills() -> dict[str, int]:
    names = dict(re.findall(r'\$cs\.skill\[(\d+)\] = "(\w+)"', CODE))
    nargs = dict(re.findall(r"cs\.nargs\[(\d+)\] = (\d+)", CODE))
    return {names[i]: int(nargs[i]) for i in names}


# ---------------------------------------------------------------------------------- the program text


def test_the_programs_skill_table_is_the_adapters():
    assert _program_skills() == adapter.SKILL_ARGS
    assert f"cs.nskills = {len(adapter.SKILL_ARGS)}" in CODE


def test_the_simulators_table_is_its_own_and_matches_the_adapter():
    assert sim_tables.SKILL_ARGS is not adapter.SKILL_ARGS
    assert sim_tables.SKILL_ARGS == adapter.SKILL_ARGS
    assert sim_tables.LEGACY_SKILLS == adapter.LEGACY_SKILLS
    assert sim_tables.MOTION_SKILLS == adapter.MOTION_SKILLS
    source = Path(sim_tables.__file__).read_text()
    assert not re.search(r"from adapters\.vplus import[^\n]*(SKILL|LEGACY|MOTION)", source)


def test_dispatch_numbers_follow_the_table():
    names = {int(i): n for i, n in re.findall(r'\$cs\.skill\[(\d+)\] = "(\w+)"', CODE)}
    assert names[18] == "get_state" and names[19] == "reset"  # the pending error skips these two
    assert "(k <> 18) AND (k <> 19)" in _program("cs_dispatch")


def test_no_kawasaki_jhere_joints_are_read_with_here_and_decompose():
    assert "JHERE" not in PROGRAM
    joint = _program("cs_joint")
    assert "HERE #cs.jnow" in joint and "DECOMPOSE j[] = #cs.jnow" in joint


def test_motion_is_gated_on_power_and_program_control_not_on_the_stop_reason():
    can_move = _program("cs_can_move")
    assert "SWITCH(POWER)" in can_move and "STATE(1)" in can_move and "cs.st.comp" in can_move
    assert "STATE(2)" not in can_move
    # E-stop is reported only while power is off with an E-stop stop reason
    stop = _program("cs_stop_code")
    assert "NOT SWITCH(POWER)" in stop and "STATE(2) == 7" in stop
    assert "CALL cs_stop_code" in _program("cs_state") and "CALL cs_stop_code" in _program("cs_trap")
    assert "STATE(2) == 1" in _program("cs_state") and "STATE(9)" not in CODE


def test_an_idle_trap_is_latched_and_answered_to_the_next_request():
    trap = _program("cs_trap")
    assert "$cs.pend.err = $code" in trap and "cs.inmotion" in trap
    dispatch = _program("cs_dispatch")
    assert dispatch.index("$cs.pend.err") < dispatch.index("CASE k OF")
    assert '$cs.pend.err = ""' in dispatch  # reset clears it, answering it clears it
    loop = _program("cs_loop")
    assert loop.index('$input = ""') < loop.index("READ (lun, handle, mode) $input")
    # a READ cut short by a trap is not a failed server socket (the loop would drop every client)
    assert "cs.trapped = TRUE" in trap and loop.index("IF cs.trapped") < loop.index("RETURN")


def test_a_clients_error_frees_that_handle_only():
    loop = _program("cs_loop")
    error_branch = loop[loop.index("ANY") :]
    assert "CALL cs_free(lun, handle)" in error_branch
    assert error_branch.index("IF handle >= 0") < error_branch.index("RETURN")
    assert "$cs.pend[handle]" not in CODE  # lines are kept per slot, not indexed by raw handles
    assert "FCMND (lun, 600) $INTB(h)" in _program("cs_free")


def test_no_client_address_check_and_targets_in_the_workspace_box():
    # FCMND 611 (a peer's address) has no public source and its reply was read as "the next event of any
    # client": the check is gone, the cell network is the boundary (adapters/vplus/README.md)
    assert "FCMND (lun, 611)" not in CODE and "$cs.client" not in CODE
    cartesian = _program("cs_cartesian")
    assert cartesian.index("CALL cs_in_box") < cartesian.index("INRANGE") < cartesian.index("MOVE")
    assert "IF NOT cs.joint.ok" in _program("cs_joint") and "cs.joint.ok = FALSE" in CODE


def test_timestamps_are_double_precision():
    assert "GLOBAL DOUBLE cs.t0, cs.t.recv" in CODE
    for name in ("cs_on_recv", "cs_done", "cs_joints"):
        assert "AUTO DOUBLE t." in _program(name), name


# ----------------------------------------------------------------------------- the simulator's semantics


async def _client(sim: VPlusSim):
    reader, writer = await asyncio.open_connection("127.0.0.1", sim.port)
    n = 0

    async def ask(line: str) -> str:
        nonlocal n
        n += 1
        writer.write(f"r{n}:{line}\r\n".encode())
        await writer.drain()
        return (await asyncio.wait_for(reader.readline(), 5)).decode().strip()

    return ask, writer


def test_an_estop_between_done_and_break_answers_the_break_with_the_error():
    async def go():
        sim = VPlusSim(time_scale=1.0, v_mm_s=50.0)
        await sim.start()
        try:
            ask, writer = await _client(sim)
            assert ":done:" in await ask("move_to:400,0,600,0,180,0")  # started; 300 mm at 50 mm/s
            sim.set_estop(True)  # no request is executing: the trap runs idle
            sim.set_estop(False)
            sim.set_power(True)
            assert (await ask("break")).endswith(":error:E_ESTOP:trapped while idle E_ESTOP; not executed")
            assert ":done:" in await ask("move_to:400,0,300,0,180,0")  # answered once, then gone
            assert ":done:" in await ask("break")
            writer.close()
        finally:
            await sim.stop()

    asyncio.run(go())


def test_estop_is_reported_only_while_it_holds_and_power_back_on_moves():
    async def go():
        sim = VPlusSim(time_scale=0.0)
        await sim.start()
        try:
            ask, writer = await _client(sim)
            sim.set_estop(True)
            assert "estop=1" in await ask("get_state")
            assert ":error:E_ESTOP:" in await ask("move_to:400,0,300,0,180,0")
            sim.set_estop(False)
            state = await ask("get_state")
            assert "estop=0" in state and "power=0" in state
            assert ":error:E_POWER_OFF:" in await ask("move_to:400,0,300,0,180,0")
            sim.set_power(True)
            assert ":done:" in await ask("move_to:400,0,300,0,180,0")
            assert ":done:" in await ask("break")
            writer.close()
        finally:
            await sim.stop()

    asyncio.run(go())


def test_one_clients_reset_leaves_the_other_connected():
    async def go():
        sim = VPlusSim(time_scale=0.0)
        await sim.start()
        try:
            ask_a, writer_a = await _client(sim)
            ask_b, writer_b = await _client(sim)
            assert ":done:" in await ask_a("get_pose")
            sock = writer_b.get_extra_info("socket")
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
            writer_b.transport.abort()  # RST: the client vanished
            await asyncio.sleep(0.05)
            assert ":done:" in await ask_a("get_pose")
            ask_c, writer_c = await _client(sim)  # and the server still accepts
            assert ":state:" in await ask_c("get_state")
            writer_a.close()
            writer_c.close()
        finally:
            await sim.stop()

    asyncio.run(go())


def test_a_client_from_another_address_is_closed_unanswered():
    async def go():
        sim = VPlusSim(time_scale=0.0, allowed_clients=("192.0.2.1",))
        await sim.start()
        try:
            reader, writer = await asyncio.open_connection("127.0.0.1", sim.port)
            writer.write(b"r1:move_to:400,0,300,0,180,0\r\n")
            await writer.drain()
            # closed while our request was unread: a reset, no reply either way
            with contextlib.suppress(ConnectionResetError):
                assert await asyncio.wait_for(reader.read(), 5) == b""
            assert sim.refused_clients == 1 and sim.received == []
        finally:
            await sim.stop()

    asyncio.run(go())


@pytest.mark.parametrize("skill", ["move_joints:0,-90,180,0,90,0", "move_rel_joints:1,0,0,0,0,0", "movehome"])
def test_joint_moves_are_off_unless_enabled(skill):
    async def go():
        sim = VPlusSim(time_scale=0.0)
        await sim.start()
        try:
            ask, writer = await _client(sim)
            assert ":error:E_UNREACHABLE:joint moves are off" in await ask(skill)
            sim.joint_moves = True
            assert ":done:" in await ask(skill)
            writer.close()
        finally:
            await sim.stop()

    asyncio.run(go())


def test_targets_outside_the_workspace_box_are_refused_relative_ones_too():
    async def go():
        sim = VPlusSim(time_scale=0.0, reach=ReachBox(0, 600, -300, 300, 0, 700))
        await sim.start()
        try:
            ask, writer = await _client(sim)
            assert ":error:E_UNREACHABLE:outside the cell workspace box" in await ask(
                "move_rel_world:0,0,500,0,0,0"
            )
            assert sim.executed["move_rel_world"] == 1 and sim.pose == sim.home_pose
            writer.close()
        finally:
            await sim.stop()

    asyncio.run(go())
