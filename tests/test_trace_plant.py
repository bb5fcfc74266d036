"""A plant of cells on one trace database: migrations, the spool and its catch-up, grouped reports, HTML, CSV.

The PostgreSQL variants use the throwaway server of tests/conftest.py (skipped where PostgreSQL is not installed,
required in CI). The simulated-cell scenarios (three cells at once, the server stopped mid-lot) are slow.
"""

from __future__ import annotations

import csv
import json
import sqlite3
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import pytest
import sqlalchemy as sa
import yaml

from cell.cli import main
from cell.errors import InputError
from cell.report.production import Selection, build_report, group_report
from cell.trace import schema as ts
from cell.trace.db import SCHEMA_VERSION, TraceDB
from cell.trace.engine import make_engine, parse_target, upgrade
from cell.trace.legacy import SCHEMA_1, SCHEMA_2_ADDED
from cell.trace.sync import Forwarder
from cell.trace.writer import BEHIND_ALARM, TraceWriter

REPO = Path(__file__).resolve().parents[1]


def _schema_2_rows(conn) -> None:
    conn.exec_driver_sql(
        "INSERT INTO lots(lot_id, recipe_name, recipe_digest, t_started, ideal_cycle_s) VALUES ('OLD', 'ka-real', 'd', 1.0, 6.5)"
    )
    conn.exec_driver_sql(
        "INSERT INTO parts(part_id, lot_id, n, recipe_name, recipe_digest, verdict, status, t_created, t_updated)"
        " VALUES ('OLD-1', 'OLD', 1, 'ka-real', 'd', 'good', 'done', 2.0, 3.0)"
    )
    conn.exec_driver_sql(
        "INSERT INTO part_steps(id, part_id, step, t_start, t_end, ok) VALUES (7, 'OLD-1', 'pick', 2.0, 2.5, 1)"
    )
    conn.exec_driver_sql("INSERT INTO pallets(pallet_id, rows, cols, t_loaded) VALUES (1, 5, 8, 1.0)")
    conn.exec_driver_sql(
        "INSERT INTO pallet_slots(pallet_id, slot_row, slot_col, part_id, state, t) VALUES (1, 0, 0, 'OLD-1', 'occupied', 3.0)"
    )
    conn.exec_driver_sql(
        "INSERT INTO intents(id, lot_id, part_id, kind, t_intent, t_done, outcome) VALUES (4, 'OLD', 'OLD-1', 'place', 2.6, 3.0, 'placed')"
    )


def _make_schema_2(db: str) -> None:
    """A trace DB as today's cell (schema 2) leaves it: on SQLite the DDL the cell ran; on PostgreSQL the first
    two migrations."""
    target = parse_target(db)
    if target.path is not None:
        conn = sqlite3.connect(target.path)
        conn.executescript(SCHEMA_1 + SCHEMA_2_ADDED)
        conn.execute("INSERT INTO meta VALUES ('schema_version', '2')")
        conn.commit()
        conn.close()
    engine = make_engine(target)
    with engine.connect() as conn, conn.begin():
        if target.path is None:
            upgrade(conn, cell_id="x", target="0002")
        _schema_2_rows(conn)
    engine.dispose()


