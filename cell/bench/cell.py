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
* Trace CPU (:func:`trace_cpu`): the process's CPU per part for the cell's way (caller and writer thread, both
  cores' worth), against the floor of the same commits made with plain sqlite3 in the same directory (four
  FULL commits and one NORMAL commit per part: what durability itself costs); and the per-call breakdown, each
  call's CPU in one thread on a ``TraceDB`` (the writer's side of the calls, commits apart).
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


def _floors(d: Path, n: int = 100) -> dict:
    """The disk's floors in ``d``: ms per plain sqlite3 WAL commit (NORMAL, FULL; wall and CPU: each the least of
    three runs of ``n``, as the trace's own figure is the least of its three) and per small synced write."""
    out = {}
    for level in ("NORMAL", "FULL"):
        path = d / f"floor-{level}.db"
        conn = sqlite3.connect(path, isolation_level=None)
        conn.execute("PRAGMA journal_mode=WAL")
        conn.execute(f"PRAGMA synchronous={level}")
        conn.execute("CREATE TABLE t (id INTEGER PRIMARY KEY, v TEXT)")
        runs = []
        for rep in range(3):
            t0, c0 = time.perf_counter(), time.thread_time()
            for k in range(n):
                conn.execute("BEGIN IMMEDIATE")
                conn.execute("INSERT INTO t (v) VALUES (?)", (f"row {rep} {k}",))
                conn.execute("COMMIT")
            runs.append(((time.perf_counter() - t0) / n * 1e3, (time.thread_time() - c0) / n * 1e3))
        out[f"sqlite_commit_{level.lower()}_ms"] = round(min(r[0] for r in runs), 3)
        out[f"sqlite_commit_{level.lower()}_cpu_ms"] = round(min(r[1] for r in runs), 3)
        conn.close()
    fd = os.open(d / "floor.sync", os.O_RDWR | os.O_CREAT, 0o644)
    t0 = time.perf_counter()
    for k in range(n):
        os.pwrite(fd, b"x" * 512, (k % 2) * 512)
        os.fdatasync(fd)
    out["fdatasync_512b_ms"] = round((time.perf_counter() - t0) / n * 1e3, 3)
    os.close(fd)
    return out


#: A good washer's tooth measurements as inspection records them (15 teeth)
TEETH = [{"angle_deg": k * 24.0, "length_mm": 1.2, "width_mm": 0.8, "ok": True} for k in range(15)]


#: Commits of a part's trace as the controller's calls reach the writer (:func:`_trace_part`): three batches, each
#: with an intent or a settle, so FULL. The bench counts the writer's commits and prints them beside.
FULL_COMMITS_PER_PART, NORMAL_COMMITS_PER_PART = 3, 0


def _trace_part(w: TraceWriter, lot: str, n: int, pallet: int, slot: tuple[int, int]) -> float:
    """The trace calls of part ``n`` in the batches the controller's calls reach the writer in (counted on lots at
    time scale 1 and 0.2: three a part, each with an intent or a settle, so each FULL): the last part's
    placement settled with this part's pick intent, the pick's record, the inspection's record with the place
    intent. A batch's deferred writes are queued just before its intent, which waits; the writer takes both (the
    caller holds the GIL until it waits, as the controller's loop does). Each batch is committed before the next
    (the motions between them give the writer that time); :func:`_trace_lot` settles the last part. Returns the
    wall time the two intents waited (with the batches they closed), in s."""
    pid = f"{lot}-{n:05d}"
    if n > 1:
        _settle_placed(w, f"{lot}-{n - 1:05d}", pallet, (slot[0] - 1, slot[1]))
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
        w.update_part(pid, verdict="good", defects=[], teeth=TEETH, tooth_count=15, status="inspected")
        w.step(pid, "inspect", 2.0, 3.0)
    t0 = time.perf_counter()
    w.intend(lot, pid, "place", pallet_id=pallet, slot=slot)
    return waited + time.perf_counter() - t0


def _settle_placed(w: TraceWriter, pid: str, pallet: int, slot: tuple[int, int]) -> None:
    with w.transaction():
        w.settle_intent("placed")
        w.update_part(pid, status="done", pallet_id=str(pallet), slot_row=slot[0], slot_col=slot[1])
        w.step(pid, "palletize", 3.0, 4.0)


