"""Runs rows of the fault matrix (``cell.fault_matrix`` decides which and judges them).

In-process: one small lot per row on the in-process simulated cell with the row's fault plan, an operator
coroutine that waits for the fault to take effect and then gives Clear, Reset, Start (Unhold after a hold)
until the lot completes, and a count of where every washer is, per the twin and per the trace.
"""

from __future__ import annotations

import asyncio
import contextlib
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

from cell.fault_matrix import LOT_PARTS, Outcome, Row
from cell.packml import Command, CommandRefused, State

#: what the operator gives in each state to bring the unit back to a finished lot
RECOVERY: dict[State, Command] = {
    State.ABORTED: Command.CLEAR,
    State.STOPPED: Command.RESET,
    State.IDLE: Command.START,
    State.HELD: Command.UNHOLD,
}
REST_STATES = frozenset({*RECOVERY, State.SUSPENDED, State.COMPLETE})


def twin_places(twin) -> dict[str, int]:
    c = twin.conservation()
    return {
        "pallet": c["pallet"],
        "reject_bin": c["reject_bin"],
        "gripper": c["gripper"],
        "feeder": c["hopper"] + c["surface"] + c["purged"],
        "floor": c["floor"],
    }


def db_places(db, twin_feeder: int) -> dict[str, int]:
    """Where the trace says the washers are (``db``: a ``cell.trace.TraceDB``); the feeder is not traced."""
    parts = db.parts()
    done = [p for p in parts if p.status == "done"]
    return {
        "pallet": sum(1 for p in done if p.verdict == "good"),
        "reject_bin": sum(1 for p in done if p.verdict == "reject"),
        "gripper": 1 if db.physical_state().gripper_part is not None else 0,
        "feeder": twin_feeder,
        "floor": sum(1 for p in parts if p.status == "lost"),
    }


async def recover(controller, *, settled: Callable[[], bool], timeout_s: float, given: list[str]) -> None:
    """The operator: once the cause is gone (``settled()``), Clear, Reset, Start / Unhold until Complete."""
    loop = asyncio.get_running_loop()
    end = loop.time() + timeout_s
    while controller.state != State.COMPLETE:
        if loop.time() > end:
            raise TimeoutError(f"recovery stuck in {controller.state.label}")
        cmd = RECOVERY.get(controller.state)
        if cmd is not None and settled():
            with contextlib.suppress(CommandRefused, TimeoutError):
                await asyncio.wait_for(controller.send(cmd, source="matrix-operator"), 10.0)
                given.append(cmd.label)
        await asyncio.sleep(0.005)


def cell_files(config: str = "sim", recipe: str = "ka-real"):
    """(config, its path, recipe, (model, version)): what every in-process row runs with, loaded once."""
    from cell import assemble
    from cell.config import load_config
    from cell.model_store import obtain_model
    from cell.plan import plan_for_cell
    from cell.recipe import load_recipe

    cfg, cfg_path = load_config(config)
    rec = load_recipe(recipe)
    calibration = assemble.load_calibration(cfg, cfg_path)
    model = obtain_model(cfg, cfg_path, plan_for_cell(rec, cfg, calibration), calibration)
    return cfg, cfg_path, rec, model


def run_row_inproc(row: Row, files, *, seed: int = 7, timeout_s: float = 30.0) -> Outcome:
    """One row on the in-process cell; ``files`` from :func:`cell_files`."""
    from cell.session import open_session
    from cell.trace import TraceDB

    cfg, cfg_path, recipe, model = files
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="fault-matrix-") as tmp:
        db_path = Path(tmp) / "cell.db"
        s = open_session(
            cfg,
            cfg_path,
            recipe,
            db_path=db_path,
            lot_id="MATRIX",
            parts=LOT_PARTS,
            seed=seed,
            hopper_parts=40,
            time_scale=0.0,
            faults=row.plan(),
            model=model,
        )
        twin, injector, c = s.sim.twin, s.injector, s.controller
        if row.step == "flip":
            twin.pour_on_surface(8, correct=False)  # the first decision is a flip
        state = {"fault": None}
        given: list[str] = []

        def settled() -> bool:
            injector.tick()
            return not injector.active

        async def operator(c) -> None:
            loop = asyncio.get_running_loop()
            end = loop.time() + timeout_s
            while state["fault"] is None:
                injector.tick()
                if loop.time() > end:
                    raise TimeoutError("the fault never took effect")
                if injector.engine.fired and c.state in REST_STATES:
                    state["fault"] = c.state.label
                elif c.state == State.COMPLETE:
                    state["fault"] = "Complete"
                await asyncio.sleep(0.002)
            await recover(c, settled=settled, timeout_s=timeout_s, given=given)

        async def main() -> State:
            run = asyncio.create_task(s.run())
            op = asyncio.create_task(operator(c))
            try:
                await asyncio.wait_for(op, timeout_s * 2)
            finally:
                if not op.done():
                    op.cancel()
            return await asyncio.wait_for(run, timeout_s)

        error = None
        try:
            final = asyncio.run(main())
        except Exception as exc:  # noqa: BLE001 - a row that blows up is a failed row, the matrix goes on
            error = f"{type(exc).__name__}: {exc}"
            final = c.state
            with contextlib.suppress(Exception):
                s.close()
        tw = twin_places(twin)
        with TraceDB(db_path, readonly=True) as db:
            dbp = db_places(db, tw["feeder"])
            pallet_equal = set(twin.pallet_contents()) == set(db.pallet_map())
            alarms = tuple((a.code, a.message) for a in db.alarms())
    return Outcome(
        fault_state=state["fault"] or final.label,
        end_state=final.label,
        alarms=alarms,
        twin=tw,
        db=dbp,
        pallet_equal=pallet_equal,
        fired=len(injector.engine.fired),
        recovery=tuple(given),
        wall_s=time.perf_counter() - t0,
        error=error,
    )
