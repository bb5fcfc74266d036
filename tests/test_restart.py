"""Restarts, kill -9 and signals against a persistent twin: the physical truth outlives the cell process.

``cell sim twin`` serves the digital twin from its own process; ``cell run`` with ``simulation.served_twin``
drives in-process simulated devices over it. So a killed or restarted cell finds the washers where it left
them, and after every run the twin (where each washer really is) and the trace DB (where the cell says it is)
must agree: the same occupied pallet slots, as many washers in the reject bin as parts traced there, none on
the floor unless traced lost, and the gripper's content the trace's in-flight part.
"""

from __future__ import annotations

import json
import os
import random
import signal
import sqlite3
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import pytest
import yaml

from cell.trace import TraceDB
from sim_adapters.twin_link import connect_twin

REPO = Path(__file__).resolve().parents[1]
CELL = [sys.executable, "-m", "cell"]


@pytest.fixture
def served(tmp_path):
    """A twin served by ``cell sim twin`` and the config that runs in-process devices over it."""
    data = yaml.safe_load((REPO / "cells" / "sim.yaml").read_text())
    data["name"] = "served"
    data["simulation"].update(served_twin=True, twin_socket=str(tmp_path / "twin.sock"), hopper_parts=600)
    cfg = tmp_path / "served.yaml"
    cfg.write_text(yaml.safe_dump(data))
    proc = subprocess.Popen(
        [*CELL, "sim", "twin", "--config", str(cfg)],
        cwd=REPO,
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
    )
    ready = json.loads(proc.stdout.readline())
    assert ready["ready"], ready
    twin = connect_twin(str(tmp_path / "twin.sock"))
    yield cfg, twin
    proc.stdin.write("quit\n")
    proc.stdin.flush()
    proc.wait(10)


def run_cell(cfg: Path, db: Path, *args: str, timeout_s: float = 120.0) -> subprocess.CompletedProcess:
    return subprocess.run(
        [*CELL, "run", "--config", str(cfg), "--db", str(db), "--quiet", *args],
        cwd=REPO,
        capture_output=True,
        text=True,
        stdin=subprocess.DEVNULL,
        timeout=timeout_s,
    )


def start_cell(cfg: Path, db: Path, *args: str) -> subprocess.Popen:
    return subprocess.Popen(
        [*CELL, "run", "--config", str(cfg), "--db", str(db), "--quiet", *args],
        cwd=REPO,
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def parts_done(db: Path) -> int:
    if not db.exists():
        return 0
    try:
        with sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=1.0) as conn:
            return conn.execute("SELECT count(*) FROM parts WHERE status='done'").fetchone()[0]
    except sqlite3.OperationalError:
        return 0


def assert_twin_equals_db(twin, db_path: Path) -> dict:
    """Washer by washer: what the twin holds and what the trace says agree."""
    books = twin.conservation()
    assert books["ok"], books
    with TraceDB(db_path, readonly=True) as db:
        parts = db.parts()
        ps = db.physical_state()
        db_slots = db.pallet_map()
    ids = [p.part_id for p in parts]
    assert len(ids) == len(set(ids)), "a part is traced twice"
    twin_slots = twin.pallet_contents()
    assert set(twin_slots) == set(db_slots), "the DB's pallet map differs from the twin's"
    assert len(set(twin_slots.values())) == len(twin_slots), "a twin slot holds two washers"
    status = Counter(p.status for p in parts)
    on_pallet = sum(1 for p in parts if p.status == "done" and p.pallet_id is not None)
    in_bin = sum(1 for p in parts if p.status == "done" and p.reject_bin)
    assert books["reject_bin"] == in_bin, (books, status)
    assert books["floor"] == status["lost"], (books, status)
    assert books["gripper"] == (1 if ps.gripper_part else 0), (books, ps)
    # every washer that left the feeder is traced once, and nowhere else
    assert books["pallet"] + books["reject_bin"] + books["floor"] + books["gripper"] == len(parts)
    assert books["pallet"] == on_pallet == len(db_slots)
    return books