def _trace_lot(w: TraceWriter, lot: str, parts: int, pallet: int) -> float:
    """:func:`_trace_part` of ``parts`` parts in column 0 of ``pallet``, the last one settled and committed;
    the intents' wait, in s."""
    waited = sum(_trace_part(w, lot, n, pallet, (n - 1, 0)) for n in range(1, parts + 1))
    _settle_placed(w, f"{lot}-{parts:05d}", pallet, (parts - 1, 0))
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
            t0 = time.perf_counter()
            waited = _trace_lot(w, "B", parts, pallet)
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
    # a part's durable commits, each one FULL commit
    result["durable_floor_ms_per_part"] = round(FULL_COMMITS_PER_PART * floors["sqlite_commit_full_ms"], 3)
    result["durable_cost_ms_per_part"] = round(durable - result["normal_only"]["ms_per_part"], 3)
    result["durable_cost_vs_floor"] = round(
        result["durable_cost_ms_per_part"] / result["durable_floor_ms_per_part"], 2
    )
    result["event_loop_stall_per_intent"] = _loop_block(d)
    return result


def _per_call(d: Path, parts: int) -> dict:
    """CPU per part of each trace call, in one thread on a ``TraceDB`` as the writer thread applies them (the
    groups' commits timed apart, FULL where the writer makes them FULL)."""
    from cell.trace.db import TraceDB
    from cell.trace.mark import MarkFile, known_mark, mark_path

    db = TraceDB(d / "trace-calls.db", cell_id="bench", synchronous="NORMAL")
    mark = MarkFile(mark_path(d / "trace-calls.db"), sync=False)
    db.start_lot("C", recipe_name="r", recipe_digest="d" * 64, target_parts=parts)
    pallet = db.load_pallet(parts, 1)
    cpu: dict[str, float] = {}

    def timed(name: str, fn, *args, **kwargs):
        c0 = time.thread_time()
        out = fn(*args, **kwargs)
        cpu[name] = cpu.get(name, 0.0) + time.thread_time() - c0
        return out

    class group:  # one writer batch: FULL and marked when durable, like TraceWriter._commit
        def __init__(self, durable: bool) -> None:
            self.durable = durable
            self.tx = db.transaction()

        def __enter__(self):
            timed("synchronous_switch", db.set_synchronous, "FULL" if self.durable else "NORMAL")
            self.tx.__enter__()

        def __exit__(self, *exc):
            # read and framed in the transaction, written after the commit, as the writer does
            m = timed("mark", lambda: mark.frame(known_mark(db))) if self.durable else None
            timed("commit_full" if self.durable else "commit_normal", self.tx.__exit__, *exc)
            if m is not None:
                timed("mark", mark.put, m)

    def settle_placed(n: int) -> None:
        pid = f"C-{n:05d}"
        timed("settle_intent", db.settle_intent, "placed")
        timed("update_part", db.update_part, pid, status="done", pallet_id=str(pallet), slot_row=n - 1)
        timed("step", db.step, pid, "palletize", 3.0, 4.0)

    # the batches of _trace_part
    detail = {"status": "picked", "recipe_name": "r", "pick_px": [1.0, 2.0], "pick_robot": [1.0] * 6}
    for n in range(1, parts + 1):
        pid = f"C-{n:05d}"
        with group(True):
            if n > 1:
                settle_placed(n - 1)
            timed("intend", db.intend, "C", pid, "pick", detail=detail)
        with group(True):
            timed("new_part", db.new_part, "C", part_id=pid, status="picked", pick_px=(1.0, 2.0))
            timed("settle_intent", db.settle_intent, "picked")
            timed("step", db.step, pid, "identify", 1.0, 1.0)
            timed("step", db.step, pid, "pick", 1.0, 2.0)
        with group(True):
            timed(
                "update_part",
                db.update_part,
                pid,
                verdict="good",
                defects=[],
                teeth=TEETH,
                tooth_count=15,
                status="inspected",
            )
            timed("step", db.step, pid, "inspect", 2.0, 3.0)
            timed("intend", db.intend, "C", pid, "place", pallet_id=pallet, slot=(n - 1, 0))
    with group(True):
        settle_placed(parts)
    mark.close()
    db.close()
    out = {name: round(v / parts * 1e3, 3) for name, v in sorted(cpu.items())}
    out["total"] = round(sum(cpu.values()) / parts * 1e3, 3)
    return out


