"""The cell's hold decided on its own: where the lock file is, who a refusal names (a controller, an offline
action, or a process that has not written its name yet), the lease a reader sees and its age, and a lock file
left longer by an earlier holder."""

from __future__ import annotations

import fcntl
import json
import os
import sqlite3
import time
from pathlib import Path

import pytest
import sqlalchemy as sa

from cell.cell_lock import CONTROLLER, controller_lease, hold_cell, lease_age_s, lock_path, offline_action
from cell.errors import CellBusy, InputError
from cell.trace import TraceDB, resolve


def _db(tmp_path: Path) -> Path:
    db = tmp_path / "cell.db"
    with TraceDB(db, cell_id="sim") as t:
        t.start_lot("L", recipe_name="r", recipe_digest="d")
    return db


def test_the_lock_file_sits_beside_the_trace_one_per_cell_whatever_the_cell_s_name():
    trace = Path("/data/cells/cell.db")
    assert lock_path(trace, "press-7") == Path("/data/cells/cell.db.press-7.lock")
    assert lock_path(trace, "A_b.9") == Path("/data/cells/cell.db.A_b.9.lock")
    odd = lock_path(trace, "../x/y z")
    assert odd.parent == trace.parent and odd.name == "cell.db..._x_y_z.lock"
    assert lock_path(trace, "a/b") != lock_path(trace, "a") and lock_path(trace, "a") != lock_path(trace, "b")


def _hold_by_hand(path: Path, content: bytes) -> int:
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    os.write(fd, content)
    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    return fd


@pytest.mark.parametrize(
    "content, named",
    [
        (b"", "another process"),  # it has the lock and has not written its name yet
        (b"{not json", "another process"),
        (b'{"pid": 42, "host": "pc"}', "another process"),  # half a record
        (b'{"pid": "x", "host": "pc", "since": 0, "what": "cell run"}', "another process"),
        (b"[]", "another process"),
    ],
)
def test_a_holder_that_wrote_no_whole_name_is_another_process(tmp_path, content, named):
    db = _db(tmp_path)
    fd = _hold_by_hand(lock_path(db, "sim"), content)
    try:
        with pytest.raises(CellBusy) as info:
            hold_cell(resolve(db, cell_id="sim"), CONTROLLER)
        assert info.value.holder == named and not info.value.controller
        assert str(info.value) == f"cell sim is held by {named} [{lock_path(db, 'sim')}]"
    finally:
        os.close(fd)
    hold_cell(resolve(db, cell_id="sim"), CONTROLLER).release()  # free again once that process is gone


def test_a_refusal_names_the_holder_and_says_whether_it_is_a_controller(tmp_path):
    db = _db(tmp_path)
    since = time.mktime((2026, 3, 4, 5, 6, 7, 0, 0, -1))
    for what, controller in ((CONTROLLER, True), ("cell lot pallet", False)):
        record = {"pid": 4242, "host": "line-3", "since": since, "what": what}
        fd = _hold_by_hand(lock_path(db, "sim"), json.dumps(record).encode())
        try:
            with pytest.raises(CellBusy) as info:
                hold_cell(resolve(db, cell_id="sim"), CONTROLLER)
            assert info.value.holder == f"pid 4242 on line-3 since 2026-03-04 05:06:07 ({what})"
            assert info.value.controller is controller
            with pytest.raises(CellBusy) as info, offline_action(resolve(db, cell_id="sim"), "cell lot bin"):
                pytest.fail("an offline action ran on a held cell")
            said = "its controller is running; give the action there (console, HMI), not offline"
            assert (said in info.value.message) is controller
        finally:
            os.close(fd)
            lock_path(db, "sim").unlink()


def test_the_lock_file_holds_exactly_this_holder_even_over_a_longer_old_record(tmp_path):
    db = _db(tmp_path)
    lock_path(db, "sim").write_text(json.dumps({"pid": 1, "host": "x" * 500, "since": 0, "what": "old"}))
    with hold_cell(resolve(db, cell_id="sim"), "cell lot pallet") as held:
        record = json.loads(lock_path(db, "sim").read_text())
        assert record == {
            "pid": os.getpid(),
            "host": held.me.host,
            "since": held.me.since,
            "what": "cell lot pallet",
        }
        with pytest.raises(CellBusy) as info:
            hold_cell(resolve(db, cell_id="sim"), CONTROLLER)
        assert info.value.holder == held.me.describe() and not info.value.controller
    with offline_action(resolve(db, cell_id="sim"), "cell lot bin"):
        pass  # released: an offline action may run


def test_the_lease_a_reader_sees_and_its_age(tmp_path):
    db = _db(tmp_path)
    where = resolve(db, cell_id="sim")
    assert controller_lease(resolve(tmp_path / "none.db", cell_id="sim")) is None  # no trace yet
    assert not (tmp_path / "none.db").exists(), "a reader creates nothing"
    old = tmp_path / "old.db"
    with sqlite3.connect(old) as conn:
        conn.execute("CREATE TABLE t (x)")
    assert controller_lease(resolve(old, cell_id="sim")) is None  # a file from before leases
    with sqlite3.connect(old) as conn:  # and the reader changed nothing in it, not even its journal mode
        assert conn.execute("PRAGMA journal_mode").fetchone()[0] == "delete"
    assert controller_lease(where) is None
    with (
        hold_cell(where, CONTROLLER, lease=True) as held,
        hold_cell(resolve(db, cell_id="b"), "cell run", lease=True),
    ):
        with sqlite3.connect(db) as conn:
            conn.execute("UPDATE leases SET t_heartbeat = t_heartbeat - 30 WHERE cell_id = 'sim'")
            rows = conn.execute("SELECT cell_id, pid FROM leases ORDER BY cell_id").fetchall()
        assert rows == [("b", os.getpid()), ("sim", os.getpid())], "one lease per cell"
        holder, age_s = controller_lease(where)
        assert holder == held.me and 30 <= age_s < 35
        assert controller_lease(resolve(db, cell_id="b"))[1] < 5
        engine = sa.create_engine(f"sqlite:///{db}")
        with engine.connect() as conn:
            t = conn.execute(sa.text("SELECT t_heartbeat FROM leases WHERE cell_id = 'sim'")).scalar()
            assert lease_age_s(conn, "sim", now=t + 12.5) == 12.5
            assert lease_age_s(conn, "nobody") is None
        engine.dispose()
    assert controller_lease(where) is None and controller_lease(resolve(db, cell_id="b")) is None


def test_the_lock_file_is_the_owner_s_to_write_and_a_symlink_is_refused_by_its_path(tmp_path):
    db = _db(tmp_path)
    old = os.umask(0o022)
    try:
        hold_cell(resolve(db, cell_id="sim"), CONTROLLER).release()
    finally:
        os.umask(old)
    assert lock_path(db, "sim").stat().st_mode & 0o777 == 0o644, "never executable, nor writable by others"
    lock_path(db, "sim").unlink()
    lock_path(db, "sim").symlink_to(tmp_path / "elsewhere")
    with pytest.raises(InputError) as info:
        hold_cell(resolve(db, cell_id="sim"), CONTROLLER)
    assert info.value.where == str(lock_path(db, "sim")) and "cannot open the cell's lock file" in str(
        info.value
    )
    assert not (tmp_path / "elsewhere").exists()