@pytest.mark.slow  # a long lot: the whole suite (CI) runs it, the quick loop does not
def test_two_lots_in_a_row_continue_on_the_same_pallet(served, tmp_path):
    cfg, twin = served
    db = tmp_path / "cell.db"
    for lot in ("A", "B"):
        r = run_cell(cfg, db, "--parts", "25", "--lot", lot)
        assert r.returncode == 0, r.stderr[-2000:]
    books = assert_twin_equals_db(twin, db)
    assert books["floor"] == 0
    with TraceDB(db, readonly=True) as trace:
        assert [lot.end_state for lot in trace.lots()] == ["complete", "complete"]
        slots = trace.pallet_map()
        actions = trace.operator_actions()
    # 50 parts on a 5 x 8 pallet: the second lot filled pallet 1 and went on on pallet 2, no slot twice
    assert {p for p, _r, _c in slots} == {1, 2}
    assert [a["action"] for a in actions].count("pallet_exchanged") == 1
    assert actions[0]["source"] == "sim-operator"


@pytest.mark.slow  # a few seconds: the fast suite stays under its budget
def test_an_existing_lot_is_refused_before_anything_moves(served, tmp_path):
    cfg, twin = served
    db = tmp_path / "cell.db"
    assert run_cell(cfg, db, "--parts", "3", "--lot", "A").returncode == 0
    moves = twin.motions()
    for args, msg in (
        (("--lot", "A"), "already exists"),
        (("--resume", "A"), "complete"),
        (("--resume", "NOPE"), "no such lot"),
    ):
        r = run_cell(cfg, db, "--parts", "3", *args)
        assert r.returncode == 2 and msg in r.stderr, r.stderr
    assert twin.motions() == moves


@pytest.mark.parametrize(("sig", "code"), [(signal.SIGTERM, 143), (signal.SIGINT, 130)])
@pytest.mark.slow  # a few seconds: the fast suite stays under its budget
def test_signal_mid_lot_stops_finishes_the_part_and_closes_the_lot(served, tmp_path, sig, code):
    cfg, twin = served
    db = tmp_path / "cell.db"
    p = start_cell(cfg, db, "--parts", "200", "--lot", "S", "--time-scale", "0.05")
    deadline = time.monotonic() + 90
    while parts_done(db) < 3:
        assert p.poll() is None and time.monotonic() < deadline, (
            p.stderr.read() if p.poll() is not None else "slow"
        )
        time.sleep(0.1)
    t0 = time.monotonic()
    p.send_signal(sig)
    p.wait(15)
    elapsed = time.monotonic() - t0
    assert p.returncode == code, p.stderr.read()[-2000:]
    assert elapsed < 5.0, f"took {elapsed:.1f} s to stop"
    with TraceDB(db, readonly=True) as trace:
        (lot,) = trace.lots()
        assert lot.end_state == "stopped"
        ps = trace.physical_state()
        assert ps.gripper_part is None and ps.open_intent is None
        assert all(part.status == "done" for part in trace.parts())
    assert_twin_equals_db(twin, db)


@pytest.mark.slow
def test_kill_9_campaign_loses_and_duplicates_nothing(served, tmp_path):
    """At least 12 kill -9 at random instants across one lot; every restart reconciles before anything
    moves (without --reset it exits 3 and the twin sees no motion), then the operator's Reset continues."""
    cfg, twin = served
    db = tmp_path / "cell.db"
    rng = random.Random(20261216)
    kills, restarts_checked, target = 0, 0, 90
    first = True
    t_start = time.monotonic()
    while kills < 12:
        args = ("--lot", "K") if first else ("--resume", "K", "--reset")
        moves = twin.motions()
        p = start_cell(cfg, db, "--parts", str(target), "--time-scale", "0.02", *args)
        first = False
        while twin.motions() == moves and p.poll() is None:  # the kill lands while the cell works
            time.sleep(0.02)
        time.sleep(rng.uniform(0.0, 1.5))
        if p.poll() is not None:
            out = p.communicate()
            assert p.returncode == 0, out[1][-2000:]
            break  # the lot completed before this kill
        p.send_signal(signal.SIGKILL)
        p.communicate()
        kills += 1
        if kills % 3 == 1:
            moves = twin.motions()
            r = run_cell(cfg, db, "--parts", str(target), "--resume", "K")
            assert r.returncode == 3 and "no motion until the operator's Reset" in r.stderr, r.stderr[-2000:]
            assert twin.motions() == moves, "the cell moved before the operator's Reset"
            restarts_checked += 1
    assert kills >= 12, f"the lot completed after {kills} kills: make the runs longer"
    r = run_cell(cfg, db, "--parts", str(target), "--resume", "K", "--reset", timeout_s=300)
    assert r.returncode == 0, r.stderr[-3000:]
    books = assert_twin_equals_db(twin, db)
    with TraceDB(db, readonly=True) as trace:
        lots = trace.lots()
        parts = trace.parts()
        intents = trace.intents()
        open_intents = [i for i in intents if i.t_done is None]
        alarms = Counter(a.code for a in trace.alarms())
    assert [lot.end_state for lot in lots] == ["complete"]
    assert open_intents == []
    done = [p for p in parts if p.status == "done"]
    assert len(done) == target and books["floor"] == 0
    print(
        f"kill campaign: {kills} kills, {restarts_checked} restarts held without Reset, {len(parts)} parts, "
        f"{time.monotonic() - t_start:.0f} s; intent outcomes {dict(Counter(i.outcome for i in intents))}; "
        f"alarms {dict(alarms)}"
    )


