"""Benchmark of the trace on PostgreSQL at plant scale.

* Fill: ``parts`` parts across ``cells`` cells (lots of 1000 parts, a part every 6.5 s, every 12th a reject with a
  defect, PackML state visits and an alarm per lot), bulk-loaded with COPY, then ANALYZE.
* Grouped report: ``group_report(url, "cell")``, what ``cell report --group-by cell`` prints; the median of three.
  Target: under 5 s for 1 million parts.
* The command against its query: ``cell report --group-by cell`` as a process (start-up, imports, connect, query,
  print) against the SQL it sends, captured once from the report's own reader and sent again by a bare psycopg
  process (start-up, the driver's import, connect, query); the median of three each, side by side. Target: the
  command within 1.5x of its query.
* Write rate: ``cells`` TraceWriters at once, each writing ``write_parts`` parts as the runner does (pick intent,
  part record, steps, place intent, settlement), through its spool and forwarder; the time until the server has
  them all. A cell makes a part every few seconds, so ``cells`` cells need about ``cells / 6.5`` parts/s.

Without ``--url`` a throwaway PostgreSQL server with durable settings (fsync on) is started in a temporary
directory and removed afterwards.
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import sqlalchemy as sa

from cell.logs import configure_logging
from cell.report.production import group_report
from cell.report.reader import TraceReader
from cell.trace import TraceWriter
from cell.trace.engine import make_engine, parse_target, upgrade
from cell.trace_target import APPLICATION_NAME, CONNECT_TIMEOUT_S

LOT_PARTS = 1000
CYCLE_S = 6.5
T0 = 1_780_000_000.0


def _fill(url: str, parts: int, cells: int) -> float:
    engine = make_engine(parse_target(url))
    t0 = time.perf_counter()
    per_cell = parts // cells
    with engine.connect() as conn:
        raw = conn.connection.driver_connection
        with raw.cursor() as cur:
            lot_cols = "cell_id, lot_id, recipe_name, recipe_digest, target_parts, ideal_cycle_s, t_started, t_ended, end_state"
            part_cols = "cell_id, part_id, lot_id, n, recipe_name, recipe_digest, verdict, defects_json, status, t_created, t_updated, t_done"
            sc_cols = "cell_id, id, lot_id, state, state_name, t_enter, duration_s"
            with cur.copy(f"COPY lots ({lot_cols}) FROM STDIN") as cp:
                for c in range(cells):
                    for k in range((per_cell + LOT_PARTS - 1) // LOT_PARTS):
                        t = T0 + k * LOT_PARTS * CYCLE_S * 1.1
                        cp.write_row((f"cell-{c:02d}", f"L{k:04d}", f"r{k % 3}", "d" * 64, LOT_PARTS, 6.0, t,
                                      t + LOT_PARTS * CYCLE_S * 1.05, "complete"))  # fmt: skip
            with cur.copy(f"COPY parts ({part_cols}) FROM STDIN") as cp:
                for c in range(cells):
                    cell = f"cell-{c:02d}"
                    for i in range(per_cell):
                        k, n = divmod(i, LOT_PARTS)
                        t = T0 + k * LOT_PARTS * CYCLE_S * 1.1 + n * CYCLE_S
                        reject = i % 12 == 0
                        cp.write_row((cell, f"L{k:04d}-{n + 1}", f"L{k:04d}", n + 1, f"r{k % 3}", "d" * 64,
                                      "reject" if reject else "good", '["tooth_short"]' if reject else None, "done",
                                      t, t + 6.0, t + 6.0))  # fmt: skip
            with cur.copy(f"COPY state_changes ({sc_cols}) FROM STDIN") as cp:
                for c in range(cells):
                    for k in range((per_cell + LOT_PARTS - 1) // LOT_PARTS):
                        t = T0 + k * LOT_PARTS * CYCLE_S * 1.1
                        for j, (state, name, dur) in enumerate(
                            ((2, "Starting", 5.0), (6, "Execute", LOT_PARTS * CYCLE_S), (11, "Held", 300.0))
                        ):
                            cp.write_row((f"cell-{c:02d}", k * 3 + j + 1, f"L{k:04d}", state, name, t, dur))
                            t += dur
            with cur.copy(
                "COPY alarms (cell_id, id, lot_id, code, category, message, t_raised, t_cleared) FROM STDIN"
            ) as cp:
                for c in range(cells):
                    for k in range((per_cell + LOT_PARTS - 1) // LOT_PARTS):
                        t = T0 + k * LOT_PARTS * CYCLE_S * 1.1 + 100.0
                        cp.write_row(
                            (
                                f"cell-{c:02d}",
                                k + 1,
                                f"L{k:04d}",
                                "HOPPER_EMPTY",
                                "starved",
                                "refill",
                                t,
                                t + 60,
                            )
                        )
        raw.commit()
        raw.autocommit = True
        raw.execute("ANALYZE")
    engine.dispose()
    return time.perf_counter() - t0


def _report_sql(url: str) -> list[tuple[str, tuple]]:
    """The statements (and their parameters) ``group_report(url, "cell")`` sends to the server, recorded by the
    report's own reader: the schema version read, the lots, the aggregates."""
    sent: list[tuple[str, tuple]] = []
    with TraceReader(url, record=sent) as reader:
        group_report(reader, "cell")
    return sent