def trace_cpu(d: Path, parts: int = 200, floors: dict | None = None) -> dict:
    """CPU per part of the cell's trace (all threads of the process: the controller's calls and the writer),
    the floor of its commits made with plain sqlite3 in the same directory, their difference and ratio; the
    fastest of three runs (a shared machine only ever adds). And the per-call breakdown."""
    floors = floors or _floors(d)
    floor_cpu = (
        FULL_COMMITS_PER_PART * floors["sqlite_commit_full_cpu_ms"]
        + NORMAL_COMMITS_PER_PART * floors["sqlite_commit_normal_cpu_ms"]
    )
    floor_wall = (
        FULL_COMMITS_PER_PART * floors["sqlite_commit_full_ms"]
        + NORMAL_COMMITS_PER_PART * floors["sqlite_commit_normal_ms"]
    )
    runs = []
    for rep in range(3):
        w = TraceWriter(d / f"trace-cpu-{rep}.db", cell_id="bench", synchronous="NORMAL")
        w.start_lot("B", recipe_name="r", recipe_digest="d" * 64, target_parts=parts)
        pallet = w.load_pallet(parts, 1)
        w.flush()
        before = dict(w.commits)
        c0, t0 = time.process_time(), time.perf_counter()
        _trace_lot(w, "B", parts, pallet)
        runs.append(((time.process_time() - c0) / parts * 1e3, (time.perf_counter() - t0) / parts * 1e3))
        counted = {level: round((n - before[level]) / parts, 2) for level, n in w.commits.items()}
        w.close()
    cpu_ms, wall_ms = min(runs)
    return {
        "parts": parts,
        "trace_cpu_ms_per_part": round(cpu_ms, 3),
        "trace_cpu_ms_per_part_runs": [round(r[0], 3) for r in runs],
        "trace_wall_ms_per_part": round(wall_ms, 3),
        "commit_floor_cpu_ms_per_part": round(floor_cpu, 3),
        "commit_floor_wall_ms_per_part": round(floor_wall, 3),
        "commits_per_part": f"{FULL_COMMITS_PER_PART} FULL + {NORMAL_COMMITS_PER_PART} NORMAL",
        "commits_per_part_counted": counted,  # the writer's own count in the last run
        "trace_cpu_over_floor_ms_per_part": round(cpu_ms - floor_cpu, 3),
        "trace_cpu_vs_floor": round(cpu_ms / floor_cpu, 2) if floor_cpu else None,
        "per_call_cpu_ms_per_part": _per_call(d, parts),
    }


def _record_robot(robot, timeline: list, feeder_wait_s) -> None:
    """Each motion and gripper action of the simulated robot as (host start, host end, gripper open or None
    for a motion, the robot's feeder waits so far in s: ``feeder_wait_s()``) in ``timeline``."""
    move_to, gripper = robot.move_to, robot.gripper

    async def timed_move_to(pose, *, straight: bool = False):
        t0 = time.perf_counter()
        try:
            return await move_to(pose, straight=straight)
        finally:
            timeline.append((t0, time.perf_counter(), None, feeder_wait_s()))

    async def timed_gripper(open_: bool):
        t0 = time.perf_counter()
        try:
            return await gripper(open_)
        finally:
            timeline.append((t0, time.perf_counter(), open_, feeder_wait_s()))

    robot.move_to, robot.gripper = timed_move_to, timed_gripper


def _lot(cfg, path, recipe, db: Path, parts: int, time_scale: float, lookahead: bool, timeline=None):
    s = open_session(
        cfg, path, recipe, db_path=db, lot_id=db.stem, parts=parts, time_scale=time_scale, lookahead=lookahead
    )
    # A sequential run measures the orchestration: the twin must not render close-ups on another thread meanwhile.
    s.sim.twin.prerender_closeups = lookahead
    if timeline is not None:
        _record_robot(s.sim.devices.robot, timeline, lambda: s.controller.core.counts.feeder_wait_s)
    t0 = time.perf_counter()
    final = asyncio.run(s.run())
    wall = time.perf_counter() - t0
    if final.label != "Complete":
        raise RuntimeError(f"benchmark lot ended {final.label}: {s.controller.alarms}")
    return s, wall


