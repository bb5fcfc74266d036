"""Interlocks: the table and its pure decisions, the monitor and the motion guard over in-process simulated
devices, lots with the door opened / the E-stop pressed mid-lot (in-process and over the wire)."""

from __future__ import annotations

import asyncio
import dataclasses
import json
import sqlite3
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path
from types import SimpleNamespace

import pytest
import yaml
from log_capture import captured_logs
from test_cell_cycle import check_books, clear_reset_start, run, send, session, until

from adapters.errors import DeviceFault
from adapters.protocols import FeederAction, IOInputs, Pose, RobotState
from cell import assemble
from cell.cli import main
from cell.config import load_config
from cell.core.interlocks import (
    DEFAULT_TABLE,
    EVENT_SOURCES,
    MOTION_READ_MAX_AGE_S,
    STOPPED_CODE,
    InterlockOpen,
    InterlockSettings,
    Reaction,
    Response,
    Snapshot,
    command_refusal,
    evaluate,
    format_table,
    io_values,
    may_move,
    motion_read_ages,
    motion_refusal,
    respond,
    robot_values,
    trip_for_fault,
)
from cell.core.packml import Command, CommandRefused, PackMLMachine, State
from cell.errors import ConfigError
from cell.interlock_monitor import InterlockMonitor, InterlockSupervisor, feeder_guard, input_tap, robot_guard
from cell.plan import plan_for_cell
from cell.ports.snapshot import snapshot
from cell.recipe import load_recipe

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def cell_files():
    cfg, path = load_config("sim")
    return cfg, path, load_recipe("ka-real")


SAFE_IO = IOInputs(part_present=False, door_closed=True, estop_ok=True)
SAFE_ROBOT = RobotState(True, power_on=True, estop=False)


def snap(io: IOInputs = SAFE_IO, robot: RobotState = SAFE_ROBOT) -> Snapshot:
    return Snapshot().with_group("io", io_values(io), 1.0).with_group("robot", robot_values(robot), 1.0)


def names(trips) -> list[str]:
    return [t.name for t in trips]


# ------------------------------------------------------------------------------------------ the table, pure


def test_safe_inputs_open_nothing_and_each_unsafe_input_opens_its_row():
    assert evaluate(snap(), DEFAULT_TABLE) == [] and may_move(snap(), DEFAULT_TABLE)
    door = snap(IOInputs(False, door_closed=False, estop_ok=True))
    assert names(evaluate(door, DEFAULT_TABLE)) == ["door"]
    assert "io.door_closed = false" in motion_refusal(door, DEFAULT_TABLE)
    chain = snap(IOInputs(False, door_closed=True, estop_ok=False))
    assert names(evaluate(chain, DEFAULT_TABLE)) == ["estop"]
    robot = snap(robot=RobotState(True, power_on=False, estop=True))
    assert names(evaluate(robot, DEFAULT_TABLE)) == ["robot_estop", "robot_power"]
    # a robot that cannot tell its state is not safe to move
    unknown = snap(robot=RobotState(False))
    assert [(t.name, t.value) for t in evaluate(unknown, DEFAULT_TABLE)] == [
        ("robot_estop", None),
        ("robot_power", None),
    ]
    # inputs never read: no motion either
    only_io = Snapshot().with_group("io", io_values(SAFE_IO), 1.0)
    assert "not read yet: robot.estop, robot.power_on" in motion_refusal(only_io, DEFAULT_TABLE)


def test_commands_that_lead_to_motion_are_refused_while_open():
    door = evaluate(snap(IOInputs(False, door_closed=False, estop_ok=True)), DEFAULT_TABLE)
    assert "Unhold refused: interlock door open" in command_refusal(Command.UNHOLD, door)
    for cmd in (Command.RESET, Command.START, Command.UNSUSPEND, Command.CLEAR):
        assert command_refusal(cmd, door) is not None
    for cmd in (Command.STOP, Command.ABORT, Command.HOLD, Command.SUSPEND):
        assert command_refusal(cmd, door) is None
    assert command_refusal(Command.UNHOLD, []) is None


