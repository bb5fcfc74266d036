"""Benchmark of the cell's orchestration on the simulated cell.

* Overhead: lots (median of three) at time scale 0 with the look-ahead off, so every step runs one after the other and the
  wall time splits exactly into simulated device operations (rendering included), vision, and the rest:
  the state machine, decisions, trace writes and logs. That rest, per part, is the orchestration overhead.
* Throughput: a lot at a small time scale (motions take their modelled time, scaled) with the look-ahead on,
  compared with the robot-bound limit: the robot's modelled busy time (motions and gripper) per part.
  ratio = robot busy time / elapsed simulated time; 1.0 means the robot never waited for the feeder or vision.
* Trace durability (:func:`trace_durability`, in the same run and directory): the trace writes of a part as
  the controller makes them (a commit after each group, as the motions between them leave it), for the cell's
  durable intents (FULL commits of intents and settles, then the intent mark), the same with the mark
  fdatasync'd too, a NORMAL trace with only an fdatasync'd journal beside it (the mark), and NORMAL alone (no
  power-cut durability); and the disk's floors: one plain sqlite3 WAL commit under NORMAL and under FULL, one
  512-byte ``pwrite`` + ``fdatasync``; and the longest event-loop stall while an intent commits, awaited (as
  the controller does) against a blocking call.
"""

from __future__ import annotations

import asyncio
import os
import sqlite3
import tempfile
import time
from pathlib import Path

from cell.config import load_config
from cell.logs import configure_logging
from cell.recipe import load_recipe
from cell.session import open_session
from cell.trace import TraceWriter


def _floors(d: Path, n: int = 40) -> dict:
    """The disk's floors in ``d``: ms per plain sqlite3 WAL commit (NORMAL, FULL) and per small synced write."""
    out = {}
    for level in ("NORMAL", "FULL"):
        path = d / f"floor-{level}.db"
        conn = sqlite3.connect(path, isolation_level=None)
        conn.execute("PRAGMA journal_mode=WAL")
        conn.execute(f"PRAGMA synchronous={level}")
        conn.execute("CREATE TABLE t (id INTEGER PRIMARY KEY, v TEXT)")
        t0 = time.perf_counter()
        for k in range(n):
            conn.execute("BEGIN IMMEDIATE")
            conn.execute("INSERT INTO t (v) VALUES (?)", (f"row {k}",))
            conn.execute("COMMIT")
        out[f"sqlite_commit_{level.lower()}_ms"] = round((time.perf_counter() - t0) / n * 1e3, 3)
        conn.close()
    fd = os.open(d / "floor.sync", os.O_RDWR | os.O_CREAT, 0o644)
    t0 = time.perf_counter()
    for k in range(n):
        os.pwrite(fd, b"x" * 512, (k % 2) * 512)
        os.fdatasync(fd)
    out["fdatasync_512b_ms"] = round((time.perf_counter() - t0) / n * 1e3, 3)
    os.close(fd)
    return out


def _trace_part(w: TraceWriter, lot: str, n: int, pallet: int, slot: tuple[int, int]) -> float:
    """The trace calls of one part as the controller makes them, each group committed before the next (the
    motions between them give the writer that time). Returns the wall time the two intents waited, in s."""
    pid = f"{lot}-{n:05d}"
    t0 = time.perf_counter()
    w.intend(lot, pid, "pick", detail={"status": "picked", "recipe_name": "r"})
    waited = time.perf_counter() - t0
    with w.transaction():
        w.new_part(lot, part_id=pid, status="picked")
        w.settle_intent("picked")
        w.step(pid, "identify", 1.0, 1.0)
        w.step(pid, "pick", 1.0, 2.0)
    w.flush()
    with w.transaction():
        w.update_part(pid, verdict="good", defects=[], teeth=[], tooth_count=12, status="inspected")
        w.step(pid, "inspect", 2.0, 3.0)
    w.flush()
    t0 = time.perf_counter()
    w.intend(lot, pid, "place", pallet_id=pallet, slot=slot)
    waited += time.perf_counter() - t0
    with w.transaction():
        w.settle_intent("placed")
        w.update_part(pid, status="done", pallet_id=str(pallet), slot_row=slot[0], slot_col=slot[1])
        w.step(pid, "palletize", 3.0, 4.0)
    w.flush()
    return waited


