"""Fault plans on the wire: each simulator fires its own rows of a plan at its dispatch, through its knobs, and
the real adapters see the device's own error; the steps the wire infers; plans the wire cannot run refused."""

from __future__ import annotations

import asyncio
import json
import subprocess
import sys
import time
from pathlib import Path

import pytest

from adapters.errors import DeviceFault, DeviceTimeout
from adapters.protocols import FeederAction, Pose
from sim_adapters.fault_plan import FaultPlanError, plan_from_dict
from sim_adapters.wire_faults import RobotSteps, WireFaults, check_wire_plan, feeder_steps, io_steps

REPO = Path(__file__).resolve().parents[1]


def _plan(*faults: dict):
    return plan_from_dict({"faults": list(faults)}, "test")


class _Twin:
    """Finished washers and the part sensor, as a served twin answers them."""

    def __init__(self) -> None:
        self.finished = 0
        self.holding = False
        self.dropped: list[str] = []

    def conservation(self) -> dict:
        return {"pallet": self.finished, "reject_bin": 0, "floor": 0}

    def io_inputs(self) -> dict:
        return {"part_present": self.holding, "door_closed": True, "estop_ok": True}

    def drop_held(self, why: str) -> bool:
        self.dropped.append(why)
        self.holding = False
        return True

    def robot_at(self, pose) -> None:
        pass  # where the arm is does not matter to the step inference under test

    def robot_gripper(self, open_, pose) -> None:
        pass  # nor does the gripper


# --------------------------------------------------------------------------------------- inferred steps


def test_the_robot_step_follows_the_grip_and_the_motion_sequence():
    s = RobotSteps()
    seen = [s.motion(False), s.motion(False)]  # appro, moves_to over the washer
    seen += [s.motion(True), s.motion(True)]  # depart with it, to the inspection rig
    seen += [s.motion(True), s.motion(True)]  # appro and moves_to the pallet slot
    seen += [s.motion(False, "depart"), s.motion(False, "appro")]  # after the release; to the next washer
    seen += [s.motion(True), s.motion(True), s.motion(True)]  # the next washer: depart, rig, reject bin drop
    seen += [s.motion(False, "appro")]  # no depart after the bin: the next pick
    assert seen == ["pick", "pick", "pick", "inspect", "palletize", "palletize", "palletize", "pick"] + [
        "pick",
        "inspect",
        "palletize",
        "pick",
    ]


def test_feeder_and_io_steps():
    assert feeder_steps("flip-forward") == ("flip",) and feeder_steps("dispense") == ("feed",)
    assert feeder_steps("init") == ()
    assert io_steps(False) == ("feed", "flip", "identify", "pick") and io_steps(True) == (
        "inspect",
        "palletize",
    )


def test_a_step_trigger_waits_for_its_part_from_the_twin():
    twin = _Twin()
    wf = WireFaults(
        _plan({"device": "feeder", "kind": "servo_error", "trigger": {"at_step": "flip", "part": 2}}),
        "feeder",
        finished=lambda: twin.finished,
    )
    assert wf.command("flip", ("flip",)).once == ()  # part 1
    twin.finished = 1
    assert [f.kind for f in wf.command("flip", ("flip",)).once] == ["servo_error"]
    assert wf.status()["fired"] == 1 and wf.command("flip", ("flip",)).once == ()


def test_a_plan_the_wire_cannot_run_is_refused_naming_the_fault():
    plan = _plan(
        {"device": "robot", "kind": "timeout", "trigger": {"on_command": "move"}},
        {"device": "io", "kind": "killed", "trigger": {"at_step": "pick"}},
    )
    with pytest.raises(FaultPlanError) as info:
        check_wire_plan(plan, "p.yaml")
    assert (
        info.value.where == "p.yaml: faults[1].kind"
        and "io wire simulator cannot produce it" in info.value.message
    )


# ------------------------------------------------------------------------------ simulators and adapters


def test_the_feeder_simulator_fires_a_servo_error_at_the_flip_and_the_adapter_names_m23():
    from adapters.anyfeed import open_feeder
    from sim_adapters.anyfeed_sim import AnyfeedSim

    plan = _plan({"device": "feeder", "kind": "servo_error", "trigger": {"at_step": "flip", "part": 1}})
    with AnyfeedSim(tcp_port=0, time_scale=0.0, faults=WireFaults(plan, "feeder")).start() as sim:

        async def go():
            feeder = open_feeder(sim.tcp_url)
            try:
                await feeder.init()
                await feeder.run(FeederAction.DISPENSE)  # a feed motion: not the plan's step
                with pytest.raises(DeviceFault) as info:
                    await feeder.run(FeederAction.FLIP)
                return info.value
            finally:
                await feeder.close()

        err = asyncio.run(go())
        assert err.code == "m23" and sim.status()["fault_plan"]["fired"] == 1
        assert [c[0] for c in sim.completed] == ["dispense"]