@pytest.mark.parametrize(
    "state,event",
    [
        (State.EXECUTE, "hold"),
        (State.SUSPENDED, "hold"),  # a starved cell holds too (the event row of the suspend family)
        (State.SUSPENDING, "hold"),
        (
            State.STOPPING,
            "abort",
        ),  # cannot hold while finishing the washer: nothing is reported done half-way
        (State.COMPLETING, "abort"),
        (State.RESETTING, "abort"),
        (State.STARTING, None),  # no motion there: the first motion in Execute holds
        (State.HELD, None),  # at rest the operator may open the door; Unhold is refused instead
        (State.IDLE, None),
        (State.ABORTED, None),
    ],
)
def test_door_reaction_by_state(state, event):
    door = evaluate(snap(IOInputs(False, door_closed=False, estop_ok=True)), DEFAULT_TABLE)
    r = respond(door, state)
    assert r.event == event
    assert [t.alarm for t in r.alarms] == (["DOOR_OPEN"] if event else [])


def test_estop_aborts_from_every_state_that_accepts_abort_with_one_alarm():
    trips = evaluate(
        snap(
            IOInputs(False, door_closed=False, estop_ok=False), RobotState(True, power_on=False, estop=True)
        ),
        DEFAULT_TABLE,
    )
    for state in State:
        r = respond(trips, state)
        assert r.event == ("abort" if state not in (State.ABORTING, State.ABORTED) else None), state
        # two E-stop inputs, power dropped by the E-stop, the door: one ESTOP alarm (+ the door when moving)
        codes = [t.alarm for t in r.alarms]
        assert codes[0] == "ESTOP" and codes.count("ESTOP") == 1 and "ROBOT_POWER_OFF" not in codes
    power_only = evaluate(snap(robot=RobotState(True, power_on=False, estop=False)), DEFAULT_TABLE)
    assert [t.alarm for t in respond(power_only, State.EXECUTE).alarms] == ["ROBOT_POWER_OFF"]
    assert State.SUSPENDED in EVENT_SOURCES[Reaction.HOLD] and State.HELD not in EVENT_SOURCES[Reaction.HOLD]


def test_table_prints_every_row_from_the_config(capsys):
    text = format_table(InterlockSettings())
    for row in DEFAULT_TABLE:
        assert row.name in text and row.alarm in text and row.input in text
    assert "every 100 ms" in text and "hold (Holding -> Held)" in text
    assert main(["packml", "table", "--config", str(REPO / "cells" / "lab-example.yaml")]) == 0
    out = capsys.readouterr().out
    assert "Held" in out and "every 50 ms" in out and "DOOR_OPEN" in out


def _cfg_with(tmp_path: Path, interlocks: dict) -> Path:
    data = yaml.safe_load((REPO / "cells" / "sim.yaml").read_text())
    data["interlocks"] = interlocks
    p = tmp_path / "cell.yaml"
    p.write_text(yaml.safe_dump(data))
    return p


def test_config_overrides_rows_and_refuses_an_unsafe_table(tmp_path):
    rows = [
        {"name": "estop", "input": "io.estop_ok", "reaction": "abort", "alarm": "ESTOP", "remedy": "release"},
        {"name": "door", "input": "io.door_closed", "reaction": "abort", "alarm": "GATE", "remedy": "shut"},
    ]
    cfg, _ = load_config(_cfg_with(tmp_path, {"poll_period_ms": 40, "rows": rows}))
    s = cfg.interlocks.settings()
    assert s.poll_period_s == 0.04 and s.groups() == ("io",)  # no robot row: the robot is not polled
    assert [(r.name, r.reaction, r.alarm) for r in s.table] == [
        ("estop", Reaction.ABORT, "ESTOP"),
        ("door", Reaction.ABORT, "GATE"),
    ]
    for bad, where in (
        ({"rows": rows[1:]}, "io.estop_ok"),
        ({"rows": [rows[0], {**rows[1], "input": "io.lid"}]}, "interlocks.rows.1.input"),
        ({"rows": [rows[0], rows[0]]}, "duplicate"),
        ({"poll_period_ms": 1000}, "interlocks.poll_period_ms"),
        ({"rows": [{**rows[0], "blocks": ["jump"]}]}, "interlocks.rows.0.blocks"),
    ):
        with pytest.raises(ConfigError, match=where):
            load_config(_cfg_with(tmp_path, bad))


# ------------------------------------------------------------------------------- monitor and guard, in-process


@pytest.fixture
def sim_devices(cell_files):
    cfg, path, recipe = cell_files
    cal = assemble.load_calibration(cfg, path)
    sim = assemble.build_sim_cell(cfg, plan_for_cell(recipe, cfg, cal), cal, hopper_parts=20)
    d = sim.devices

    async def connect():
        await d.robot.connect()
        await d.io.connect()
        await d.feeder.init()

    asyncio.run(connect())
    return sim