def _loop_block(d: Path, n: int = 20) -> dict:
    """How long the event loop stands still while a durable intent is committed, ms (medians over ``n``
    intents): awaited, as the controller does (the longest gap between a ticker task's turns during the
    intent), against the plain blocking call (its whole wall time)."""
    import statistics

    w = TraceWriter(d / "trace-loop.db", cell_id="bench", synchronous="NORMAL")
    w.start_lot("L", recipe_name="r", recipe_digest="d" * 64, target_parts=n)
    w.flush()

    async def measure(awaited: bool) -> float:
        stalls: list[float] = []
        state = {"last": time.perf_counter(), "gap": 0.0, "on": True}

        async def ticker() -> None:
            while state["on"]:
                await asyncio.sleep(0.0002)
                now = time.perf_counter()
                state["gap"] = max(state["gap"], now - state["last"])
                state["last"] = now

        task = asyncio.create_task(ticker())
        await asyncio.sleep(0.01)
        for k in range(n):
            pid = f"L-{int(awaited)}{k:04d}"
            state["gap"] = 0.0
            t0 = time.perf_counter()
            if awaited:
                await w.intend_async("L", pid, "pick")
                stalls.append(state["gap"])
            else:
                w.intend("L", pid, "pick")
                stalls.append(time.perf_counter() - t0)
            w.settle_intent("missed")
            await asyncio.sleep(0.005)
        state["on"] = False
        await task
        return statistics.median(stalls) * 1e3

    out = {
        "awaited_ms": round(asyncio.run(measure(True)), 3),
        "blocking_ms": round(asyncio.run(measure(False)), 3),
    }
    w.close()
    return out


def trace_durability(d: Path, parts: int = 40) -> dict:
    """Trace cost per part (wall ms; the writer thread's work and its syncs) for the three ways to keep
    intents, and the disk's floors, measured side by side in ``d``."""
    result: dict = {"parts": parts, "floors": _floors(d)}
    ways = {
        "full_commits": {},  # what the cell does: intents and settles FULL, the mark written after them
        "full_commits_synced_mark": {"mark_sync": True},
        "normal_with_synced_journal": {"intent_sync": "NORMAL"},  # only the mark (a journal) is synced
        "normal_only": {"durable": False},  # no durability against a power cut (before)
    }
    runs: dict[str, list[dict]] = {name: [] for name in ways}
    for rep in range(3):  # interleaved, three times: the machine is shared and noisy
        for name, opts in ways.items():
            w = TraceWriter(d / f"trace-{name}-{rep}.db", cell_id="bench", synchronous="NORMAL", **opts)
            w.start_lot("B", recipe_name="r", recipe_digest="d" * 64, target_parts=parts)
            pallet = w.load_pallet(parts, 1)
            w.flush()
            waited = 0.0
            t0 = time.perf_counter()
            for n in range(1, parts + 1):
                waited += _trace_part(w, "B", n, pallet, (n - 1, 0))
            wall = time.perf_counter() - t0
            syncs = w.mark.syncs if w.mark is not None else 0
            w.close()
            runs[name].append(
                {
                    "ms_per_part": round(wall / parts * 1e3, 3),
                    "intent_wait_ms_per_part": round(waited / parts * 1e3, 3),
                    "mark_fdatasyncs_per_part": round(syncs / parts, 2),
                }
            )
    for name, rows in runs.items():  # the fastest run: what the work costs when the machine lets it run
        rows.sort(key=lambda r: r["ms_per_part"])
        result[name] = rows[0] | {"ms_per_part_runs": [r["ms_per_part"] for r in rows]}
    floors = result["floors"]
    durable = result["full_commits"]["ms_per_part"]
    # a part makes 4 durable commits (2 intents, 2 settles), each one FULL commit
    result["durable_floor_ms_per_part"] = round(4 * floors["sqlite_commit_full_ms"], 3)
    result["durable_cost_ms_per_part"] = round(durable - result["normal_only"]["ms_per_part"], 3)
    result["durable_cost_vs_floor"] = round(
        result["durable_cost_ms_per_part"] / result["durable_floor_ms_per_part"], 2
    )
    result["event_loop_stall_per_intent"] = _loop_block(d)
    return result


