"""Benchmark of the cell's orchestration on the simulated cell.

* Overhead: lots (median of three) at time scale 0 with the look-ahead off, so every step runs one after the other and the
  wall time splits exactly into simulated device operations (rendering included), vision, and the rest:
  the state machine, decisions, trace writes and logs. That rest, per part, is the orchestration overhead.
* Throughput: a lot at a small time scale (motions take their modelled time, scaled) with the look-ahead on,
  compared with the robot-bound limit: the robot's modelled busy time (motions and gripper) per part.
  ratio = robot busy time / elapsed simulated time; 1.0 means the robot never waited for the feeder or vision.
"""

from __future__ import annotations

import asyncio
import os
import tempfile
import time
from pathlib import Path

from cell.config import load_config
from cell.logs import configure_logging
from cell.recipe import load_recipe
from cell.session import open_session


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
    parts: int = 40, time_scale: float = 0.2, recipe_name: str = "ka-real", progress=None
) -> dict:
    """``progress(text)``, when given, is told before each of the five lots and after the last (a benchmark
    takes minutes: the operator sees which lot runs)."""
    configure_logging(os.devnull, level="warning")
    say = progress or (lambda text: None)
    t_start = time.perf_counter()
    cfg, path = load_config("sim")
    recipe = load_recipe(recipe_name)
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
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
    say(f"done in {time.perf_counter() - t_start:.0f} s")
    return result