def test_db_upgrade_migrates_a_schema_2_db_in_place(trace_db, capsys):
    _make_schema_2(trace_db)
    assert main(["report", "--db", trace_db]) == 2
    assert (
        f"schema version 2, this cell reads {SCHEMA_VERSION}: run `cell db upgrade" in capsys.readouterr().err
    )
    assert main(["db", "upgrade", "--db", trace_db, "--cell", "press-7"]) == 0
    assert f"schema 2 -> {SCHEMA_VERSION}" in capsys.readouterr().out
    assert main(["db", "upgrade", "--db", trace_db]) == 0
    assert "already current" in capsys.readouterr().out
    with TraceDB(trace_db) as db:
        assert db.cell_id == "press-7" and db.schema_version == SCHEMA_VERSION
        assert [(p.part_id, p.verdict, p.cell_id) for p in db.parts()] == [("OLD-1", "good", "press-7")]
        assert db.part_steps(part_id="OLD-1")[0].duration_s == pytest.approx(0.5)
        assert db.pallet_map() == {(1, 0, 0): "OLD-1"}
        assert db.intents()[0].intent_id == 4 and db.physical_state().open_intent is None
        db.step("OLD-1", "inspect", 3.0, 3.5)  # ids go on after the migrated ones
        assert db.load_pallet(5, 8) == 2
        with db.reading() as conn:
            from alembic.autogenerate import compare_metadata
            from alembic.migration import MigrationContext

            diff = compare_metadata(MigrationContext.configure(conn), ts.metadata)
        flat = [x for d in diff for x in (d if isinstance(d, list) else [d])]
        # meta is schema 1's table, untouched: SQLite's legacy DDL let its key be NULL
        assert [x for x in flat if x[2] != "meta"] == [], "the migrated schema is the model"
    assert main(["report", "--db", trace_db, "--cell", "press-7", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["groups"][0]["cells"] == ["press-7"]


def test_an_unknown_newer_revision_is_refused(trace_db, capsys):
    TraceDB(trace_db).close()
    engine = make_engine(parse_target(trace_db))
    with engine.connect() as conn, conn.begin():
        conn.exec_driver_sql("UPDATE alembic_version SET version_num='0042'")
    engine.dispose()
    with pytest.raises(InputError, match="a newer program made it"):
        TraceDB(trace_db)
    assert main(["db", "upgrade", "--db", trace_db]) == 2
    assert "newer program" in capsys.readouterr().err


def _fill_cells(db: str, cells=("A", "B", "C"), parts=4, ideal=None) -> None:
    """Three cells' lots in one DB: cell k has k+1 lots of ``parts`` parts; every third part is a reject."""
    t = 1_800_000_000.0
    for k, cell in enumerate(cells):
        with TraceDB(db, cell_id=cell) as tdb:
            for lot_no in range(k + 1):
                lot = tdb.start_lot(
                    f"L{lot_no}", recipe_name=f"r{lot_no % 2}", recipe_digest="d", ideal_cycle_s=ideal, t=t
                )
                tdb.state_change(lot, 6, t, parts * 10.0, state_name="Execute")
                tdb.state_change(lot, 11, t + parts * 10.0, 5.0, state_name="Held")
                for n in range(1, parts + 1):
                    pid = tdb.new_part(lot, t=t + n)
                    tdb.step(pid, "pick", t + n, t + n + 2.0)
                    tdb.update_part(
                        pid,
                        verdict="reject" if n % 3 == 0 else "good",
                        status="done",
                        defects=["bent"] if n % 3 == 0 else None,
                    )
                tdb.raise_alarm(lot, "E_X", "fault", "x", t=t + 1)
                t += 3600.0 * 5


def test_same_lot_ids_in_many_cells_stay_apart_and_group_by_cell(trace_db, capsys):
    _fill_cells(trace_db)
    rows = {g.key: g for g in group_report(trace_db, "cell")}
    assert {k: (g.lots, g.parts, g.good, g.reject, g.alarms) for k, g in rows.items()} == {
        "A": (1, 4, 3, 1, 1), "B": (2, 8, 6, 2, 2), "C": (3, 12, 9, 3, 3),
    }  # fmt: skip
    assert rows["C"].oee.availability == pytest.approx(40 / 45) and rows["C"].oee.performance is None
    by_lot = group_report(trace_db, "lot")
    assert [(g.key, g.cells) for g in by_lot][:3] == [("L0", ("A",)), ("L0", ("B",)), ("L1", ("B",))]
    by_recipe = {g.key: g.parts for g in group_report(trace_db, "recipe")}
    assert by_recipe == {"r0": 4 * 4, "r1": 2 * 4}
    assert sum(g.parts for g in group_report(trace_db, "day")) == 24
    assert sum(g.parts for g in group_report(trace_db, "shift")) == 24
    sel = Selection(cell="C", since=1_800_000_000.0 + 3600 * 5 * 4, until=1_800_000_000.0 + 3600 * 5 * 5)
    assert [(g.key, g.parts) for g in group_report(trace_db, "lot", sel)] == [("L1", 4)]
    assert build_report(trace_db, "L2", cell="C").parts == 4
    with TraceDB(trace_db, cell_id="B") as db:
        assert [lot.lot_id for lot in db.lots()] == ["L0", "L1"] and db.max_part_number("L0") == 4
    assert main(["report", "--db", trace_db, "--group-by", "cell"]) == 0
    out = capsys.readouterr().out
    assert out.splitlines()[0].split()[:4] == ["cell", "cells", "lots", "parts"]
    assert [line.split()[0] for line in out.splitlines()[1:4]] == ["A", "B", "C"]
    assert main(["report", "--db", trace_db, "--lot", "L0", "--cell", "B"]) == 0
    assert "parts      4   good 3   reject 1" in capsys.readouterr().out


def test_an_impossible_performance_is_flagged_not_reported(trace_db, capsys):
    _fill_cells(trace_db, cells=("A",), parts=6, ideal=6.5)
    [g] = group_report(trace_db, "cell")
    assert g.oee.performance == pytest.approx(6.5 * 6 / 60) and g.oee.oee is not None and not g.oee.warnings
    [g] = group_report(trace_db, "cell", ideal_cycle_s=65.0)
    assert g.oee.performance == pytest.approx(6.5) and g.oee.oee is None
    assert "wrong" in g.oee.warnings[0] and "10.00 s per part" in g.oee.warnings[0]
    assert main(["report", "--db", trace_db, "--cell", "A", "--ideal-cycle-s", "65"]) == 0
    out = capsys.readouterr().out
    assert "650.0 %!" in out and "WRONG ideal cycle time" in out and "OEE        -" in out


def test_html_and_csv(trace_db, tmp_path, capsys):
    _fill_cells(trace_db, ideal=65.0)
    html_out, csv_dir = tmp_path / "r.html", tmp_path / "csv"
    argv = ["report", "--db", trace_db, "--group-by", "cell", "--html", str(html_out), "--csv", str(csv_dir)]
    assert main(argv) == 0
    page = html_out.read_text()
    assert page.count("<svg") == 6, "yield, OEE, Pareto, cycle histogram, step boxes, state timeline"
    for title in (
        "Yield per lot",
        "Defect Pareto",
        "Part cycle-time histogram",
        "Step times",
        "PackML state timeline",
    ):
        assert title in page or title.replace(" ", "&#160;") in page or title.split()[0] in page
    assert "wrong" in page and "<script" not in page
    with (csv_dir / "parts.csv").open() as f:
        parts = list(csv.DictReader(f))
    assert len(parts) == 24 and Counter(p["cell_id"] for p in parts) == {"A": 4, "B": 8, "C": 12}
    assert len({(p["cell_id"], p["part_id"]) for p in parts}) == 24
    assert (
        sum(1 for _ in (csv_dir / "steps.csv").open()) == 25
        and sum(1 for _ in (csv_dir / "alarms.csv").open()) == 7
    )
    assert main(["report", "--db", trace_db, "--html", str(tmp_path / "r.txt")]) == 2
    assert main(["report", "--db", trace_db, "--since", "yesterday"]) == 2
    assert "not a time" in capsys.readouterr().err


# --- the spool and the catch-up -------------------------------------------------------------------------------


def _counts(url: str, cell: str) -> dict[str, int]:
    with TraceDB(url, cell_id=cell, readonly=True) as db, db.reading() as conn:
        return {
            t.name: conn.execute(
                sa.select(sa.func.count()).select_from(t).where(t.c.cell_id == cell)
            ).scalar()
            for t in ts.CELL_TABLES
        }


def test_spool_buffers_while_the_server_is_away_and_catches_up_once(pg_server, pg_url, tmp_path):
    assert main(["db", "upgrade", "--db", pg_url]) == 0
    spool = tmp_path / "c1-spool.db"
    w = TraceWriter(pg_url, cell_id="c1", spool=spool, behind_alarm_s=0.3)
    assert w.start_source == "local"
    w.start_lot("L1", recipe_name="r", recipe_digest="d")
    for n in range(1, 4):
        w.new_part("L1", part_id=f"L1-{n}", status="picked")
        w.step(f"L1-{n}", "pick", 0.0, 1.0)
    assert w.sync(10)
    pg_server.stop()
    try:
        t0 = time.perf_counter()
        w.intend("L1", "L1-4", "pick")  # the write-ahead is committed on the cell's disk, server or not
        intend_s = time.perf_counter() - t0
        w.settle_intent("picked")
        w.new_part("L1", part_id="L1-4", status="picked")
        w.update_part("L1-4", verdict="good", status="done")
        deadline = time.monotonic() + 10
        while not w.sync_status().behind and time.monotonic() < deadline:
            time.sleep(0.05)
        status = w.sync_status()
        assert status.behind and not status.connected and status.pending >= 5
        assert intend_s < 1.0
        w.flush()
        assert [a.code for a in w.alarms(active_only=True)] == [BEHIND_ALARM]
    finally:
        pg_server.start()
    assert w.sync(15)
    w.flush()
    assert w.sync(15)
    w.close()
    local = _counts(str(spool), "c1")
    assert _counts(pg_url, "c1") == local and local["parts"] == 4 and local["intents"] == 1
    with TraceDB(pg_url, cell_id="c1", readonly=True) as db:
        behind = [a for a in db.alarms() if a.code == BEHIND_ALARM]
        assert len(behind) == 1 and behind[0].t_cleared is not None and behind[0].lot_id == "L1"
        assert db.part("L1-4").verdict == "good"
    # the same changes sent again (the cell died between the server's commit and the local delete) change nothing
    with TraceDB(spool, cell_id="c1", spool=True) as db, db.transaction():
        db._conn.execute(
            ts.outbox.insert().values(seq=1, change=json.dumps({"op": "insert", "table": "parts", "row": {}}))
        )
    fwd = Forwarder(spool, pg_url, "c1")
    assert fwd.send_once() == 0 and fwd.pending_count() == 0
    fwd.stop(0)
    assert _counts(pg_url, "c1") == local
    # a new cell PC (no spool) takes the cell's physical state from the server
    w2 = TraceWriter(pg_url, cell_id="c1", spool=tmp_path / "new-spool.db")
    assert (
        w2.start_source == "server"
        and w2.max_part_number("L1") == 4
        and w2.physical_state().gripper_part == "L1-4"
    )
    w2.close()


def test_a_server_back_only_at_close_gets_the_rows_and_the_cleared_behind_alarm(pg_server, pg_url, tmp_path):
    """The lot ends while the server is away; it is back when the cell closes its trace. Closing sends the
    spool, and the forwarder's catching up then clears TRACE_BEHIND: that clear reaches the server too."""
    assert main(["db", "upgrade", "--db", pg_url]) == 0
    spool = tmp_path / "c3-spool.db"
    w = TraceWriter(pg_url, cell_id="c3", spool=spool, behind_alarm_s=0.2, drain_timeout_s=15.0)
    w.start_lot("L3", recipe_name="r", recipe_digest="d")
    pg_server.stop()
    try:
        for n in range(1, 4):
            w.new_part("L3", part_id=f"L3-{n}", status="picked")
        deadline = time.monotonic() + 10
        while not w.sync_status().behind and time.monotonic() < deadline:
            time.sleep(0.05)
        assert w.sync_status().behind
        w.end_lot("L3", "complete")
    finally:
        pg_server.start()
    w.close()  # no sync first: the forwarder is between retries when the server comes back
    assert _counts(pg_url, "c3") == _counts(str(spool), "c3")
    with TraceDB(pg_url, cell_id="c3", readonly=True) as db:
        behind = [a for a in db.alarms() if a.code == BEHIND_ALARM]
        assert len(behind) == 1 and behind[0].t_cleared is not None


def test_a_cell_starts_with_the_server_away(pg_server, pg_url, tmp_path):
    assert main(["db", "upgrade", "--db", pg_url]) == 0
    pg_server.stop()
    try:
        w = TraceWriter(pg_url, cell_id="c2", spool=tmp_path / "s.db", drain_timeout_s=0.2)
        assert w.start_source == "unreachable"
        w.start_lot("L", recipe_name="r", recipe_digest="d")
        w.close()  # the spool keeps it
    finally:
        pg_server.start()
    w = TraceWriter(pg_url, cell_id="c2", spool=tmp_path / "s.db")
    assert w.start_source == "local" and w.sync_status().pending == 0
    w.close()
    assert _counts(pg_url, "c2")["lots"] == 1


def test_ten_writers_at_once_into_one_server(pg_url, tmp_path):
    assert main(["db", "upgrade", "--db", pg_url]) == 0

    def cell(k: int) -> None:
        w = TraceWriter(pg_url, cell_id=f"w{k}", spool=tmp_path / f"w{k}.db")
        w.start_lot("L", recipe_name="r", recipe_digest="d")
        for n in range(1, 21):
            with w.transaction():
                w.new_part("L", part_id=f"L-{n}", status="picked")
                w.step(f"L-{n}", "pick", 0.0, 1.0)
        w.close()

    threads = [threading.Thread(target=cell, args=(k,)) for k in range(10)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    rows = group_report(pg_url, "cell")
    assert [(g.key, g.parts) for g in rows] == [(f"w{k}", 20) for k in range(10)]


# --- simulated cells on a PostgreSQL server --------------------------------------------------------------------


def _cell_config(tmp_path: Path, name: str, url: str, **trace) -> Path:
    data = yaml.safe_load((REPO / "cells" / "sim.yaml").read_text())
    data["name"] = name
    data["trace"] = {"url": url, "spool": str(tmp_path / f"{name}-spool.db"), **trace}
    path = tmp_path / f"{name}.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


@pytest.mark.slow
def test_three_simulated_cells_run_lots_at_once_into_one_server(pg_url, tmp_path):
    assert main(["db", "upgrade", "--db", pg_url]) == 0
    procs = []
    for k, name in enumerate(("cell-a", "cell-b", "cell-c")):
        cfg = _cell_config(tmp_path, name, pg_url)
        argv = [sys.executable, "-m", "cell", "run", "--config", str(cfg), "--parts", str(6 + 2 * k), "--lot", "LOT-1",
                "--quiet", "--json", "--seed", str(k + 1), "--log", str(tmp_path / f"{name}.jsonl")]  # fmt: skip
        procs.append(
            subprocess.Popen(argv, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        )
    results = [p.communicate(timeout=600) for p in procs]
    for p, (_out, err) in zip(procs, results, strict=True):
        assert p.returncode == 0, err[-2000:]
    reports = [json.loads(out) for out, _ in results]
    rows = {g.key: g for g in group_report(pg_url, "cell")}
    assert sorted(rows) == ["cell-a", "cell-b", "cell-c"]
    for k, (name, rep) in enumerate(zip(("cell-a", "cell-b", "cell-c"), reports, strict=True)):
        g = rows[name]
        assert (g.lots, g.parts, g.good, g.reject) == (1, rep["parts"], rep["good"], rep["reject"])
        assert g.good + g.reject == 6 + 2 * k
    with TraceDB(pg_url, cell_id="cell-a", readonly=True) as db, db.reading() as conn:
        keys = conn.execute(sa.select(ts.parts.c.cell_id, ts.parts.c.part_id)).all()
    assert len(keys) == len(set(keys)) == sum(g.parts for g in rows.values()), "every part once"
    out = subprocess.run([sys.executable, "-m", "cell", "report", "--db", pg_url, "--group-by", "cell"],
                         cwd=REPO, capture_output=True, text=True, check=True).stdout  # fmt: skip
    assert [line.split()[0] for line in out.splitlines()[1:4]] == ["cell-a", "cell-b", "cell-c"]


@pytest.mark.slow
def test_server_stopped_mid_lot_the_lot_completes_and_the_rows_arrive(pg_server, pg_url, tmp_path):
    import asyncio

    from cell.config import load_config
    from cell.recipe import load_recipe
    from cell.session import open_session

    assert main(["db", "upgrade", "--db", pg_url]) == 0
    cfg, cfg_path = load_config(_cell_config(tmp_path, "cell-x", pg_url, behind_alarm_s=0.2))
    seen = {"stopped": None, "started": None, "behind": False}

    def progress(c) -> None:
        done = c.stats.good + c.stats.reject
        if done >= 3 and seen["stopped"] is None:
            pg_server.stop()
            seen["stopped"] = done
        elif done >= 9 and seen["started"] is None:
            seen["behind"] = c.trace.sync_status().behind
            pg_server.start()
            seen["started"] = done
        elif seen["stopped"] is not None and seen["started"] is None:
            time.sleep(0.05)  # the outage lasts a while: the simulated cell is much faster than a real one

    s = open_session(
        cfg, cfg_path, load_recipe("ka-real"), db_path=None, lot_id="LOT-OUT", parts=14, on_progress=progress
    )
    try:
        final = asyncio.run(s.run())
    finally:
        if seen["started"] is None:
            pg_server.start()
    assert final.label == "Complete" and seen["stopped"] == 3 and seen["behind"]
    books = s.sim.twin.conservation()
    local = _counts(str(s.db_path), "cell-x")
    server = _counts(pg_url, "cell-x")
    assert server == local, "every buffered row arrived, none twice"
    with TraceDB(pg_url, cell_id="cell-x", readonly=True) as db:
        verdicts = Counter(p.verdict for p in db.parts("LOT-OUT"))
        assert verdicts["good"] == books["pallet"] and verdicts["reject"] == books["reject_bin"]
        assert set(s.sim.twin.pallet_contents()) == set(db.pallet_map())
        behind = [a for a in db.alarms() if a.code == BEHIND_ALARM]
        assert behind and all(a.t_cleared is not None for a in behind)
        assert db.lot("LOT-OUT").end_state == "complete"


@pytest.mark.slow
def test_html_report_of_a_simulated_lot_renders_in_headless_chromium(tmp_path):
    import shutil

    chromium = shutil.which("chromium")
    if chromium is None:
        pytest.skip("Debian's chromium is not installed (apt-get install chromium)")
    shot = tmp_path / "shot.png"
    subprocess.run(
        ["sh", str(REPO / "scripts" / "report-screenshot.sh"), str(shot)], cwd=REPO, check=True, timeout=600
    )
    import numpy as np
    from PIL import Image

    img = np.asarray(Image.open(shot).convert("L"))
    assert img.shape == (2900, 1150)
    assert (img < 128).mean() > 0.02, "the page has text and charts, not a blank screen"