class FakeClock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def test_a_door_seen_open_by_the_part_present_read_stops_the_next_motion_at_once(sim_devices):
    """The runner's own input reads feed the snapshot (InputTap): a door that opens just before the part
    check (fault matrix row io/door_open/palletize: it opened at that read) must stop the release motion even
    though the monitor's last poll, still within its period, saw it closed."""
    twin, d = sim_devices.twin, sim_devices.devices
    events: list[tuple[str, str]] = []
    clock = FakeClock()
    mon = InterlockMonitor(
        d.io, d.robot, InterlockSettings(), on_trip=lambda t: events.append(("open", t.name)), clock=clock
    )
    robot = robot_guard(d.robot, mon, frozenset({"move_to"}))
    io = input_tap(d.io, mon)

    async def scenario():
        await mon.fresh()
        twin.door_closed = False
        inputs = await io.read_inputs()  # the part-present check, at the same instant
        assert inputs.door_closed is False and events == [("open", "door")]
        with pytest.raises(InterlockOpen, match="door open"):
            await robot.move_to(Pose(300.0, -200.0, 200.0))
        assert d.robot.moves == 0 and mon.reads == {"io": 2, "robot": 1}

    asyncio.run(scenario())


def test_monitor_reports_edges_and_the_guard_refuses_before_sending(sim_devices):
    twin, d = sim_devices.twin, sim_devices.devices
    events: list[tuple[str, str]] = []
    clock = FakeClock()
    mon = InterlockMonitor(
        d.io,
        d.robot,
        InterlockSettings(),
        on_trip=lambda t: events.append(("open", t.name)),
        on_close=lambda t: events.append(("close", t.name)),
        clock=clock,
    )
    robot = robot_guard(d.robot, mon, frozenset({"move_to", "gripper"}))
    feeder = feeder_guard(d.feeder, mon, frozenset({"run"}))

    async def scenario():
        await mon.fresh()
        assert mon.reads == {"io": 1, "robot": 1} and events == []
        await robot.move_to(Pose(300.0, -200.0, 260.0))
        assert d.robot.moves == 1 and mon.reads == {"io": 1, "robot": 1}  # snapshot fresh: no extra read
        twin.door_closed = False
        # within one poll period the snapshot stands; older than that, the guard reads the inputs itself
        clock.t += 0.2
        with pytest.raises(InterlockOpen, match="move_to refused, nothing sent: interlock door open") as exc:
            await robot.move_to(Pose(300.0, -200.0, 200.0))
        assert exc.value.trips[0].name == "door" and exc.value.device == "robot"
        with pytest.raises(InterlockOpen, match="run refused"):
            await feeder.run(FeederAction.FLIP)
        with pytest.raises(InterlockOpen):
            await robot.gripper(True)
        assert d.robot.moves == 1 and d.robot.gripper_open is None and d.feeder.commands == []
        assert await robot.pose() == Pose(300.0, -200.0, 260.0)  # queries are no motion
        assert events == [("open", "door")]
        twin.door_closed = True
        d.robot.estop = True  # the robot's own E-stop
        clock.t += 0.2
        with pytest.raises(InterlockOpen, match="robot_estop"):
            await robot.move_to(Pose(300.0, -200.0, 200.0))
        assert events == [
            ("open", "door"),
            ("close", "door"),
            ("open", "robot_estop"),
            ("open", "robot_power"),
        ]
        d.robot.estop = False
        clock.t += 0.2
        await robot.move_to(Pose(300.0, -200.0, 200.0))
        assert d.robot.moves == 2 and events[-2:] == [("close", "robot_estop"), ("close", "robot_power")]

    asyncio.run(scenario())


def test_the_guard_rereads_the_io_inputs_before_every_motion(sim_devices):
    """A reading of the door a few ms old is not good enough: one poll period old let a motion be accepted
    80-90 ms after the door opened. The guard reads the I/O inputs itself unless its last reading is within
    ``MOTION_READ_MAX_AGE_S`` (the robot's state stays good for a poll period)."""
    twin, d = sim_devices.twin, sim_devices.devices
    clock = FakeClock()
    mon = InterlockMonitor(d.io, d.robot, InterlockSettings(), clock=clock)
    robot = robot_guard(d.robot, mon, frozenset({"move_to"}))
    max_age_s = MOTION_READ_MAX_AGE_S["io"]
    assert 0 < max_age_s <= 0.005 and MOTION_READ_MAX_AGE_S["robot"] is None

    async def scenario():
        await mon.fresh()
        clock.t += max_age_s / 2  # within the bound: the reading stands
        await robot.move_to(Pose(300.0, -200.0, 260.0))
        assert mon.reads == {"io": 1, "robot": 1}
        clock.t += 2 * max_age_s  # older than the bound, well within the poll period
        twin.door_closed = False
        with pytest.raises(InterlockOpen, match="door open"):
            await robot.move_to(Pose(300.0, -200.0, 200.0))
        assert d.robot.moves == 1 and mon.reads == {"io": 2, "robot": 1}

    asyncio.run(scenario())


