"""Durable intents, trace loss found before anything moves, and storage faults raised as alarms.

* Every commit that holds an intent, its settle or a pallet change is made with ``synchronous=FULL`` (SQLite's
  own statement trace shows the switch around it) and followed by a synced write of the intent mark; the rest
  of the trace stays NORMAL.
* A trace that lost commits (its WAL deleted or cut short, as a power cut under NORMAL or a restored backup
  leaves it) is found behind its mark: ``cell run`` refuses with one line and exit 3 before anything
  connects, and only the operator's ``cell lot recover`` (the pallet slot by slot, or exchanged, and the bin)
  lets it build on the trace again.
* A storage fault (a full file system, a refused write) is a :class:`TraceWriteFailed` naming the file and the
  error: the intent waiting for it raises, the deferred writes are kept, and once the fault clears they are
  all in the DB, in order, once.
"""

from __future__ import annotations

import asyncio
import os
import shutil
import sqlite3
import subprocess
import uuid
from pathlib import Path

import pytest
import sqlalchemy as sa

from cell.cli import main
from cell.config import load_config
from cell.core.packml import Command, State
from cell.recipe import load_recipe
from cell.session import open_session
from cell.trace import TraceDB, TraceWriteFailed, TraceWriter
from cell.trace import mark as trace_mark
from cell.trace.mark import TraceLost, mark_path, read_mark

CELL = "sim"  # the name of cells/sim.yaml: `cell run --sim` checks this cell's rows


def one_part(w: TraceWriter, lot: str, n: int, pallet: int, slot: tuple[int, int]) -> None:
    """The trace calls of one part, as the controller makes them."""
    pid = f"{lot}-{n:05d}"
    w.intend(lot, pid, "pick", detail={"status": "picked"})
    with w.transaction():
        w.new_part(lot, part_id=pid, status="picked")
        w.settle_intent("picked")
        w.step(pid, "pick", 1.0, 2.0)
    with w.transaction():
        w.update_part(pid, verdict="good", status="inspected")
        w.step(pid, "inspect", 2.0, 3.0)
    w.intend(lot, pid, "place", pallet_id=pallet, slot=slot)
    with w.transaction():
        w.settle_intent("placed")
        w.update_part(pid, status="done", pallet_id=str(pallet), slot_row=slot[0], slot_col=slot[1])
        w.step(pid, "palletize", 3.0, 4.0)


def writer_with_parts(path: Path, parts: int) -> tuple[TraceWriter, int]:
    w = TraceWriter(path, cell_id=CELL, synchronous="NORMAL")
    w.start_lot("K", recipe_name="r", recipe_digest="d" * 64, target_parts=parts)
    pallet = w.load_pallet(5, 8)
    for n in range(1, parts + 1):
        one_part(w, "K", n, pallet, divmod(n - 1, 8))
    w.flush()
    return w, pallet


@pytest.fixture
def statements():
    """Every SQL statement the SQLite connections opened meanwhile execute (SQLite's own trace)."""
    seen: list[str] = []

    def on_connect(dbapi_conn, _record) -> None:
        dbapi_conn.set_trace_callback(seen.append)

    sa.event.listen(sa.pool.Pool, "connect", on_connect)
    yield seen
    sa.event.remove(sa.pool.Pool, "connect", on_connect)


def test_intents_and_settles_are_committed_synced_and_marked(tmp_path, statements):
    w, _ = writer_with_parts(tmp_path / "t.db", 3)
    w.step("K-00003", "report", 5.0, 6.0)  # a commit that moves no washer
    w.flush()
    marks = w.mark.seq  # mark writes (a new mark: from 1)
    w.close()
    level, tx, commits = "NORMAL", [], []
    for sql in statements:
        head = sql.strip().upper()
        if head.startswith("PRAGMA SYNCHRONOUS="):
            level = head.split("=")[1]
        elif head.startswith("BEGIN"):
            tx = []
        elif head == "COMMIT":
            commits.append((level, " ".join(tx)))
        else:
            tx.append(head)

    def count(what: str, level: str) -> int:
        return sum(body.count(what) for lvl, body in commits if lvl == level)

    # two intents and two settles per part (the writer may group a settle with the next intent)
    assert count("INSERT INTO INTENTS", "FULL") == count("UPDATE INTENTS", "FULL") == 6
    assert count("INSERT INTO PALLET_SLOTS", "FULL") == 3
    for what in ("INSERT INTO INTENTS", "UPDATE INTENTS", "INSERT INTO PALLET_SLOTS"):
        assert count(what, "NORMAL") == 0, f"{what} committed without a sync"
    rest = [lvl for lvl, body in commits if "INTENTS" not in body and "'REPORT'" in body]
    assert rest and set(rest) == {"NORMAL"}, "the rest of the trace stays NORMAL"
    # one mark write after each synced commit (the pallet load is one too)
    assert marks == sum(1 for lvl, _ in commits if lvl == "FULL") >= 6
    mark = read_mark(mark_path(tmp_path / "t.db"))
    assert (mark.intent_id, mark.kind, mark.outcome, mark.occupied) == (6, "place", "placed", 3)