def _cycles(s, timeline: list, time_scale: float) -> dict:
    """The production cycles alone: from the first grip of a washer to the last, so the lot's start (reset, the
    first dispense and image) and end are outside. The robot-bound time in that window is the robot's motions
    and gripper actions plus the recipe's dwell after each grip (``robot.settle_s``: the robot holds still by
    the recipe, so it belongs to the robot's cycle); the rest is the robot waiting for the cell, of which
    ``feeder_wait_s_in_cycles`` for the feeder (its motions and images the robot waited for)."""
    grip_open = s.controller.settings.grip_with_open
    grips = [(t1, waited) for _t0, t1, open_, waited in timeline if open_ is grip_open]
    if len(grips) < 2:
        return {}
    (start, waited_at_start), (end, waited_at_end) = grips[0], grips[-1]
    busy = sum(min(t1, end) - max(t0, start) for t0, t1, _, _ in timeline if t1 > start and t0 < end)
    dwell = (len(grips) - 1) * s.controller.settings.gripper_settle_s * time_scale
    window = end - start
    feeder_wait = waited_at_end - waited_at_start
    return {
        "cycles": len(grips) - 1,
        "cycle_s": round(window / (len(grips) - 1) / time_scale, 3),
        "robot_bound_cycle_s": round((busy + dwell) / (len(grips) - 1) / time_scale, 3),
        "cycle_ratio": round((busy + dwell) / window, 3),
        "dwell_s_per_cycle": s.controller.settings.gripper_settle_s,
        "feeder_wait_s_in_cycles": round(feeder_wait / time_scale, 3),
        "feeder_wait_share_of_cycles": round(feeder_wait / window, 4),
    }


def _throughput(s, parts: int, wall_s: float, time_scale: float) -> dict:
    """A lot's throughput against the robot-bound limit. The elapsed time is the host's wall time divided by
    the time scale: at time scale 1 that is the cell's own time (the host's work, rendering and vision,
    counts once, as it would on the cell's computer); below 1 the host's work weighs 1/scale times."""
    robot = s.sim.devices.robot
    st = s.controller.stats
    elapsed_s = wall_s / time_scale
    feeder = sum(st.feeder_actions.values())
    wait_s = getattr(st, "feeder_wait_s", None)  # (absent before the robot's waits were counted)
    return {
        "time_scale": time_scale,
        "elapsed_s": round(elapsed_s, 2),
        "parts_per_min": round(parts / elapsed_s * 60, 2),
        "robot_bound_parts_per_min": round(parts / robot.busy_s * 60, 2),
        "ratio": round(robot.busy_s / elapsed_s, 3),
        "feeder_actions": feeder,
        "background_feeder_actions": st.background_feeder_actions,
        "robot_waited_for_feeder_s": None if wait_s is None else round(wait_s / time_scale, 3),
        "robot_wait_share_of_lot": None if wait_s is None else round(wait_s / wall_s, 4),
    }


def run_throughput_bench(parts: int = 20, time_scale: float = 1.0, recipe_name: str = "ka-real") -> dict:
    """One lot with the look-ahead on at ``time_scale`` (1: the cell's own time), against the robot-bound
    limit, with the robot's waits for the feeder."""
    configure_logging(os.devnull, level="warning")
    cfg, path = load_config("sim")
    recipe = load_recipe(recipe_name)
    timeline: list = []
    with tempfile.TemporaryDirectory(dir=os.environ.get("CELL_BENCH_DIR")) as tmp:
        s, wall = _lot(
            cfg, path, recipe, Path(tmp) / "tp.db", parts, time_scale, lookahead=True, timeline=timeline
        )
        return {"parts": parts} | _throughput(s, parts, wall, time_scale) | _cycles(s, timeline, time_scale)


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
        say(f"trace CPU: {5 * parts} parts' trace writes, per call and against the commit floor")
        cpu = trace_cpu(d, 5 * parts, durability["floors"])
        if trace_only:
            return {"trace_cpu": cpu, "trace_durability": durability}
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
            key = "lookahead" if lookahead else "sequential"
            result[f"throughput_{key}"] = _throughput(s, parts, wall, time_scale)
        result["time_scale"] = time_scale
        result["trace_cpu"] = cpu
        result["trace_durability"] = durability
    say(f"done in {time.perf_counter() - t_start:.0f} s")
    return result