def _lot(cfg, path, recipe, db: Path, parts: int, time_scale: float, lookahead: bool):
    s = open_session(
        cfg, path, recipe, db_path=db, lot_id=db.stem, parts=parts, time_scale=time_scale, lookahead=lookahead
    )
    # A sequential run measures the orchestration: the twin must not render close-ups on another thread meanwhile.
    s.sim.twin.prerender_closeups = lookahead
    t0 = time.perf_counter()
    final = asyncio.run(s.run())
    wall = time.perf_counter() - t0
    if final.label != "Complete":
        raise RuntimeError(f"benchmark lot ended {final.label}: {s.controller.alarms}")
    return s, wall


def run_cell_bench(
    parts: int = 40,
    time_scale: float = 0.2,
    recipe_name: str = "ka-real",
    progress=None,
    *,
    trace_only: bool = False,
) -> dict:
    """``progress(text)``, when given, is told before each of the five lots and after the last (a benchmark
    takes minutes: the operator sees which lot runs)."""
    configure_logging(os.devnull, level="warning")
    say = progress or (lambda text: None)
    t_start = time.perf_counter()
    cfg, path = load_config("sim")
    recipe = load_recipe(recipe_name)
    with tempfile.TemporaryDirectory(dir=os.environ.get("CELL_BENCH_DIR")) as tmp:
        d = Path(tmp)
        say(f"trace durability: {parts} parts' trace writes three ways, and the disk's floors in {d}")
        durability = trace_durability(d, parts)
        if trace_only:
            return {"trace_durability": durability}
        # the machine is shared and noisy: the median of three sequential lots
        runs = []
        for k in range(3):
            say(
                f"lot {k + 1}/5: overhead, {parts} parts as fast as possible ({time.perf_counter() - t_start:.0f} s)"
            )
            s, wall = _lot(cfg, path, recipe, d / f"overhead-{k}.db", parts, 0.0, lookahead=False)
            st = s.controller.stats
            runs.append(((wall - st.device_s - st.vision_s) / parts * 1e3, st, wall))
        runs.sort(key=lambda r: r[0])
        overhead_ms, st, wall = runs[1]
        result = {
            "parts": parts,
            "overhead_ms_per_part": round(overhead_ms, 3),
            "overhead_ms_per_part_runs": [round(r[0], 3) for r in runs],
            "device_ms_per_part": round(st.device_s / parts * 1e3, 2),
            "vision_ms_per_part": round(st.vision_s / parts * 1e3, 2),
            "wall_s_fastest": round(wall, 2),
            "parts_per_min_fastest": round(parts / wall * 60, 1),
        }
        for n, lookahead in enumerate((True, False), start=4):
            say(
                f"lot {n}/5: throughput {'with' if lookahead else 'without'} look-ahead at time scale {time_scale} "
                f"({time.perf_counter() - t_start:.0f} s)"
            )
            s, wall = _lot(
                cfg, path, recipe, d / f"tp-{lookahead}.db", parts, time_scale, lookahead=lookahead
            )
            robot = s.sim.devices.robot
            sim_elapsed_s = wall / time_scale
            key = "lookahead" if lookahead else "sequential"
            result[f"throughput_{key}"] = {
                "parts_per_min": round(parts / sim_elapsed_s * 60, 2),
                "robot_bound_parts_per_min": round(parts / robot.busy_s * 60, 2),
                "ratio": round(robot.busy_s / sim_elapsed_s, 3),
                "background_feeder_actions": s.controller.stats.background_feeder_actions,
            }
        result["time_scale"] = time_scale
        result["trace_durability"] = durability
    say(f"done in {time.perf_counter() - t_start:.0f} s")
    return result
