"""Benchmark of a long lot on the in-process simulated cell: is the cost per part flat?

One lot of ``parts`` washers on the simulated cell (``cells/sim.yaml``) at time scale 0, look-ahead on, as
``cell run --sim`` runs it; the hopper is refilled by the config's simulated operator on HOPPER_EMPTY. The
wall time at every finished part gives the seconds per 100 parts over the first and the last ``window``
parts (500, or half the lot when it is shorter) and their ratio: 1.0 is a flat cost per part, the target is
within 1.5. The twin's surface population is sampled at every part too (it stays small when the decision
table purges piles; a growing pile is what made long lots slow). CPU per part: the cell process's (cell,
vision, trace, the twin's part physics, and the frames when they are rendered there) and the simulator's own
(rendering, in its render processes or in the cell's, and part physics, metered by the twin).

The frames are rendered in the cell's process, as ``cell run --sim`` renders them (its close-ups in the
twin's thread); ``render_process=True`` (``cell bench lot --render-process``) renders them in processes of
their own (``Twin.render_elsewhere``). That takes a third of the cell process's CPU off it, but at time scale 0
the cell waits for each frame it asks for: on a 2-core machine the lot's time either way stays within the
spread from one run to the next (README, Benchmarks). At the end the twin and the closed lot's trace must agree on where every washer is
(``twin_equals_db``).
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


def _per_100(times_s: list[float], lo: int, hi: int) -> float:
    """Seconds per 100 parts between part ``lo`` (0 = lot start) and part ``hi``."""
    start = 0.0 if lo == 0 else times_s[lo - 1]
    return (times_s[hi - 1] - start) / (hi - lo) * 100.0


def run_lot_bench(
    parts: int = 5000,
    recipe_name: str = "ka-real",
    seed: int | None = None,
    window: int = 500,
    *,
    render_process: bool = False,
) -> dict:
    """``render_process``: the twin renders the cameras' frames in processes of its own
    (``Twin.render_elsewhere``) instead of the cell's, as ``cell run --sim`` renders them."""
    if parts < 2:
        raise ValueError(f"parts = {parts}: the benchmark needs at least 2")
    configure_logging(os.devnull, level="warning")
    cfg, path = load_config("sim")
    recipe = load_recipe(recipe_name)
    times_s: list[float] = []
    surface_max = 0
    with tempfile.TemporaryDirectory() as tmp:
        s = open_session(
            cfg,
            path,
            recipe,
            db_path=Path(tmp) / "lot.db",
            lot_id="BENCH-LOT",
            parts=parts,
            seed=seed,
            time_scale=0.0,
        )
        twin = s.sim.twin
        if render_process:
            twin.render_elsewhere()
        t0 = time.perf_counter()
        cpu0 = time.process_time()

        def progress(controller) -> None:
            nonlocal surface_max
            done = controller.stats.parts_done
            while len(times_s) < done:
                times_s.append(time.perf_counter() - t0)
                surface_max = max(surface_max, len(twin.surface_parts()))

        s.controller.on_progress = progress
        final = asyncio.run(s.run_unattended())  # the lot also ends where it needs an operator
        total_s = time.perf_counter() - t0
        cpu_s = time.process_time() - cpu0
        sim_cpu = twin.sim_cpu.snapshot()
        where = twin.where()
        stats = s.controller.stats
        operator = s.controller.operator
        refills = operator.actions.count("refill_hopper") if operator is not None else 0
        twin.close()
        agree = twin_vs_db(twin, Path(tmp) / "lot.db")
    done = len(times_s)
    w = min(window, done // 2)
    result: dict = {
        "parts": parts,
        "parts_done": done,
        "end_state": final.label,
        "total_s": round(total_s, 1),
        "window_parts": w,
    }
    if w >= 1:
        first, last = _per_100(times_s, 0, w), _per_100(times_s, done - w, done)
        result |= {
            "first_s_per_100": round(first, 2),
            "last_s_per_100": round(last, 2),
            "ratio_last_first": round(last / first, 3) if first > 0 else None,
        }
    if done:
        sim_ms = {kind: round(1000 * sec / done, 2) for kind, (sec, _) in sorted(sim_cpu.items())}
        result |= {
            "cpu_ms_per_part": round(1000 * cpu_s / done, 1),
            "sim_cpu_ms_per_part": round(sum(sec for sec, _ in sim_cpu.values()) * 1000 / done, 1),
            "sim_cpu_ms_per_part_by_kind": sim_ms,
            "sim_calls_per_part": {kind: round(n / done, 2) for kind, (_, n) in sorted(sim_cpu.items())},
        }
    result |= {
        "surface_max_washers": surface_max,
        "surface_at_end": where.get("surface", 0),
        "purged": where.get("purged", 0),
        "hopper_refills": refills,
        "feeder_actions": dict(sorted(stats.feeder_actions.items())),
        "alarms": sorted({code for code, _ in s.controller.alarms}),
        "renders": "render processes" if render_process else "in the cell's process",
        **agree,
    }
    return result


def twin_vs_db(twin, db_path: Path) -> dict:
    """Where the twin says the washers are against where the closed lot's trace says (per place, and pallet
    slot by slot): ``twin_equals_db`` and, when they differ, what differs."""
    from cell.faults.inproc import db_places, twin_places
    from cell.faults.matrix import same_slots
    from cell.trace import TraceDB

    tw = twin_places(twin)
    with TraceDB(db_path, readonly=True) as db:
        dbp = db_places(db, tw["feeder"])
        slots_equal = same_slots(twin.pallet_contents(), db.pallet_map())
    differ = {
        place: {"twin": n, "db": dbp.get(place, 0)} for place, n in tw.items() if dbp.get(place, 0) != n
    }
    out: dict = {"twin_equals_db": not differ and slots_equal and bool(twin.conservation()["ok"])}
    if not out["twin_equals_db"]:
        out["twin_db_differ"] = {**differ, "pallet_slots_equal": slots_equal}
    return out
