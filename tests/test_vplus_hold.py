"""A Hold from the HMI during a long move stops the arm mid-path: the simulated cell with cellserver.V2 run by
the V+ interpreter as its robot (the real V+ driver over TCP), the command through the hub the HMI and the
PLC use. The interpreted controller reports the stop short of the target; the lot then resumes and the twin
and the trace agree."""

from __future__ import annotations

import asyncio
import math

import pytest
from test_cell_cycle import cell_files, check_books, run, session, until  # noqa: F401 (fixture)

from adapters.vplus import VPlusRobot, VPlusTimeouts
from cell import assemble
from cell.core.packml import Command, State
from cell.ports.hub import Hub
from sim_adapters.vplus_vm import VPlusVM


@pytest.mark.slow  # a short lot with real-time motions
def test_a_hold_from_the_hmi_stops_a_long_move_mid_path(cell_files, tmp_path, monkeypatch):  # noqa: F811
    cfg = cell_files[0]
    vms: list[VPlusVM] = []
    build_sim_cell = assemble.build_sim_cell

    def with_interpreted_robot(*args, **kwargs):
        # the cell's robot is the V+ driver talking to the interpreted cellserver.V2, which moves the same twin
        cell = build_sim_cell(*args, **kwargs)
        vm = VPlusVM(time_scale=1.0, v_mm_s=300.0, twin=cell.twin, home_pose=cfg.pose("safe").as_tuple())
        vm.start_thread()
        vms.append(vm)
        cell.devices.robot = VPlusRobot("127.0.0.1", vm.port, timeouts=VPlusTimeouts(break_margin_s=5.0))
        return cell

    monkeypatch.setattr(assemble, "build_sim_cell", with_interpreted_robot)
    s = session(cell_files, tmp_path, 3)
    (vm,) = vms
    seen: dict = {}

    async def scenario(c):
        hub = Hub(c)
        # a long motion: the arm is on its way
        await until(
            c,
            lambda c: c.state == State.EXECUTE and vm.robot.seg is not None and vm.robot.seg.duration_s > 0.8,
        )
        seg = vm.robot.seg
        await asyncio.sleep(0.3)
        assert await hub.command(Command.HOLD, "hmi:operator") is None
        await until(c, lambda c: c.state == State.HELD, timeout_s=10)
        seen["target"], seen["stops"], seen["alarms"] = seg.target, list(vm.robot.stops), list(c.alarms)
        vm.robot.v_mm_s = 1e5  # the rest of the lot at full speed
        assert await hub.command(Command.UNHOLD, "hmi:operator") is None

    try:
        assert run(s, scenario, timeout_s=90.0) == State.COMPLETE
    finally:
        vm.stop_thread()
    target, (stop,) = seen["target"], seen["stops"]
    short_mm = math.dist(target[:3], stop[:3])
    print(f"held {short_mm:.0f} mm short of the target {target[:3]}, at {stop[:3]}")
    assert short_mm > 20.0  # stopped mid-path, not at the end of the motion
    assert seen["alarms"] == []  # the halt is the operator's Hold, not a device fault
    books, parts = check_books(s)
    assert len(parts) == 3 and books["floor"] == 0