class _HaltableRobot:
    """The in-process robot with what the V+ driver's ``halt`` (BRAKE) gives: a motion that takes time and
    ends with ``STOPPED_CODE`` when halted. A unit-test double; the wire-level V+ halt is tested with its
    program (tests/test_vplus_vm.py)."""

    def __init__(self, robot, motion_s: float = 0.5) -> None:
        self._robot, self.name, self.motion_s = robot, robot.name, motion_s
        self.halts = 0
        self._motion: asyncio.Future | None = None

    async def move_to(self, pose: Pose, *, straight: bool = False) -> Pose:
        self._motion = asyncio.ensure_future(asyncio.sleep(self.motion_s))
        try:
            await self._motion
        except asyncio.CancelledError:
            raise DeviceFault(self.name, "motion stopped by a stop request", code=STOPPED_CODE) from None
        return await self._robot.move_to(pose, straight=straight)

    async def halt(self) -> None:
        self.halts += 1
        if self._motion is not None:
            self._motion.cancel()

    async def state(self) -> RobotState:
        return await self._robot.state()


def test_a_robot_motion_under_way_is_halted_when_the_door_opens(sim_devices):
    """The trip halts the arm (the robot's ``halt``) instead of letting the motion run to its end; the motion
    fails with ``STOPPED_CODE``, which the supervisor takes as the interlock's (Hold), not a device fault."""
    twin, d = sim_devices.twin, sim_devices.devices
    robot_dev = _HaltableRobot(d.robot)
    machine = PackMLMachine(initial=State.EXECUTE)
    alarms: list[str] = []
    sup = InterlockSupervisor(
        d.io,
        robot_dev,
        InterlockSettings(),
        machine=machine,
        raise_alarm=lambda code, *_: alarms.append(code) or len(alarms),
        clear_alarm=lambda _id: None,
    )
    robot = sup.guard(robot_dev, "robot")

    async def scenario():
        await sup.monitor.fresh()
        move = asyncio.ensure_future(robot.move_to(Pose(300.0, 200.0, 100.0)))
        await asyncio.sleep(0.05)
        assert sup.monitor.in_motion == {"robot": 1}
        twin.door_closed = False
        await sup.monitor.read("io")  # the poll that sees it
        with pytest.raises(DeviceFault) as exc:
            await asyncio.wait_for(move, 1.0)
        assert exc.value.code == STOPPED_CODE and robot_dev.halts == 1 and d.robot.moves == 0
        assert await sup.handles(exc.value)
        assert machine.state in (State.HOLDING, State.HELD) and alarms == ["DOOR_OPEN"]
        assert sup.monitor.in_motion == {"robot": 0}
        # no motion in progress: a trip halts nothing
        twin.door_closed = True
        await sup.monitor.read("io")
        twin.door_closed = False
        await sup.monitor.read("io")
        await asyncio.sleep(0)
        assert robot_dev.halts == 1

    asyncio.run(scenario())


def test_monitor_polls_at_its_period_and_survives_read_errors(sim_devices):
    from adapters.errors import DeviceTimeout

    twin, d = sim_devices.twin, sim_devices.devices
    opened: list[float] = []
    mon = InterlockMonitor(
        d.io,
        d.robot,
        InterlockSettings(poll_period_s=0.02),
        on_trip=lambda t: opened.append(time.monotonic()),
    )

    async def scenario():
        await mon.start()
        await asyncio.sleep(0.2)
        polls = dict(mon.reads)
        assert all(6 <= n <= 13 for n in polls.values()), polls  # ~10 polls in 0.2 s at 20 ms
        d.io.faults.arm("read_inputs", DeviceTimeout("io", "no answer"))
        await asyncio.sleep(0.05)  # one failed poll: logged, the monitor goes on
        t0 = time.monotonic()
        twin.door_closed = False
        await asyncio.sleep(0.1)
        await mon.stop()
        assert opened and opened[0] - t0 <= 0.05, "the door trip is seen within about one poll period"

    asyncio.run(scenario())


# ------------------------------------------------------------------------------------------ lots, in-process