#: The bare query as a process of its own: the interpreter's start, the driver's import and the connection (as
#: the report's reader makes it) are counted on both sides, so the ratio is what the command adds to its SQL.
_BARE_QUERY = """
import json, sys
import psycopg
job = json.load(sys.stdin)
with psycopg.connect(job["url"], **job["connect"]) as conn, conn.cursor() as cur:
    for statement, parameters in job["statements"]:
        if parameters:
            cur.execute(statement, parameters)
        else:
            cur.execute(statement)
        if cur.description is not None:
            cur.fetchall()
"""


def _command_vs_query(url: str, runs: int = 3) -> dict:
    """``cell report --group-by cell`` as a process against its own SQL sent by a bare psycopg process."""
    sent = _report_sql(url)
    job = json.dumps(
        {
            "url": parse_target(url).libpq_url,
            "connect": {"connect_timeout": CONNECT_TIMEOUT_S, "application_name": APPLICATION_NAME},
            "statements": sent,
        }
    )
    query_s, command_s = [], []
    for _ in range(runs):
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-c", _BARE_QUERY], input=job, text=True, check=True)
        query_s.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        subprocess.run(
            [sys.executable, "-m", "cell", "report", "--db", url, "--group-by", "cell"],
            check=True,
            stdout=subprocess.DEVNULL,
        )
        command_s.append(time.perf_counter() - t0)
    query, command = statistics.median(query_s), statistics.median(command_s)
    return {
        "statements": len(sent),
        "query_s": round(query, 3),
        "query_runs_s": [round(t, 3) for t in query_s],
        "command_s": round(command, 3),
        "command_runs_s": [round(t, 3) for t in command_s],
        "command_over_query": round(command / query, 2),
        "target_ratio": 1.5,
    }


def _write(url: str, cells: int, parts_each: int, spool_dir: Path) -> dict:
    def one_cell(k: int, out: dict) -> None:
        w = TraceWriter(url, cell_id=f"writer-{k:02d}", spool=spool_dir / f"w{k}.db", synchronous="NORMAL")
        w.start_lot("W1", recipe_name="r", recipe_digest="d" * 64, ideal_cycle_s=6.0)
        pallet = w.load_pallet(40, 40)
        for n in range(1, parts_each + 1):
            pid = f"W1-{n}"
            t = time.time()
            w.intend("W1", pid, "pick")  # waits for its commit, as in the runner
            with w.transaction():
                w.new_part("W1", part_id=pid, status="picked", pick_px=(1.0, 2.0))
                w.settle_intent("picked")
                w.step(pid, "identify", t, t)
                w.step(pid, "pick", t, t + 0.5)
            with w.transaction():
                w.update_part(pid, status="inspected", verdict="good", tooth_count=15)
                w.step(pid, "inspect", t + 0.5, t + 1.0)
            w.intend("W1", pid, "place", pallet_id=pallet, slot=divmod(n - 1, 40))
            with w.transaction():
                w.settle_intent("placed")
                w.update_part(pid, status="done", t_done=t + 1.5)
                w.step(pid, "palletize", t + 1.0, t + 1.5)
        out["local_s"] = time.perf_counter() - t_start
        w.sync(600)
        out["server_s"] = time.perf_counter() - t_start
        w.close()

    results = [dict() for _ in range(cells)]
    t_start = time.perf_counter()
    threads = [threading.Thread(target=one_cell, args=(k, results[k])) for k in range(cells)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    wall = max(r["server_s"] for r in results)
    total = cells * parts_each
    return {
        "cells": cells,
        "parts_each": parts_each,
        "parts_per_s_on_server": round(total / wall, 1),
        "parts_per_s_needed_by_the_cells": round(cells / CYCLE_S, 2),
        "local_commit_s_max": round(max(r["local_s"] for r in results), 2),
        "until_on_server_s": round(wall, 2),
    }


def run_trace_bench(
    url: str | None = None, parts: int = 1_000_000, cells: int = 10, write_parts: int = 200
) -> dict:
    configure_logging(os.devnull, level="warning")
    server = None
    if url is None:
        from cell.trace.pgserver import ThrowawayPostgres

        server = ThrowawayPostgres(durable=True).start()
        url = server.create_database("bench")
    try:
        engine = make_engine(parse_target(url))
        with engine.connect() as conn, conn.begin():
            upgrade(conn, cell_id="bench")
            if conn.execute(sa.text("SELECT count(*) FROM parts")).scalar():
                raise RuntimeError(f"{url}: the benchmark needs an empty trace DB")
        engine.dispose()
        fill_s = _fill(url, parts, cells)
        timings, rows = [], []
        for _ in range(3):
            t0 = time.perf_counter()
            rows = group_report(url, "cell")
            timings.append(time.perf_counter() - t0)
        versus = _command_vs_query(url)
        with tempfile.TemporaryDirectory() as tmp:
            writes = _write(url, cells, write_parts, Path(tmp))
        return {
            "parts": sum(r.parts for r in rows),
            "cells": len(rows),
            "fill_s": round(fill_s, 1),
            "fill_parts_per_s": round(parts / fill_s),
            "report_group_by_cell_s": round(statistics.median(timings), 3),
            "report_group_by_cell_runs_s": [round(t, 3) for t in timings],
            "report_target_s": 5.0,
            "report_command_vs_query": versus,
            "write": writes,
            "server": "throwaway (fsync on)" if server else str(parse_target(url)),
        }
    finally:
        if server is not None:
            server.stop(remove=True)