def test_the_robot_simulator_refuses_the_inspection_move_and_drops_a_washer_on_the_twin():
    from adapters.vplus import VPlusRobot
    from sim_adapters.vplus_sim import VPlusSim

    twin = _Twin()
    plan = _plan(
        {"device": "robot", "kind": "unreachable", "trigger": {"at_step": "inspect", "part": 1}},
        {"device": "robot", "kind": "dropped_washer", "trigger": {"at_step": "palletize", "part": 1}},
    )

    async def go():
        sim = VPlusSim(time_scale=0.0, twin=twin, faults=WireFaults(plan, "robot", finished=lambda: 0))
        await sim.start()
        robot = VPlusRobot("127.0.0.1", sim.port)
        try:
            await robot.connect()
            await robot.state()
            await robot.move_to(Pose(300.0, -200.0, 100.0, 0.0, 180.0, 0.0))  # pick: empty gripper
            twin.holding = True
            await robot.move_to(Pose(300.0, -200.0, 200.0, 0.0, 180.0, 0.0))  # the depart with it
            with pytest.raises(DeviceFault) as info:
                await robot.move_to(Pose(-150.0, -450.0, 220.0, 0.0, 180.0, 0.0))  # to the inspection rig
            await robot.state()
            await robot.move_to(Pose(420.0, -80.0, 60.0, 0.0, 180.0, 0.0))  # on to the pallet: it falls
            return info.value, sim.status()["fault_plan"]
        finally:
            await robot.close()
            await sim.stop()

    err, status = asyncio.run(go())
    assert err.code == "E_UNREACHABLE" and status["fired"] == 2
    assert twin.dropped == ["fell off the gripper (fault plan)"]


def test_the_coupler_opens_the_door_for_the_plans_duration_and_answers_exception_11():
    from adapters.modbus_io import ModbusCellIO
    from sim_adapters.modbus_sim import ModbusIOSim, free_port

    plan = _plan(
        {
            "device": "io",
            "kind": "door_open",
            "trigger": {"on_command": "read_inputs", "nth": 2},
            "params": {"duration_s": 0.3},
        },
        {
            "device": "io",
            "kind": "gateway_exception",
            "trigger": {"on_command": "read_inputs", "nth": 5},
            "params": {"duration_s": 0.2},
        },
    )

    async def go():
        port = free_port()
        sim = ModbusIOSim(port=port, faults=WireFaults(plan, "io"))
        await sim.start()
        io = ModbusCellIO("127.0.0.1", port)
        try:
            await io.connect()
            doors = [(await io.read_inputs()).door_closed for _ in range(3)]
            await asyncio.sleep(0.4)
            doors.append((await io.read_inputs()).door_closed)
            errors = []
            for _ in range(2):  # the read it fired on and one while it lasts
                with pytest.raises(
                    DeviceTimeout
                ) as info:  # exception 11: the target behind the gateway is silent
                    await io.read_inputs()
                errors.append(info.value.code)
            return doors, errors
        finally:
            await io.close()
            await sim.stop()

    doors, errors = asyncio.run(go())
    assert doors == [True, False, False, True]
    assert errors == ["modbus:11", "modbus:11"]


def test_a_timeout_on_the_coupler_is_an_unanswered_read():
    from adapters.modbus_io import ModbusCellIO
    from sim_adapters.modbus_sim import ModbusIOSim, free_port

    plan = _plan(
        {
            "device": "io",
            "kind": "timeout",
            "trigger": {"on_command": "read_inputs"},
            "params": {"duration_s": 0.6},
        }
    )

    async def go():
        port = free_port()
        sim = ModbusIOSim(port=port, faults=WireFaults(plan, "io"))
        await sim.start()
        io = ModbusCellIO("127.0.0.1", port, timeout_s=0.3)
        try:
            await io.connect()
            with pytest.raises(DeviceTimeout):
                await io.read_inputs()
            await asyncio.sleep(0.5)
            return (await io.read_inputs()).door_closed
        finally:
            await io.close()
            await sim.stop()

    assert asyncio.run(go()) is True


# ----------------------------------------------------------------------------------------------- the CLI


@pytest.mark.parametrize("cmd", ["serve", "lot"])
def test_a_bad_plan_is_one_line_and_exit_2_before_any_simulator_starts(tmp_path, capsys, cmd):
    from cell.cli import main

    plan = tmp_path / "p.yaml"
    plan.write_text("faults:\n  - {device: robot, kind: melted, trigger: {on_command: move}}\n")
    logs = tmp_path / "logs"
    rc = main(["sim", cmd, "--config", "sim-wire", "--faults", str(plan), "--log-dir", str(logs)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1, err
    assert "faults[0].kind" in err[0] and "'melted'" in err[0]
    assert not logs.exists()  # nothing started, nothing written


def test_each_simulator_process_gets_the_plan():
    from cell.config import load_config
    from cell.sim.wire_cell import child_specs

    cfg, _ = load_config("sim-wire")
    specs = child_specs(
        cfg,
        twin_socket="/x.sock",
        time_scale=0.0,
        seed=1,
        io_map_path="m.yaml",
        feeder_size_px=(1024, 768),
        faults="/plans/p.yaml",
    )
    assert [s.args[-2:] for s in specs] == [("--faults", "/plans/p.yaml")] * 5


# ------------------------------------------------------------------------------------- the wire subset


@pytest.mark.slow  # ~30 s: 6 rows (every device at least once), fresh simulator processes each
def test_a_sampled_wire_subset_of_the_matrix_passes():
    from test_sim_wire import _platform_problem  # Aravis and a private network namespace

    problem = _platform_problem()
    if problem:
        pytest.skip(f"wire-level cell cannot run here: {problem}")
    t0 = time.perf_counter()
    out = subprocess.run(
        [sys.executable, "-m", "cell", "faults", "matrix", "--wire", "--sample", "6", "--json"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=900,
    )
    d = json.loads(out.stdout.strip().splitlines()[-1])
    failed = [(r["row"], r["reasons"]) for r in d["results"] if not r["pass"]]
    print(f"wire subset: {d['rows']} rows, {d['pass_pct']} % pass, {time.perf_counter() - t0:.1f} s")
    assert d["wire"] and d["rows"] == 6 and failed == [], failed
    assert {r["row"].split("/")[0] for r in d["results"]} == {
        "feeder",
        "robot",
        "feeder_camera",
        "inspection_camera",
        "io",
    }