def _motions(s) -> tuple[int, int, bool | None]:
    d = s.sim.devices
    return d.robot.moves, len(d.feeder.commands), d.robot.gripper_open


def _alarm_rows(db_path, code: str) -> list[tuple[float, float | None, str | None]]:
    with sqlite3.connect(db_path) as db:
        return db.execute(
            "SELECT t_raised, t_cleared, part_id FROM alarms WHERE code = ? ORDER BY id", (code,)
        ).fetchall()


def test_door_open_mid_lot_holds_refuses_unhold_and_resumes_after_closing(cell_files, tmp_path):
    s = session(cell_files, tmp_path, 8)
    twin = s.sim.twin
    seen = {}

    async def scenario(c):
        await until(c, lambda c: c.in_flight is not None and c.stats.parts_done >= 2)
        seen["t_open"] = time.time()
        twin.door_closed = False
        await until(c, lambda c: c.state == State.HELD, timeout_s=5)
        seen["t_held"] = time.time()
        assert c.alarms[-1][0] == "DOOR_OPEN"
        parts, before = c.stats.parts_done, _motions(s)
        with pytest.raises(CommandRefused, match="Unhold refused: interlock door open") as refused:
            await send(c, Command.UNHOLD)
        # the screens show the refusal the runner gave, not the state table's (Unhold is in Held's row)
        assert snapshot(c).refusal(Command.UNHOLD) == refused.value.reason
        await asyncio.sleep(0.3)
        assert c.state == State.HELD and _motions(s) == before and c.stats.parts_done == parts
        part = c.core.in_flight
        seen["in_hand"] = (
            part.part_id if part is not None and part.held else None,
            part.intent if part is not None else None,
            twin.conservation()["gripper"],
        )
        twin.door_closed = True
        await send(c, Command.UNHOLD)

    assert run(s, scenario) == State.COMPLETE
    books, parts = check_books(s)
    assert len(parts) == 8 and all(p["status"] == "done" for p in parts)
    pid, intent, in_gripper = seen["in_hand"]
    # they agree, or the controller knows it does not know: a release was under way (its intent open) and
    # Unhold reconciled it before anything else (the books above agree washer by washer)
    unconfirmed_release = intent is not None and intent.kind in ("place", "reject")
    assert (pid is not None) == (in_gripper == 1) or unconfirmed_release, "controller and twin on the washer"
    [(t_raised, t_cleared, _)] = _alarm_rows(s.db_path, "DOOR_OPEN")
    assert t_raised - seen["t_open"] < 0.5 and t_cleared is not None
    print(f"door alarm latency {1000 * (t_raised - seen['t_open']):.0f} ms (in-process, 100 ms poll)")


def test_estop_mid_lot_aborts_refuses_clear_while_pressed_then_recovers(cell_files, tmp_path):
    s = session(cell_files, tmp_path, 8)
    twin, robot = s.sim.twin, s.sim.devices.robot
    seen = {}

    async def scenario(c):
        await until(c, lambda c: c.in_flight is not None and c.stats.parts_done >= 2)
        seen["t_press"] = time.time()
        twin.estop_ok = False  # the E-stop chain opens ...
        robot.estop = True  # ... and the robot controller sees its own E-stop
        await until(c, lambda c: c.state == State.ABORTED, timeout_s=5)
        assert "ESTOP" in [code for code, _ in c.alarms]
        before = _motions(s)
        with pytest.raises(CommandRefused, match="Clear refused: interlock estop open"):
            await send(c, Command.CLEAR)
        await asyncio.sleep(0.3)
        assert c.state == State.ABORTED and _motions(s) == before
        held = c.in_flight.part_id if c.in_flight else None
        assert (held is not None) == (twin.conservation()["gripper"] == 1)
        twin.estop_ok, robot.estop = True, False
        await clear_reset_start(c)

    assert run(s, scenario) == State.COMPLETE
    books, parts = check_books(s)
    assert len(parts) == 8 and all(p["status"] == "done" for p in parts)
    rows = _alarm_rows(s.db_path, "ESTOP")
    assert len(rows) == 1 and rows[0][0] - seen["t_press"] < 0.5 and rows[0][1] is not None
    with sqlite3.connect(s.db_path) as db:
        codes = Counter(r[0] for r in db.execute("SELECT code FROM alarms"))
    assert not any(code.startswith("DEVICE_") for code in codes), codes  # the E-stop is no device fault


