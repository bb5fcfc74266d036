"""Runs rows of the fault matrix (``cell.faults.matrix`` decides which and judges them).

In-process: one small lot per row on the in-process simulated cell with the row's fault plan, an operator
coroutine that waits for the fault to take effect and then gives Clear, Reset, Start (Unhold after a hold)
until the lot completes, and a count of where every washer is, per the twin and per the trace.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import tempfile
import time
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

from cell.core.packml import Command, CommandRefused, State
from cell.faults.matrix import LOT_PARTS, Outcome, Row, same_slots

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
    """Where the trace says the washers are (``db``: a ``cell.trace.db.TraceDB``); the feeder is not traced."""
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


@dataclass(frozen=True)
class CellFiles:
    """What every row runs with, loaded once per process: the config, its path, the recipe, the
    ``(model, version)`` and the images the rows' twins rendered (each row is a fresh twin over the same
    washers and, until its fault, the same scenes: ``Twin.render_cache``)."""

    cfg: object
    cfg_path: Path
    recipe: object
    model: tuple
    renders: dict = field(default_factory=dict, compare=False)

    def __iter__(self):  # (cfg, cfg_path, recipe, model), as the callers unpack it
        return iter((self.cfg, self.cfg_path, self.recipe, self.model))


def cell_files(config: str = "sim", recipe: str = "ka-real") -> CellFiles:
    """What every in-process row runs with, loaded once."""
    from cell import assemble
    from cell.config import load_config
    from cell.model_store import obtain_model
    from cell.plan import plan_for_cell
    from cell.recipe import load_recipe

    cfg, cfg_path = load_config(config)
    rec = load_recipe(recipe)
    calibration = assemble.load_calibration(cfg, cfg_path)
    model = obtain_model(cfg, cfg_path, plan_for_cell(rec, cfg, calibration), calibration)
    return CellFiles(cfg, cfg_path, rec, model)


def run_row_inproc(row: Row, files, *, seed: int = 7, timeout_s: float = 30.0) -> Outcome:
    """One row on the in-process cell; ``files`` from :func:`cell_files`."""
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="fault-matrix-") as tmp:
        db_path = Path(tmp) / "cell.db"
        s = open_row_session(files, db_path, seed=seed, hopper_parts=40, time_scale=0.0, faults=row.plan())
        twin, injector = s.sim.twin, s.injector
        prepare_twin(twin, row, files)

        def fired() -> bool:
            injector.tick()
            return bool(injector.engine.fired)

        def settled() -> bool:  # asked once the unit rests: the rest of a lasting fault costs no wall time
            injector.skip_lasting()
            return not injector.active

        drive = drive_row(s, fired=fired, settled=settled, timeout_s=timeout_s)
        return outcome_of(drive, twin, db_path, fired=len(injector.engine.fired), t0=t0)


def open_row_session(files: CellFiles, db_path: Path, *, seed: int, **options):
    """The session of one row: the row's small lot, its own database, the files' model."""
    from cell.session import open_session

    return open_session(
        files.cfg,
        files.cfg_path,
        files.recipe,
        db_path=db_path,
        lot_id="MATRIX",
        parts=LOT_PARTS,
        seed=seed,
        model=files.model,
        **options,
    )


def prepare_twin(twin, row: Row, files: CellFiles) -> None:
    """The row's starting scene: a flip row starts with upside-down washers only; rendered images are shared."""
    twin.render_cache = files.renders
    if row.step == "flip":
        twin.pour_on_surface(8, correct=False)  # the first decision is a flip


@dataclass(frozen=True)
class Drive:
    fault_state: str | None
    final: State
    given: tuple[str, ...]
    error: str | None


def drive_row(s, *, fired: Callable[[], bool], settled: Callable[[], bool], timeout_s: float) -> Drive:
    """Run the session's lot with the matrix operator: once the fault fired (``fired()``) and the unit rests,
    note that state; once ``settled()`` (the fault's cause is gone), Clear, Reset, Start until Complete."""
    c = s.controller
    state: dict[str, str | None] = {"fault": None}
    given: list[str] = []

    async def operator() -> None:
        loop = asyncio.get_running_loop()
        end = loop.time() + timeout_s
        while state["fault"] is None:
            if loop.time() > end:
                raise TimeoutError("the fault never took effect")
            took_effect = fired()  # asked every turn: the wire's watches the unit leave Execute
            if c.state == State.COMPLETE:
                state["fault"] = "Complete"
            elif c.state in REST_STATES and took_effect:
                state["fault"] = c.state.label
            await asyncio.sleep(0.002)
        await recover(c, settled=settled, timeout_s=timeout_s, given=given)

    async def main() -> State:
        run = asyncio.create_task(s.run())
        op = asyncio.create_task(operator())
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
    return Drive(state["fault"], final, tuple(given), error)


def outcome_of(d: Drive, twin, db_path: Path, *, fired: int, t0: float) -> Outcome:
    """Where every washer is per the twin and per the trace, and the alarms raised: the row's Outcome."""
    from cell.trace import TraceDB

    tw = twin_places(twin)
    with TraceDB(db_path, readonly=True) as db:
        dbp = db_places(db, tw["feeder"])
        pallet_equal = same_slots(twin.pallet_contents(), db.pallet_map())
        alarms = tuple((a.code, a.message) for a in db.alarms())
    return Outcome(
        fault_state=d.fault_state or d.final.label,
        end_state=d.final.label,
        alarms=alarms,
        twin=tw,
        db=dbp,
        pallet_equal=pallet_equal,
        fired=fired,
        recovery=d.given,
        wall_s=time.perf_counter() - t0,
        error=d.error,
    )


# ------------------------------------------------------------------------------ many rows, in a process pool

_WORKER: dict[str, CellFiles] = {}  # the pool worker's files, loaded once by its initializer


def _worker_init(config: str, recipe: str) -> None:
    import logging

    import structlog

    # a worker's logs would interleave on the terminal; its rows report through their Outcome
    structlog.configure(wrapper_class=structlog.make_filtering_bound_logger(logging.CRITICAL))
    _WORKER["files"] = cell_files(config, recipe)


def _worker_row(row: Row) -> Outcome:
    return run_row_inproc(row, _WORKER["files"])


def default_workers() -> int:
    """Two rows per core, at most 4: a row mostly waits (its fault's duration, the vision and trace threads),
    ~0.4 s of CPU in ~1 s of wall time, so two per core keep the cores busy."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    return max(1, min(4, 2 * cores))


def run_rows_inproc(
    rows: Iterable[Row],
    *,
    workers: int = 1,
    files: CellFiles | None = None,
    config: str = "sim",
    recipe: str = "ka-real",
) -> Iterator[tuple[Row, Outcome]]:
    """Every row's outcome, in the rows' order. ``workers`` > 1: a pool of processes, each with its own files
    (rows share nothing: each has its own twin, devices and database)."""
    rows = list(rows)
    if workers <= 1 or len(rows) <= 1:
        files = files or cell_files(config, recipe)
        for row in rows:
            yield row, run_row_inproc(row, files)
        return
    import multiprocessing

    # spawn: a forked child would inherit this process's threads (trace writers, the twin's renderer) mid-state
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(
        workers, mp_context=ctx, initializer=_worker_init, initargs=(config, recipe)
    ) as pool:
        yield from zip(rows, pool.map(_worker_row, rows), strict=True)
