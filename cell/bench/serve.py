"""`cell bench serve`: a soak of `cell serve` on the in-process simulated cell: orders queued with recipes
alternating, run one after the other in one service; per lot its time, the changeover time and the process's
resident memory, and whether the twin and the trace agree at the end. A hold (a lot's feeder that the
decision table did not clear in its flip budget, say) is answered as the alarm table tells the operator,
Unhold, and listed with its alarm: the soak goes on and says how often a person was needed."""

from __future__ import annotations

import asyncio
import tempfile
import time
from pathlib import Path


def _rss_mb() -> float:
    """The resident set of this process now (Linux /proc), MB."""
    pages = int(Path("/proc/self/statm").read_text().split()[1])
    import os

    return pages * os.sysconf("SC_PAGE_SIZE") / 1e6


def run_serve_bench(*, orders: int, parts: int, recipes: tuple[str, ...], progress=None) -> dict:
    from cell.config import load_config
    from cell.core.packml import Command, State
    from cell.servers import Listen
    from cell.service import open_service, serve
    from cell.trace import TraceDB, resolve

    cfg, path = load_config("sim")
    with tempfile.TemporaryDirectory(prefix="bench-serve-") as tmp:
        db = Path(tmp) / "cell.db"
        where = resolve(db, cell_id=cfg.name, trace_cfg=cfg.trace)
        session, service = open_service(cfg, path, where, recipe_name=recipes[0], time_scale=0.0)
        c = session.controller
        lots: list[dict] = []
        holds: list[dict] = []

        async def main():
            for i in range(orders):
                service.desk.submit(
                    {"lot_id": f"SOAK-{i + 1:03d}", "recipe": recipes[i % len(recipes)], "quantity": parts},
                    "bench",
                )
            runner = asyncio.create_task(serve(session, service, None, Listen()))
            await asyncio.sleep(0)
            c.send(Command.RESET, source="bench")
            t_lot = time.perf_counter()
            while len(service.lots_done) < orders and not runner.done():
                await asyncio.sleep(0.2)
                if c.state == State.HELD:
                    code = c.alarms[-1][0] if c.alarms else None
                    holds.append({"lot": session.lot_id, "alarm": code, "parts_done": c.stats.parts_done})
                    if progress:
                        progress(f"held: {holds[-1]}; Unhold")
                    await c.send(Command.UNHOLD, source="bench")
                if len(service.lots_done) > len(lots):
                    now = time.perf_counter()
                    lots.append(
                        {
                            "lot": service.lots_done[-1],
                            "s": round(now - t_lot, 2),
                            "rss_mb": round(_rss_mb(), 1),
                        }
                    )
                    t_lot = now
                    if progress:
                        progress(f"{lots[-1]}")
            c.shutdown()
            await runner

        t0 = time.perf_counter()
        asyncio.run(main())
        wall_s = time.perf_counter() - t0
        books = session.sim.twin.conservation()
        with TraceDB(db, readonly=True) as trace:
            done = [p for p in trace.parts() if p.status == "done"]
            slots = trace.pallet_map()
        all_orders = service.book.recent(orders)
        service.book.close()
    rss = [x["rss_mb"] for x in lots]
    return {
        "orders": orders,
        "parts_per_order": parts,
        "recipes": list(recipes),
        "completed": sum(o.state == "complete" for o in all_orders),
        "wall_s": round(wall_s, 1),
        "lot_s": [x["s"] for x in lots],
        "changeover_s": [
            round(o.changeover_s, 3) for o in reversed(all_orders) if o.changeover_s is not None
        ],
        "holds_unheld": holds,
        "rss_mb_first_last_max": [rss[0], rss[-1], max(rss)] if rss else [],
        "twin_equals_db": bool(books["ok"])
        and books["pallet"] == len(slots)
        and books["pallet"] + books["reject_bin"] == len(done),
    }