def test_lot_does_not_start_with_the_door_open(cell_files, tmp_path):
    s = session(cell_files, tmp_path, 3)
    s.sim.twin.door_closed = False

    async def scenario(c):
        await until(c, lambda c: c.state in (State.STOPPED, State.IDLE, State.HELD, State.ABORTED))
        await asyncio.sleep(0.1)
        assert s.sim.devices.robot.moves == 0 and c.stats.parts_done == 0
        assert c.state == State.STOPPED  # Reset was refused: it would move the robot to its safe pose
        s.sim.twin.door_closed = True
        await send(c, Command.RESET)
        await until(c, lambda c: c.state == State.IDLE)
        await send(c, Command.START)

    assert run(s, scenario) == State.COMPLETE
    check_books(s)


# -------------------------------------------------------------------------------------------- over the wire


def _wire_cfg(tmp_path: Path) -> Path:
    data = yaml.safe_load((REPO / "cells" / "sim-wire.yaml").read_text())
    data["simulation"]["twin_socket"] = str(tmp_path / "twin.sock")
    # motions take modelled time (a third of real time): the washer is still in hand when the 100 ms poll
    # reacts, so the scenario sees the case it is about; at time scale 0 it may already be on the pallet
    data["simulation"]["time_scale"] = 0.3
    path = tmp_path / "sim-wire.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def _wire_scenario(kind: str, tmp_path: Path, parts: int = 6) -> dict:
    from test_sim_wire import _platform_problem

    problem = _platform_problem()
    if problem:
        pytest.skip(f"wire-level cell cannot run here: {problem}")
    setup = 'ip link set lo up && ip addr add 127.0.0.2/8 dev lo && exec "$@"'
    script = REPO / "tests" / "wire_interlocks_scenario.py"
    argv = [sys.executable, str(script), kind, str(_wire_cfg(tmp_path)), str(tmp_path / "cell.db")]
    argv += [str(tmp_path / "logs"), str(parts)]
    p = subprocess.run(
        ["unshare", "--net", "--", "sh", "-c", setup, "sh", *argv],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert p.returncode == 0, p.stderr[-3000:]
    return json.loads(p.stdout.strip().splitlines()[-1])


def _check_wire(o: dict, db_path: Path, code: str, reaction_state: str, parts: int) -> float:
    # the reaction within 0.5 s of the knob, the alarm raised at the trip
    [(t_raised, t_cleared, part)] = _alarm_rows(db_path, code)
    latency_s = t_raised - o["t_knob"]
    # the alarm within 0.5 s; the PackML reaction at the next safe point, once the motion under way has ended
    # (no new one is sent): at time scale 0.3 a motion lasts up to ~0.3 s
    assert 0 <= latency_s < 0.5 and o["t_reaction"] - o["t_knob"] < 1.5, (latency_s, o)
    assert t_cleared is not None and part == o["in_flight_at_reaction"]
    # no motion reached the devices while the interlock was open, not even on a recovery command
    assert o["counts_after_pause"] == o["counts_at_reaction"] == o["counts_after_refusal"]
    assert o["recovery_refused"] and o["state_after_refusal"] == reaction_state
    # the washer in hand: in the twin's gripper and traced (picked, not done) while open; placed at the end
    open_twin = o["twin_while_open"]
    assert o["in_flight_at_reaction"] and open_twin["gripper"] == 1 and open_twin["ok"]
    with sqlite3.connect(db_path) as db:
        rows = dict(db.execute("SELECT part_id, verdict FROM parts").fetchall())
        statuses = Counter(r[0] for r in db.execute("SELECT status FROM parts"))
    assert o["end_state"] == "Complete" and o["parts_done"] == parts and statuses == {"done": parts}
    twin = o["twin"]
    verdicts = Counter(rows.values())
    assert twin["ok"] and twin["gripper"] == 0 and twin["floor"] == 0
    assert (twin["pallet"], twin["reject_bin"]) == (verdicts["good"], verdicts["reject"])
    assert open_twin["pallet"] + open_twin["reject_bin"] == o["parts_before"]
    return latency_s


@pytest.mark.gige
@pytest.mark.slow  # the whole suite (CI) runs it; the quick loop does not
def test_door_open_mid_lot_over_the_wire(tmp_path):
    o = _wire_scenario("door", tmp_path)
    assert "Unhold refused: interlock door open" in o["recovery_refused"]
    latency_s = _check_wire(o, tmp_path / "cell.db", "DOOR_OPEN", "Held", 6)
    print(f"wire door alarm latency {1000 * latency_s:.0f} ms")


@pytest.mark.gige
@pytest.mark.slow  # the whole suite (CI) runs it; the quick loop does not
def test_estop_mid_lot_over_the_wire(tmp_path):
    o = _wire_scenario("estop", tmp_path)
    assert "Clear refused: interlock estop open" in o["recovery_refused"]
    latency_s = _check_wire(o, tmp_path / "cell.db", "ESTOP", "Aborted", 6)
    print(f"wire E-stop alarm latency {1000 * latency_s:.0f} ms")


# ------------------------------------------------------------------------- the table's edges, pure


def test_a_reading_is_stale_only_when_older_than_its_bound():
    s = Snapshot().with_group("io", io_values(SAFE_IO), 1.0)
    assert s.age_s("io", 1.5) == 0.5 and s.age_s("robot", 1.5) == float("inf")  # never read: infinitely old
    assert s.stale_groups(("io",), 1.5, 0.5) == ()  # exactly at the bound: still good
    assert s.stale_groups(("io",), 1.5000001, 0.5) == ("io",)
    assert s.stale_groups(("io", "robot"), 1.0, 10.0) == ("robot",)
    # one bound per group
    s = s.with_group("robot", robot_values(SAFE_ROBOT), 0.5)
    assert s.stale_groups(("io", "robot"), 1.25, {"io": 0.25, "robot": 1.0}) == ()
    assert s.stale_groups(("io", "robot"), 1.25, {"io": 0.125, "robot": 0.5}) == ("io", "robot")
    # a new reading of one group keeps the other group's values and time
    t = s.with_group("io", io_values(IOInputs(False, door_closed=False, estop_ok=True)), 2.0)
    assert t.read_at_s == {"io": 2.0, "robot": 0.5} and t.values["robot.power_on"] is True
    assert t.values["io.door_closed"] is False and s.values["io.door_closed"] is True


def test_a_robot_that_cannot_tell_its_state_reads_unknown_field_by_field():
    assert robot_values(RobotState(True, power_on=True, estop=False)) == {
        "robot.estop": False,
        "robot.power_on": True,
    }
    assert robot_values(RobotState(False, power_on=True, estop=False)) == {
        "robot.estop": None,
        "robot.power_on": None,
    }
    assert robot_values(object()) == {"robot.estop": None, "robot.power_on": None}
    # a state that does not say it is known is unknown, whatever fields it carries
    assert robot_values(SimpleNamespace(estop=False, power_on=True)) == {
        "robot.estop": None,
        "robot.power_on": None,
    }
    assert io_values(IOInputs(True, door_closed=False, estop_ok=True)) == {
        "io.door_closed": False,
        "io.estop_ok": True,
    }


def test_an_open_interlock_names_its_input_value_device_code_and_remedy():
    robot = evaluate(snap(robot=RobotState(True, power_on=True, estop=True)), DEFAULT_TABLE)
    assert [t.message for t in robot] == [
        "interlock robot_estop open (robot.estop = true, E_ESTOP): release the E-stop at the robot "
        "controller, then Clear, Reset and Start"
    ]
    unknown = evaluate(snap(robot=RobotState(False)), DEFAULT_TABLE)
    assert unknown[1].message.startswith("interlock robot_power open (robot.power_on = unknown, E_POWER_OFF)")
    door = evaluate(snap(IOInputs(False, door_closed=False, estop_ok=False)), DEFAULT_TABLE)
    assert [t.message for t in door] == [
        "interlock estop open (io.estop_ok = false): release the E-stop, then Clear, Reset and Start",
        "interlock door open (io.door_closed = false): close the guard door, then Unhold",
    ]
    assert motion_refusal(snap(IOInputs(False, door_closed=False, estop_ok=False)), DEFAULT_TABLE) == (
        "; ".join(t.message for t in door)
    )
    assert command_refusal(Command.RESET, door) == "Reset refused: " + "; ".join(t.message for t in door)


def test_inputs_not_read_are_named_once_each():
    twice = (*DEFAULT_TABLE, DEFAULT_TABLE[1])  # two rows on robot.estop
    assert motion_refusal(Snapshot(), twice) == (
        "interlock inputs not read yet: io.estop_ok, robot.estop, robot.power_on, io.door_closed"
    )
    assert not may_move(Snapshot(), DEFAULT_TABLE) and may_move(snap(), DEFAULT_TABLE)
    # a source never read is no open interlock (the monitor reads every group before the first motion)
    only_io = Snapshot().with_group("io", io_values(SAFE_IO), 1.0)
    assert evaluate(only_io, DEFAULT_TABLE) == []


def test_a_command_is_refused_only_by_the_rows_that_block_it():
    door_row = DEFAULT_TABLE[3]
    lenient = dataclasses.replace(door_row, blocks=(Command.RESET,))
    trips = evaluate(snap(IOInputs(False, door_closed=False, estop_ok=True)), (lenient,))
    assert command_refusal(Command.UNHOLD, trips) is None
    assert command_refusal(Command.RESET, trips).startswith("Reset refused: interlock door open")


def test_a_hold_row_alarms_beside_an_abort_only_while_the_cell_moves():
    trips = evaluate(snap(IOInputs(False, door_closed=False, estop_ok=False)), DEFAULT_TABLE)
    assert [t.alarm for t in respond(trips, State.EXECUTE).alarms] == ["ESTOP", "DOOR_OPEN"]
    assert [t.alarm for t in respond(trips, State.HELD).alarms] == ["ESTOP"]
    assert respond(trips, State.HELD).event == "abort" and respond(trips, State.ABORTED) == Response(
        None, (trips[0],)
    )
    # the E-stop drops high power: no power alarm while an E-stop row is open, one when power alone drops
    both = evaluate(snap(robot=RobotState(True, power_on=False, estop=True)), DEFAULT_TABLE)
    assert [t.alarm for t in respond(both, State.EXECUTE).alarms] == ["ESTOP"]


def test_the_guard_s_read_ages_per_group():
    assert motion_read_ages(InterlockSettings(poll_period_s=0.25)) == {"io": 0.005, "robot": 0.25}
    io_only = InterlockSettings(table=(DEFAULT_TABLE[0], DEFAULT_TABLE[3]))
    assert motion_read_ages(io_only) == {"io": 0.005} and io_only.groups() == ("io",)


def test_a_device_fault_stands_for_the_interlock_of_its_code():
    assert trip_for_fault(DeviceFault("robot", "E-stop", code="E_ESTOP"), DEFAULT_TABLE).name == "robot_estop"
    assert (
        trip_for_fault(DeviceFault("robot", "off", code="E_POWER_OFF"), DEFAULT_TABLE).name == "robot_power"
    )
    assert trip_for_fault(DeviceFault("robot", "unreachable", code="E_UNREACHABLE"), DEFAULT_TABLE) is None
    assert trip_for_fault(DeviceFault("robot", "no code"), DEFAULT_TABLE) is None


def test_an_unread_input_does_not_hide_the_open_rows_after_it():
    door_open = Snapshot().with_group("io", io_values(IOInputs(False, door_closed=False, estop_ok=True)), 1.0)
    # the robot rows come between the E-stop chain and the door in the table, and are not read yet
    assert names(evaluate(door_open, DEFAULT_TABLE)) == ["door"]


def test_the_monitor_logs_each_edge_and_each_refused_motion_and_polls_at_its_period(sim_devices):
    twin, d = sim_devices.twin, sim_devices.devices
    clock = FakeClock()
    with captured_logs() as logs:
        mon = InterlockMonitor(d.io, d.robot, InterlockSettings(poll_period_s=0.1), clock=clock)
        robot = robot_guard(d.robot, mon, frozenset({"move_to"}))

        async def scenario():
            await mon.fresh()
            clock.t += 0.05  # half a poll period: a poll's snapshot stands (only a motion re-reads the I/O)
            await mon.fresh()
            assert mon.reads == {"io": 1, "robot": 1}
            clock.t += 0.06
            await mon.fresh()
            assert mon.reads == {"io": 2, "robot": 2}
            twin.door_closed = False
            clock.t += 0.01  # older than a motion accepts: the guard reads the door itself
            with pytest.raises(InterlockOpen):
                await robot.move_to(Pose(300.0, -200.0, 200.0))
            twin.door_closed = True
            clock.t += 0.2
            await mon.fresh()

        asyncio.run(scenario())
    events = [e for e in logs if e["event"].startswith("interlock.")]
    assert [(e["event"], e["log_level"]) for e in events] == [
        ("interlock.open", "warning"),
        ("interlock.motion_refused", "warning"),
        ("interlock.closed", "info"),
    ]
    opened, refused, closed = events
    assert (opened["interlock"], opened["input"], opened["value"]) == ("door", "io.door_closed", False)
    assert (refused["device"], refused["command"]) == ("robot", "move_to")
    assert refused["reason"].startswith("interlock door open (io.door_closed = false)")
    assert (closed["interlock"], closed["input"]) == ("door", "io.door_closed")
