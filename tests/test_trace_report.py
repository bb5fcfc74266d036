"""Trace DB (parts exactly once, strict fields, transactions, durability) and the report / OEE, on both engines
(``trace_db``: a SQLite file, then a database on the throwaway PostgreSQL server)."""

from __future__ import annotations

import json
import sqlite3
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest
import sqlalchemy as sa

from adapters.protocols import Pose
from cell.cli import main
from cell.core.packml import Command, PackMLMachine, State
from cell.errors import InputError
from cell.report.production import build_report, format_report, percentile
from cell.trace import schema as ts
from cell.trace.db import SCHEMA_VERSION, TraceDB, TraceError


class FakeClock:
    def __init__(self, t: float = 1000.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t

    def advance(self, dt_s: float) -> None:
        self.t += dt_s


@dataclass(frozen=True)
class Tooth:
    start_deg: float
    stop_deg: float
    width_deg: float
    length_px: float
    length_mm: float


PICK_S = [2.0, 2.0, 2.0, 3.0, 4.0, 5.0]
VERDICTS = ["good", "good", "reject", "good", "reject", "lost"]
DEFECTS = {2: ["tooth_short", "tooth_bent"], 4: [{"kind": "tooth_short", "tooth": 3}]}


def fill(db_path: str) -> tuple[str, list[str]]:
    """One lot run through the PackML machine: 6 parts, a hold in the middle, two alarms."""
    clock = FakeClock()
    db = TraceDB(db_path, clock=clock)
    m = PackMLMachine(clock=clock)
    lot = db.start_lot(
        "LOT1",
        recipe_name="ka-20",
        recipe_digest="d" * 64,
        model_version="orient-1",
        target_parts=6,
        ideal_cycle_s=10.0,
    )
    m.add_listener(db.state_listener(lot, m))
    clock.advance(1)
    m.command(Command.RESET)
    clock.advance(1)
    m.event("SC")
    clock.advance(2)
    m.command(Command.START)
    clock.advance(1)
    m.event("SC")  # Execute from t = 1005
    part_ids = []
    t = clock.t
    for i, (pick_s, verdict) in enumerate(zip(PICK_S, VERDICTS, strict=True)):
        with db.transaction():
            pid = db.new_part(lot, feeder_image_ref=f"feeder/{i}.png", pick_px=(100 + i, 200), t=t)
            db.step(pid, "feed", t, t + 1.0)
            db.step(pid, "pick", t + 1.0, t + 1.0 + pick_s, ok=verdict != "lost", detail={"attempt": 1})
        fields = {"verdict": verdict, "status": {"good": "done", "reject": "done", "lost": "lost"}[verdict]}
        if verdict == "good":
            fields.update(pallet_id="P1", slot_row=0, slot_col=i)
        elif verdict == "reject":
            fields["reject_bin"] = "reject"
        if verdict != "lost":
            db.step(pid, "inspect", t + 1.0 + pick_s, t + 2.5 + pick_s)
            fields["teeth"] = [Tooth(0.0, 11.0, 11.0, 38.0, 1.3)]
            fields["pick_robot"] = Pose(10.0, -600.0 + i, 65.0)
            fields.update(tooth_count=15, t_done=t + 9.0)
        if i in DEFECTS:
            fields["defects"] = DEFECTS[i]
        db.update_part(pid, **fields)
        part_ids.append(pid)
        t += 10.0
        if i == 2:
            clock.t = 1005.0 + 60.0  # 60 s of Execute so far
            m.command(Command.HOLD)
            a = db.raise_alarm(lot, "E_PICK", "quality", "pick failed twice", part_id=pid, t=clock.t)
            clock.advance(1)
            m.event("SC")
            clock.advance(8)
            db.clear_alarm(a, t=clock.t)
            m.command(Command.UNHOLD)
            clock.advance(1)
            m.event("SC")
            t = clock.t
    clock.t = 1005.0 + 60.0 + 10.0 + 30.0  # another 30 s of Execute
    db.raise_alarm(lot, "W_HOPPER", "starved", "hopper low", t=clock.t)
    m.event("complete")
    clock.advance(1)
    m.event("SC")
    db.end_lot(lot, m.state.label, t=clock.t)
    db.close()
    return lot, part_ids


@pytest.fixture
def filled(trace_db: str) -> tuple[str, str, list[str]]:
    path = trace_db
    lot, ids = fill(path)
    return path, lot, ids


def test_parts_recorded_exactly_once(filled):
    path, lot, ids = filled
    assert ids == [f"{lot}-{n}" for n in range(1, 7)]
    with TraceDB(path) as db:
        parts = db.parts(lot)
        assert [p.part_id for p in parts] == ids
        assert [p.verdict for p in parts] == VERDICTS
        p = parts[0]
        assert (p.recipe_name, p.recipe_digest, p.model_version) == ("ka-20", "d" * 64, "orient-1")
        assert p.pick_px == (100.0, 200.0) and p.pick_robot == (10.0, -600.0, 65.0, 0.0, 180.0, 0.0)
        assert p.teeth == [
            {"start_deg": 0.0, "stop_deg": 11.0, "width_deg": 11.0, "length_px": 38.0, "length_mm": 1.3}
        ]
        assert parts[5].pick_robot is None and parts[5].status == "lost"
        assert parts[4].defects == [{"kind": "tooth_short", "tooth": 3}]
        assert (parts[3].pallet_id, parts[3].slot_row, parts[3].slot_col) == ("P1", 0, 3)
        assert (parts[2].reject_bin, parts[2].tooth_count) == ("reject", 15)
        assert parts[2].t_done == pytest.approx(1034.0)
        # the primary key refuses a second record of the same part
        with pytest.raises(sa.exc.IntegrityError), db.transaction():
            db._conn.execute(
                sa.insert(ts.parts).values(
                    cell_id=db.cell_id, part_id=ids[0], lot_id=lot, n=99, recipe_name="x", recipe_digest="y",
                    t_created=0, t_updated=0,
                )
            )  # fmt: skip
        # numbering is per lot
        lot2 = db.start_lot(recipe_name="ka-15", recipe_digest="e" * 64)
        assert db.new_part(lot2) == f"{lot2}-1"
        assert db.parts(lot2)[0].recipe_name == "ka-15"
        assert len(db.parts()) == 7


def test_lot_steps_alarms_states_recorded(filled):
    path, lot, ids = filled
    with TraceDB(path, readonly=True) as db:
        info = db.lot(lot)
        assert (info.target_parts, info.end_state, info.ideal_cycle_s) == (6, "Complete", 10.0)
        assert info.t_ended == pytest.approx(1106.0)
        steps = db.part_steps(part_id=ids[0])
        assert [s.step for s in steps] == ["feed", "pick", "inspect"]
        assert steps[1].detail == {"attempt": 1} and steps[1].duration_s == pytest.approx(2.0)
        alarms = db.alarms(lot)
        assert [(a.code, a.part_id, a.t_cleared is None) for a in alarms] == [
            ("E_PICK", ids[2], False),
            ("W_HOPPER", None, True),
        ]
        assert [a.code for a in db.alarms(lot, active_only=True)] == ["W_HOPPER"]
        states = db.state_changes(lot)
        assert [(s.state_name, s.duration_s) for s in states] == [
            ("Stopped", 1.0),
            ("Resetting", 1.0),
            ("Idle", 2.0),
            ("Starting", 1.0),
            ("Execute", 60.0),
            ("Holding", 1.0),
            ("Held", 8.0),
            ("Unholding", 1.0),
            ("Execute", 30.0),
            ("Completing", 1.0),
        ]
        assert states[4].state == State.EXECUTE and states[4].t_enter == pytest.approx(1005.0)
        assert states[4].step == "feed"  # the step Execute was left from


def test_report_numbers(filled):
    path, lot, _ = filled
    r = build_report(path, lot)
    assert (r.parts, r.good, r.reject, r.lost, r.unknown) == (6, 3, 2, 1, 0)
    assert r.yield_frac == pytest.approx(0.5)
    assert r.defect_pareto == [("tooth_short", 2), ("tooth_bent", 1)]
    assert set(r.step_times) == {"feed", "pick", "inspect"}
    pick = r.step_times["pick"]
    assert (pick.n, pick.median_s, pick.p95_s) == (6, 2.5, pytest.approx(4.75))
    assert pick.ok_frac == pytest.approx(5 / 6)
    assert r.step_times["feed"].median_s == pytest.approx(1.0)
    # run time = Execute 90 s; planned = everything but Stopped/Idle/Complete = 1+1+90+1+8+1+1 = 103 s
    assert r.oee.run_time_s == pytest.approx(90.0) and r.oee.planned_time_s == pytest.approx(103.0)
    assert r.oee.availability == pytest.approx(90 / 103)
    assert r.oee.performance == pytest.approx(10.0 * 6 / 90)
    assert r.oee.quality == pytest.approx(0.5)
    assert r.oee.oee == pytest.approx(90 / 103 * 60 / 90 * 0.5)
    assert r.parts_per_min == pytest.approx(4.0)
    assert (r.alarms, r.alarms_active) == (2, 1)
    assert r.part_cycle is not None and r.part_cycle.n == 6
    # an explicit ideal cycle time wins over the stored one
    assert build_report(path, lot, ideal_cycle_s=5.0).oee.performance == pytest.approx(5.0 * 6 / 90)
    text = format_report(r)
    assert "parts      6   good 3   reject 2   lost 1" in text and "OEE" in text and "tooth_short 2" in text


def test_report_cli_text_and_json(filled, capsys):
    path, lot, _ = filled
    assert main(["report", "--db", str(path), "--cell", "cell"]) == 0
    out = capsys.readouterr().out
    assert "yield      50.0 %" in out
    assert main(["report", "--db", str(path), "--cell", "cell", "--lot", lot, "--json"]) == 0
    out = capsys.readouterr().out
    data = json.loads(out)  # exactly one JSON object
    assert (data["parts"], data["good"], data["reject"], data["lost"]) == (6, 3, 2, 1)
    assert data["oee"]["availability"] == pytest.approx(90 / 103)
    assert data["defect_pareto"][0] == {"kind": "tooth_short", "count": 2}


def test_report_cli_bad_input(filled, tmp_path: Path, capsys):
    path, _, _ = filled
    assert main(["report", "--db", str(path), "--cell", "cell", "--lot", "NOPE"]) == 2
    assert "no lot 'NOPE'" in capsys.readouterr().err
    assert main(["report", "--db", str(tmp_path / "missing.db")]) == 2
    assert "no such trace DB" in capsys.readouterr().err
    assert not (tmp_path / "missing.db").exists()
    with pytest.raises(SystemExit) as info:  # refused by the option's argparse type
        main(["report", "--db", str(path), "--ideal-cycle-s", "0"])
    assert info.value.code == 2 and "--ideal-cycle-s" in capsys.readouterr().err


def test_empty_db_report(trace_db: str):
    path = trace_db
    TraceDB(path).close()
    r = build_report(path)
    assert (r.parts, r.good, r.yield_frac, r.oee.oee, r.parts_per_min) == (0, 0, None, None, None)
    assert "parts      0" in format_report(r)


def test_caller_chosen_part_ids(trace_db: str):
    with TraceDB(trace_db) as db:
        lot = db.start_lot("L7", recipe_name="ka-20", recipe_digest="x")
        assert db.new_part(lot, part_id="L7-00001", status="picked") == "L7-00001"
        assert db.part("L7-00001").n == 1
        with pytest.raises(TraceError, match="already recorded"):
            db.new_part(lot, part_id="L7-00001")
        with pytest.raises(TraceError, match="already recorded"):
            db.new_part(lot, part_id="L7-1")  # same n as L7-00001
        with pytest.raises(TraceError, match="must be 'L7-<n>'"):
            db.new_part(lot, part_id="X-2")
        assert db.new_part(lot) == "L7-2"
        assert db.reconcile() == ["L7-00001", "L7-2"]


def test_a_part_takes_its_own_lots_recipe_and_model_also_after_the_lot_was_replaced(trace_db: str):
    """Each part defaults to the recipe and model of its own lot (not of another lot of the cell). Another
    connection may replace a lot under this one (as a spool refreshed from the plant server is): a part of a lot
    that is gone is refused, and once the lot is back, its parts take the new row's recipe, not the one read
    before."""
    with TraceDB(trace_db) as db, TraceDB(trace_db) as other:
        db.start_lot("LA", recipe_name="ka-20", recipe_digest="a", model_version="m1")
        db.start_lot("LB", recipe_name="ka-15", recipe_digest="b", model_version="m2")

        def defaults(part_id: str) -> tuple[str, str, str | None]:
            p = db.part(part_id)
            return p.recipe_name, p.recipe_digest, p.model_version

        assert defaults(db.new_part("LB")) == ("ka-15", "b", "m2")
        assert defaults(db.new_part("LA")) == ("ka-20", "a", "m1")
        with other.transaction():
            for table in reversed(ts.CELL_TABLES):
                if "lot_id" in table.c:
                    other._conn.execute(table.delete().where(table.c.lot_id == "LB"))
        with pytest.raises(TraceError, match=r"^no lot 'LB'$"):
            db.new_part("LB")
        other.start_lot("LB", recipe_name="ka-26", recipe_digest="c", model_version="m3")
        assert defaults(db.new_part("LB")) == ("ka-26", "c", "m3")
        assert defaults(db.new_part("LA")) == ("ka-20", "a", "m1")


def test_a_lot_replaced_inside_a_transaction_gives_its_parts_the_new_recipe(tmp_path: Path):
    """On SQLite a refused part leaves the caller's transaction going (a failed statement is undone alone): the
    lot's old recipe must not outlive the refusal there either. (PostgreSQL aborts the whole transaction.)"""
    with TraceDB(str(tmp_path / "cell.db")) as db, TraceDB(str(tmp_path / "cell.db")) as other:
        db.start_lot("LB", recipe_name="ka-15", recipe_digest="b", model_version="m2")
        db.new_part("LB")
        with other.transaction():
            for table in reversed(ts.CELL_TABLES):
                if "lot_id" in table.c:
                    other._conn.execute(table.delete().where(table.c.lot_id == "LB"))
        with db.transaction():
            with pytest.raises(TraceError, match=r"^no lot 'LB'$"):
                db.new_part("LB")
            db.start_lot("LB", recipe_name="ka-26", recipe_digest="c", model_version="m3")
            part = db.part(db.new_part("LB"))
        assert (part.recipe_name, part.recipe_digest, part.model_version) == ("ka-26", "c", "m3")


def test_part_numbers_are_never_given_out_twice(trace_db: str):
    """A part number is above every number the lot gave out, whatever happened to the parts in between: a
    reserved number whose pick was aborted leaves a gap, and the next part must not land on a taken one."""
    with TraceDB(trace_db) as db:
        lot = db.start_lot("L8", recipe_name="ka-20", recipe_digest="x")
        for pid in ("L8-1", "L8-2", "L8-4"):  # 3 was reserved for a pick that never took a washer
            db.new_part(lot, part_id=pid)
        assert db.max_part_number(lot) == 4
        assert db.new_part(lot) == "L8-5"
        other = db.start_lot("L9", recipe_name="ka-20", recipe_digest="x")
        assert db.max_part_number(other) == 0  # numbering is per lot
        db.new_part(other, part_id="L9-00007")
        assert db.new_part(other) == "L9-8"
        assert db.max_part_number(other) == 8
    with TraceDB(trace_db) as db:  # a restart continues above the highest number, not after a count
        assert db.new_part("L8") == "L8-6"
        assert [p.n for p in db.parts("L8")] == [1, 2, 4, 5, 6]


def test_concurrent_writers_of_one_lot_get_distinct_part_numbers(tmp_path: Path):
    import threading

    path = str(tmp_path / "cell.db")
    with TraceDB(path) as db:
        db.start_lot("LC", recipe_name="ka-20", recipe_digest="x")
    got: list[str] = []
    errors: list[BaseException] = []

    def writer() -> None:
        try:
            with TraceDB(path) as db:
                for _ in range(20):
                    got.append(db.new_part("LC"))
        except BaseException as exc:  # reported below: a thread's failure must fail the test
            errors.append(exc)

    threads = [threading.Thread(target=writer) for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == []
    assert sorted(got, key=lambda p: int(p.rsplit("-", 1)[1])) == [f"LC-{n}" for n in range(1, 41)]


def test_strict_fields_and_values(trace_db: str):
    with TraceDB(trace_db) as db:
        lot = db.start_lot("L", recipe_name="ka-20", recipe_digest="x")
        with pytest.raises(TraceError, match="unknown part field"):
            db.new_part(lot, colour="red")
        pid = db.new_part(lot)
        with pytest.raises(TraceError, match="unknown part field.*verdictt"):
            db.update_part(pid, verdictt="good")
        with pytest.raises(TraceError, match="must be one of good"):
            db.update_part(pid, verdict="fine")
        with pytest.raises(TraceError, match="must be a string"):
            db.update_part(pid, reject_bin=True)
        with pytest.raises(TraceError, match="needs 6 values"):
            db.update_part(pid, pick_robot=(1, 2, 3))
        with pytest.raises(TraceError, match="no part"):
            db.update_part("L-99", status="placed")
        with pytest.raises(TraceError, match="no part"):
            db.step("L-99", "pick", 0, 1)
        with pytest.raises(TraceError, match="t_end"):
            db.step(pid, "pick", 2, 1)
        with pytest.raises(TraceError, match="no lot"):
            db.new_part("NOLOT")
        with pytest.raises(TraceError, match="already exists"):
            db.start_lot("L", recipe_name="ka-20", recipe_digest="x")
        with pytest.raises(TraceError, match="no alarm"):
            db.clear_alarm(42)
        assert [p.part_id for p in db.parts(lot)] == ["L-1"]  # the refused new_part left nothing


def test_transaction_rolls_back_as_a_whole(trace_db: str):
    with TraceDB(trace_db) as db:
        lot = db.start_lot("L", recipe_name="ka-20", recipe_digest="x")
        with pytest.raises(RuntimeError), db.transaction():
            pid = db.new_part(lot)
            db.step(pid, "feed", 0, 1)
            raise RuntimeError("crash in the middle of a step")
        assert db.parts(lot) == [] and db.part_steps(lot) == []
        assert db.new_part(lot) == "L-1"


def test_a_db_newer_than_the_program_is_refused(trace_db: str):
    with TraceDB(trace_db) as db:
        assert db.schema_version == SCHEMA_VERSION
        with db.transaction():
            db._conn.execute(sa.update(ts.meta).where(ts.meta.c.key == "schema_version").values(value="99"))
    with pytest.raises(
        InputError, match=f"schema version 99, this cell reads {SCHEMA_VERSION}: a newer program"
    ):
        TraceDB(trace_db)
    assert main(["report", "--db", trace_db]) == 2


def test_wal_and_refused_files(tmp_path: Path):
    path = tmp_path / "t.db"
    with TraceDB(path) as db:
        assert db._conn.exec_driver_sql("PRAGMA journal_mode").scalar() == "wal"
    junk = tmp_path / "junk.db"
    junk.write_bytes(b"this is not sqlite" * 100)
    with pytest.raises(InputError, match="not a usable trace DB"):
        TraceDB(junk)
    other = tmp_path / "other.db"
    conn = sqlite3.connect(other)
    conn.execute("CREATE TABLE x(a)")
    conn.commit()
    conn.close()
    with pytest.raises(InputError, match="no meta table"):
        TraceDB(other)


def _store_refusal(db: str | Path) -> str:
    with pytest.raises(InputError) as info:
        TraceDB(db, readonly=True)
    return str(info.value)


def _report_refusal(db: str | Path, capsys) -> str:
    assert main(["report", "--db", str(db), "--group-by", "cell"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("cell: error: ") and err.count("\n") == 1, err
    return err.removeprefix("cell: error: ").rstrip("\n")


@pytest.mark.parametrize("version", [SCHEMA_VERSION - 1, 99])
def test_the_report_refuses_an_older_or_newer_db_as_the_trace_does(trace_db: str, version: int, capsys):
    """`cell report` reads through the bare driver (cell/report/reader.py), checking only the version in meta."""
    with TraceDB(trace_db) as db, db.transaction():
        db._conn.execute(
            sa.update(ts.meta).where(ts.meta.c.key == "schema_version").values(value=str(version))
        )
    message = _store_refusal(trace_db)
    assert ("cell db upgrade" in message) if version < SCHEMA_VERSION else ("a newer program" in message)
    assert _report_refusal(trace_db, capsys) == message


def test_the_report_refuses_what_holds_no_trace_as_the_trace_does(tmp_path: Path, pg_url: str, capsys):
    junk, other, empty = tmp_path / "junk.db", tmp_path / "other.db", tmp_path / "empty.db"
    junk.write_bytes(b"this is not sqlite" * 100)
    with sqlite3.connect(other) as conn:
        conn.execute("CREATE TABLE x(a)")
    conn.close()
    empty.touch()
    unreachable = "postgresql://cell:secret@127.0.0.1:1/x"
    expected = {
        junk: "not a usable trace DB",
        other: "no meta table",
        empty: "no meta table",
        pg_url: "no meta table",  # a database without tables
        unreachable: "trace DB not reachable",
        tmp_path / "missing.db": "no such trace DB",
    }
    for db, what in expected.items():
        message = _store_refusal(db)
        assert what in message and "secret" not in message
        assert _report_refusal(db, capsys) == message


def test_committed_steps_survive_a_crash_and_reconcile(trace_db: str):
    path = trace_db
    script = f"""
import os
from cell.trace import TraceDB
db = TraceDB({path!r})
lot = db.start_lot("L", recipe_name="ka-20", recipe_digest="x")
done = db.new_part(lot)
db.update_part(done, verdict="good", status="placed")
busy = db.new_part(lot, status="picked")
db.step(busy, "pick", 0.0, 1.0)
os._exit(3)  # no close, no commit of anything in progress
"""
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 3, proc.stderr
    with TraceDB(path) as db:
        parts = db.parts("L")
        assert [(p.part_id, p.status) for p in parts] == [("L-1", "placed"), ("L-2", "picked")]
        assert len(db.part_steps("L")) == 1
        assert db.reconcile("L") == ["L-2"]
        assert db.part("L-2").verdict == "unknown" and db.part("L-1").verdict == "good"
        assert db.reconcile("L") == []


def test_percentile():
    assert percentile([3.0], 95) == 3.0
    assert percentile([1.0, 2.0, 3.0, 4.0], 50) == 2.5
    assert percentile([1.0, 2.0, 3.0, 4.0, 5.0], 95) == pytest.approx(4.8)
    with pytest.raises(ValueError):
        percentile([], 50)