@pytest.mark.parametrize("loss", ["wal deleted", "wal cut in half", "file replaced"])
def test_a_trace_behind_its_mark_is_refused_and_recovered_by_the_operator(tmp_path, capsys, loss):
    live = tmp_path / "live" / "cell.db"
    live.parent.mkdir()
    w, pallet = writer_with_parts(live, 3)
    with sqlite3.connect(live) as conn:  # the first parts reach the main file, the rest only the WAL
        conn.execute("PRAGMA wal_checkpoint(TRUNCATE)")
    for n in range(4, 7):
        one_part(w, "K", n, pallet, divmod(n - 1, 8))
    w.flush()
    # what a power cut under NORMAL (or a restored backup) leaves: the main file, without (all of) its WAL
    lost = tmp_path / "cell.db"
    if loss == "file replaced":
        TraceDB(lost, cell_id=CELL).close()
    else:
        shutil.copy(live, lost)
        wal = Path(f"{live}-wal").read_bytes()
        if loss == "wal cut in half":
            Path(f"{lost}-wal").write_bytes(wal[: len(wal) // 2])
    shutil.copy(mark_path(live), mark_path(lost))
    w.close()

    why = trace_mark.check(lost, cell_id=CELL)
    assert why is not None and "its mark says intent 12 (place K-00006)" in why, why
    with pytest.raises(TraceLost, match="behind its mark"):
        TraceWriter(lost, cell_id=CELL)  # every other way in is refused as well
    if loss == "wal cut in half":  # the CLI's refusal (one loss is enough: the check above is the same)
        log = tmp_path / "run.jsonl"
        args = ["run", "--sim", "--db", str(lost), "--resume", "K", "--parts", "2", "--reset", "--quiet"]
        assert main([*args, "--log", str(log)]) == 3
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "cannot be built on" in err[0] and "cell lot recover" in err[0], err
        assert not log.exists(), "refused before the run began"
        with TraceDB(lost, readonly=True, cell_id=CELL) as db:
            assert [a.code for a in db.alarms(active_only=True)] == ["TRACE_LOST"]
        assert main([*args, "--log", str(log)]) == 3, "refused until the operator answers"
        capsys.readouterr()

    # the operator looked: slots 0,0 0,1 0,2 hold washers, the bin one
    recover = ["lot", "recover", "--db", str(lost), "--cell", CELL, "--occupied", "0,0", "0,1", "0,2"]
    assert main([*recover, "--bin", "1"]) == 0
    assert trace_mark.check(lost, cell_id=CELL) is None
    with TraceDB(lost, readonly=True, cell_id=CELL) as db:
        ps = db.physical_state()
        assert [a for a in db.alarms() if a.t_cleared is None] == []
        actions = [a["action"] for a in db.operator_actions()]
    assert sorted(ps.slots) == [(0, 0), (0, 1), (0, 2)]
    assert all(state == "occupied" for _, state in ps.slots.values())
    assert ps.reject_bin_count == 1 and ps.open_intent is None and ps.gripper_part is None
    assert actions[-1] == "trace_recovered"
    TraceWriter(lost, cell_id=CELL).close()  # built on again


def test_recover_refuses_a_slot_off_the_pallet(tmp_path, capsys):
    w, _ = writer_with_parts(tmp_path / "cell.db", 1)
    w.close()
    code = main(["lot", "recover", "--db", str(tmp_path / "cell.db"), "--occupied", "9,9", "--bin", "0"])
    assert code == 2
    assert "slot 9,9 is not on pallet 1 (5 x 8)" in capsys.readouterr().err
    with pytest.raises(SystemExit) as bad:
        main(["lot", "recover", "--db", str(tmp_path / "cell.db"), "--occupied", "1", "--bin", "0"])
    assert bad.value.code == 2 and "a slot is ROW,COL" in capsys.readouterr().err


def test_a_damaged_trace_is_kept_aside_and_the_operator_answer_starts_a_new_one(tmp_path, capsys):
    w, _ = writer_with_parts(tmp_path / "cell.db", 2)
    w.close()
    (tmp_path / "cell.db").write_bytes(b"SQLite format 3\0" + b"\xff" * 4000)  # a file cut and overwritten
    assert trace_mark.check(tmp_path / "cell.db", cell_id=CELL) is not None
    recover = ["lot", "recover", "--db", str(tmp_path / "cell.db"), "--occupied", "0,0", "--bin", "0"]
    assert main(recover) == 2 and "name the cell" in capsys.readouterr().err
    assert main([*recover, "--cell", CELL]) == 0
    out = capsys.readouterr().out
    assert "is damaged" in out and "kept as" in out
    (aside,) = [p for p in tmp_path.iterdir() if ".damaged-" in p.name and not p.name.endswith(".why")]
    assert aside.read_bytes().startswith(b"SQLite format 3\0\xff"), "the damaged file is kept as it was"
    assert trace_mark.check(tmp_path / "cell.db", cell_id=CELL) is None
    with TraceDB(tmp_path / "cell.db", readonly=True, cell_id=CELL) as db:
        ps = db.physical_state()
    assert (ps.pallet_rows, ps.pallet_cols) == (5, 8), "the pallet's size comes from the mark"
    assert list(ps.slots) == [(0, 0)]


def test_an_empty_file_without_a_mark_is_a_new_trace(tmp_path):
    (tmp_path / "cell.db").touch()
    assert trace_mark.check(tmp_path / "cell.db") is None
    TraceWriter(tmp_path / "cell.db").close()
    assert trace_mark.check(tmp_path / "cell.db") is None


def test_a_damaged_mark_is_a_finding_not_a_pass(tmp_path):
    w, _ = writer_with_parts(tmp_path / "cell.db", 1)
    w.close()
    mark_path(tmp_path / "cell.db").write_bytes(b"\x01" * 1024)
    assert "unreadable" in trace_mark.check(tmp_path / "cell.db", cell_id=CELL)


class _Full:
    """A storage fault injected where the engine writes: every INSERT/UPDATE/DELETE fails as SQLite fails on
    a full file system, until cleared."""

    def __init__(self) -> None:
        self.on = False

    def __call__(self, conn, cursor, statement, parameters, context, executemany) -> None:
        if self.on and statement.lstrip().split()[0].upper() in ("INSERT", "UPDATE", "DELETE"):
            raise sqlite3.OperationalError("database or disk is full")


@pytest.fixture
def full():
    fault = _Full()
    sa.event.listen(sa.Engine, "before_cursor_execute", fault)
    yield fault
    sa.event.remove(sa.Engine, "before_cursor_execute", fault)


def test_a_storage_fault_fails_the_intent_keeps_the_writes_and_loses_nothing(tmp_path, full):
    path = tmp_path / "t.db"
    w, _ = writer_with_parts(path, 1)
    full.on = True
    with w.transaction():  # what happened after a motion: deferred, kept while the storage refuses
        w.step("K-00001", "late", 5.0, 6.0)
        w.update_part("K-00001", status="done")
    with pytest.raises(TraceWriteFailed) as caught:
        w.intend("K", "K-00003", "pick")
    assert str(path) in str(caught.value) and "database or disk is full" in str(caught.value)
    with pytest.raises(TraceWriteFailed):
        w.physical_state()  # a read would not see the kept writes: it waits for them too
    full.on = False  # space freed
    assert w.intend("K", "K-00003", "pick") == 3
    w.close()
    with TraceDB(path, readonly=True) as db:
        assert [s.step for s in db.part_steps()].count("late") == 1, "kept writes land once"
        assert [(i.intent_id, i.outcome) for i in db.intents()] == [(1, "picked"), (2, "placed"), (3, None)]
    assert read_mark(mark_path(path)).intent_id == 3


def _mount_tmpfs(where: Path) -> bool:
    where.mkdir()
    try:
        r = subprocess.run(
            ["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(where)], capture_output=True
        )
    except FileNotFoundError:
        return False
    return r.returncode == 0


def test_a_full_file_system_is_trace_write_failed_and_the_writes_follow_once_freed(tmp_path):
    disk = tmp_path / f"tmpfs-{uuid.uuid4().hex[:6]}"
    if not _mount_tmpfs(disk):
        pytest.skip("needs what CI provides: mount (root) for a 1 MiB tmpfs")
    try:
        path = disk / "cell.db"
        w, pallet = writer_with_parts(path, 1)
        ballast = disk / "ballast"
        fd = os.open(ballast, os.O_WRONLY | os.O_CREAT)
        with pytest.raises(OSError):  # fill the file system to the last block
            while True:
                os.write(fd, b"\0" * 4096)
        os.close(fd)
        n, failed = 1, None
        for n in range(2, 400):  # the WAL grows until a write finds no room
            try:
                one_part(w, "K", n, pallet, divmod(n - 1, 8))
            except TraceWriteFailed as exc:
                failed = exc
                break
        assert failed is not None, "the trace never found the file system full"
        assert str(path) in str(failed) and "full" in str(failed)
        ballast.unlink()  # space freed: the kept writes go in
        w.flush()
        w.close()
        with TraceDB(path, readonly=True) as db:
            assert db.physical_state().open_intent is None, "the intent that found the fault never counted"
            parts = db.parts()
        assert [p.n for p in parts if p.status == "done"] == list(range(1, n)), "every part before, once"
        assert len({p.part_id for p in parts}) == len(parts)
        assert trace_mark.check(path) is None
    finally:
        subprocess.run(["umount", "-l", str(disk)], check=False)
        os.rmdir(disk)


async def _until(c, predicate, timeout_s: float = 60.0) -> None:
    loop = asyncio.get_running_loop()
    end = loop.time() + timeout_s
    while not predicate(c):
        assert loop.time() < end, f"timed out in {c.state.label}"
        await asyncio.sleep(0.002)


@pytest.mark.slow  # an in-process lot: seconds
def test_a_storage_fault_mid_lot_holds_before_the_next_motion_and_unhold_completes(tmp_path, full, capsys):
    cfg, path = load_config("sim")
    s = open_session(cfg, path, load_recipe("ka-real"), db_path=tmp_path / "cell.db", lot_id="LOT-F", parts=5)
    twin = s.sim.twin
    seen: dict = {}

    async def scenario(c):
        await _until(c, lambda c: c.stats.parts_done >= 2)
        full.on = True  # the disk is full from now on
        await _until(c, lambda c: c.state == State.HELD)
        seen["alarm"] = c.active_alarm
        moves = twin.motions()
        await asyncio.sleep(0.3)
        seen["moved_while_held"] = twin.motions() - moves
        full.on = False  # space freed
        await asyncio.wait_for(c.send(Command.UNHOLD), 30)

    async def go():
        task = asyncio.create_task(s.run())
        await asyncio.wait_for(scenario(s.controller), 120)
        return await asyncio.wait_for(task, 120)

    assert asyncio.run(go()) == State.COMPLETE
    assert seen == {"alarm": "TRACE_WRITE_FAILED", "moved_while_held": 0}
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.startswith("alarm TRACE_WRITE_FAILED")]
    assert len(lines) == 1 and str(tmp_path / "cell.db") in lines[0] and "disk is full" in lines[0], err
    assert "Traceback" not in err
    books = twin.conservation()
    with TraceDB(tmp_path / "cell.db", readonly=True) as db:
        parts = db.parts()
        alarms = [a for a in db.alarms() if a.code == "TRACE_WRITE_FAILED"]
        assert set(twin.pallet_contents()) == set(db.pallet_map()), "the DB's pallet map is the twin's"
        assert db.physical_state().open_intent is None
    assert len(alarms) == 1 and alarms[0].t_cleared is not None
    assert [p.n for p in parts] == list(range(1, len(parts) + 1)) and all(p.status == "done" for p in parts)
    assert books["pallet"] + books["reject_bin"] == len(parts) and books["floor"] == 0