def test_schema_1_trace_is_migrated_in_place(tmp_path):
    from cell.trace import db as trace_mod

    path = tmp_path / "v1.db"
    conn = sqlite3.connect(path)
    conn.executescript(trace_mod._SCHEMA)
    conn.execute("INSERT INTO meta VALUES ('schema_version', '1')")
    conn.execute(
        "INSERT INTO lots(lot_id, recipe_name, recipe_digest, t_started) VALUES ('OLD', 'ka-real', 'd', 1.0)"
    )
    conn.commit()
    conn.close()
    with TraceDB(path) as db:
        assert db.schema_version == trace_mod.SCHEMA_VERSION
        assert [lot.lot_id for lot in db.lots()] == ["OLD"]
        assert db.load_pallet(5, 8) == 1
        assert db.physical_state().pallet_id == 1
    assert os.path.getsize(path) > 0


def _db_with_an_unconfirmed_placement(path: Path) -> None:
    with TraceDB(path, cell_id="sim") as db:  # the cell of cells/sim.yaml, which `cell lot` reads by default
        db.start_lot("L", recipe_name="ka-real", recipe_digest="d")
        pallet = db.load_pallet(2, 2)
        db.new_part("L", part_id="L-00001", status="inspected", verdict="good")
        db.intend("L", "L-00001", "pick")
        db.settle_intent("picked")
        db.intend("L", "L-00001", "place", pallet_id=pallet, slot=(0, 0))
        db.settle_intent("asked")


@pytest.mark.parametrize("there", [True, False])
def test_cell_lot_status_and_confirm_answer_the_question_offline(tmp_path, capsys, there):
    from cell.cli import main

    db = tmp_path / "c.db"
    _db_with_an_unconfirmed_placement(db)
    capsys.readouterr()
    assert main(["lot", "status", "--db", str(db), "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["questions"] == [{"part": "L-00001", "where": "slot", "slot": "0,0"}] and s["open_lots"] == ["L"]
    assert main(["lot", "pallet", "--db", str(db)]) == 2  # refused while a slot is unconfirmed
    assert "unconfirmed" in capsys.readouterr().err
    assert main(["lot", "confirm", "L-00001", "--there" if there else "--gone", "--db", str(db)]) == 0
    with TraceDB(db, readonly=True) as trace:
        part = trace.part("L-00001")
        assert trace.pallet_map() == ({(1, 0, 0): "L-00001"} if there else {})
        assert (part.status, part.slot_row) == (("done", 0) if there else ("lost", None))
        actions = trace.operator_actions()
    assert actions[-1]["action"] == "confirm_part" and actions[-1]["source"] == "cli"
    assert main(["lot", "pallet", "--db", str(db)]) == 0
    assert main(["lot", "bin", "--db", str(db)]) == 0
    assert main(["lot", "close", "L", "--reason", "shift end", "--db", str(db)]) == 0
    with TraceDB(db, readonly=True) as trace:
        assert trace.physical_state().pallet_id == 2 and trace.lots()[0].end_state == "aborted"
    assert main(["lot", "confirm", "L-00001", "--there", "--db", str(db)]) == 2  # nothing left to answer
