"""One interlock scenario over the wire, run by tests/test_interlocks.py inside a private network namespace.

    python tests/wire_interlocks_scenario.py door|estop CONFIG DB LOGDIR PARTS

Serves the wire-level simulated cell (``cell.sim.wire_cell.WireSim``: twin + one simulator process per device), runs
a lot through the real adapters in this process and, mid-lot with a washer in the gripper, opens the guard door
(``io door open``) or presses the E-stop (``io estop pressed`` + the V+ simulator's ``estop``). The device-side
request counters are read when the reaction is seen, again after a pause and after a refused recovery command;
then the interlock is cleared and the operator recovers the lot. Prints one JSON object with what was observed.
"""

from __future__ import annotations

import asyncio
import json
import sys
import time
from pathlib import Path

from cell.config import load_config
from cell.core.packml import Command, CommandRefused, State
from cell.logs import configure_logging
from cell.recipe import load_recipe
from cell.session import open_session
from cell.sim.wire_cell import WireSim

ROBOT_MOTION_SKILLS = (
    "move_to",
    "moves_to",
    "appro",
    "depart",
    "move_rel_tool",
    "gripper_open",
    "gripper_close",
)


async def _until(predicate, timeout_s: float, what: str) -> None:
    end = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > end:
            raise AssertionError(f"timed out waiting for {what}")
        await asyncio.sleep(0.002)


def _device_counts(sim: WireSim) -> dict:
    robot = sim.control("robot", {"cmd": "status"})
    feeder = sim.control("feeder", {"cmd": "status"})
    skills = robot["received_skills"]
    return {
        "robot_motion_requests": sum(skills.get(k, 0) for k in ROBOT_MOTION_SKILLS),
        "feeder_requests": feeder["received"],
    }


async def _scenario(kind: str, sim: WireSim, c, out: dict) -> None:
    ctl = asyncio.to_thread  # the knobs and counters are blocking calls to the simulator processes
    await _until(lambda: c.in_flight is not None and c.stats.parts_done >= 2, 120, "a washer in the gripper")
    out["parts_before"] = c.stats.parts_done
    out["t_knob"] = time.time()
    if kind == "door":
        await ctl(sim.control, "io", "door open")
        reaction_state, recovery = State.HELD, Command.UNHOLD
    else:
        await ctl(sim.control, "io", "estop pressed")
        await ctl(sim.control, "robot", {"cmd": "estop", "on": True})
        reaction_state, recovery = State.ABORTED, Command.CLEAR
    await _until(lambda: c.state == reaction_state, 5, reaction_state.label)
    out["t_reaction"] = time.time()
    out["in_flight_at_reaction"] = c.in_flight.part_id if c.in_flight else None
    out["counts_at_reaction"] = await ctl(_device_counts, sim)
    await asyncio.sleep(1.0)
    out["counts_after_pause"] = await ctl(_device_counts, sim)
    try:
        await asyncio.wait_for(c.send(recovery), 10)
        out["recovery_refused"] = None
    except CommandRefused as exc:
        out["recovery_refused"] = exc.reason
    await asyncio.sleep(0.3)
    out["state_after_refusal"] = c.state.label
    out["counts_after_refusal"] = await ctl(_device_counts, sim)
    out["twin_while_open"] = sim.twin_status()
    if kind == "door":
        await ctl(sim.control, "io", "door closed")
        await asyncio.wait_for(c.send(Command.UNHOLD), 10)
    else:
        await ctl(sim.control, "io", "estop released")
        await ctl(sim.control, "robot", {"cmd": "estop", "on": False})
        await ctl(sim.control, "robot", {"cmd": "power", "on": True})
        for cmd, state in ((Command.CLEAR, State.STOPPED), (Command.RESET, State.IDLE)):
            await asyncio.wait_for(c.send(cmd), 10)
            await _until(lambda state=state: c.state == state, 30, state.label)
        await asyncio.wait_for(c.send(Command.START), 10)


def main(argv: list[str]) -> int:
    kind, cfg_file, db, log_dir, parts = argv
    cfg, cfg_path = load_config(cfg_file)
    recipe = load_recipe("ka-real")
    configure_logging(Path(log_dir) / "run.jsonl")
    out: dict = {"kind": kind}
    with WireSim(cfg, cfg_path, recipe, log_dir=log_dir) as sim:
        session = open_session(
            cfg, cfg_path, recipe, db_path=db, lot_id=f"WIRE-{kind.upper()}", parts=int(parts)
        )
        c = session.controller

        async def run() -> State:
            task = asyncio.create_task(session.run())
            await _scenario(kind, sim, c, out)
            return await asyncio.wait_for(task, 180)

        out["end_state"] = asyncio.run(run()).label
        out["trip_times"] = c.interlocks.trip_times
        out["parts_done"] = c.stats.parts_done
        out["in_flight_at_end"] = c.in_flight.part_id if c.in_flight else None
        out["twin"] = sim.twin_status()
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
