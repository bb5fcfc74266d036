"""The plant forwarder (cell/trace/sync.py) against a real PostgreSQL server, without stopping it: a server commit
that fails after every change of the batch was applied, the retry loop and the behind alarm while commits fail,
changes sent again, and the start's choice between the spool and the server.

A commit is made to fail on the server itself, by a deferred constraint trigger on ``sync_marks``: it runs at
COMMIT, after the batch's rows and the cell's mark were written, and raises while ``refuse_commit`` holds a row.
Another one makes a commit slow (``slow_commit``), holding the cell's mark row meanwhile.
"""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import pytest
import sqlalchemy as sa
from log_capture import captured_logs

from cell.cli import main
from cell.trace import schema as ts
from cell.trace.db import TraceDB, TraceError
from cell.trace.engine import make_engine, parse_target
from cell.trace.sync import RETRY_S, Forwarder

REFUSE_COMMITS = """
CREATE TABLE refuse_commit (why text);
CREATE FUNCTION refuse_commit() RETURNS trigger LANGUAGE plpgsql AS $$
BEGIN
    IF EXISTS (SELECT 1 FROM refuse_commit) THEN
        RAISE EXCEPTION USING MESSAGE = 'commit refused: ' || (SELECT why FROM refuse_commit LIMIT 1);
    END IF;
    RETURN NULL;
END $$;
CREATE TABLE slow_commit (s float);
CREATE FUNCTION slow_commit() RETURNS trigger LANGUAGE plpgsql AS $$
BEGIN
    PERFORM pg_sleep(s) FROM slow_commit;
    RETURN NULL;
END $$;
CREATE CONSTRAINT TRIGGER slow_commit AFTER INSERT OR UPDATE ON sync_marks
    DEFERRABLE INITIALLY DEFERRED FOR EACH ROW EXECUTE FUNCTION slow_commit();
CREATE CONSTRAINT TRIGGER refuse_commit AFTER INSERT OR UPDATE ON sync_marks
    DEFERRABLE INITIALLY DEFERRED FOR EACH ROW EXECUTE FUNCTION refuse_commit();
"""


class Server:
    """The server database of one test, read and steered over a connection of its own."""

    def __init__(self, url: str) -> None:
        assert main(["db", "upgrade", "--db", url]) == 0
        self.url = url
        self.engine = make_engine(parse_target(url))
        with self.engine.begin() as conn:
            conn.exec_driver_sql(REFUSE_COMMITS)

    def refuse(self, why: str | None) -> None:
        with self.engine.begin() as conn:
            conn.exec_driver_sql("DELETE FROM refuse_commit")
            if why is not None:
                conn.execute(sa.text("INSERT INTO refuse_commit VALUES (:why)"), {"why": why})

    def slow(self, seconds: float) -> None:
        """Each commit of a batch takes ``seconds`` more, holding the cell's mark row meanwhile."""
        with self.engine.begin() as conn:
            conn.exec_driver_sql("DELETE FROM slow_commit")
            conn.execute(sa.text("INSERT INTO slow_commit VALUES (:s)"), {"s": seconds})

    def mark_time(self, cell_id: str) -> float:
        with self.engine.connect() as conn:
            stmt = sa.select(ts.sync_marks.c.t).where(ts.sync_marks.c.cell_id == cell_id)
            return conn.execute(stmt).scalar()

    def mark(self, cell_id: str) -> int | None:
        with self.engine.connect() as conn:
            stmt = sa.select(ts.sync_marks.c.last_seq).where(ts.sync_marks.c.cell_id == cell_id)
            return conn.execute(stmt).scalar()

    def count(self, table: sa.Table, cell_id: str) -> int:
        with self.engine.connect() as conn:
            stmt = sa.select(sa.func.count()).select_from(table).where(table.c.cell_id == cell_id)
            return int(conn.execute(stmt).scalar())

    def close(self) -> None:
        self.engine.dispose()


@pytest.fixture
def server(pg_url):
    s = Server(pg_url)
    yield s
    s.close()


def _spool_parts(spool: Path, cell_id: str, lot: str, parts: range) -> None:
    """Parts of ``lot`` written into the cell's spool (the lot started on the first call): changes in its outbox."""
    with TraceDB(spool, cell_id=cell_id, spool=True) as db:
        if parts.start == 1:
            db.start_lot(lot, recipe_name="ka-20", recipe_digest="d")
        for n in parts:
            db.new_part(lot, part_id=f"{lot}-{n}", status="picked")


def _rows(url: str | Path, cell_id: str) -> dict[str, list[tuple]]:
    """Every row of ``cell_id``'s trace tables, in key order (the way both engines give them back)."""
    engine = make_engine(parse_target(url))
    try:
        with engine.connect() as conn:
            out = {}
            for table in ts.CELL_TABLES:
                keys = [table.c[c.name] for c in table.primary_key.columns]
                stmt = sa.select(table).where(table.c.cell_id == cell_id).order_by(*keys)
                out[table.name] = [tuple(r) for r in conn.execute(stmt)]
            return out
    finally:
        engine.dispose()


def _outbox(spool: Path) -> list[int]:
    with TraceDB(spool, cell_id="c", spool=True) as db, db.reading() as conn:
        return [seq for (seq,) in conn.execute(sa.select(ts.outbox.c.seq).order_by(ts.outbox.c.seq))]


def test_a_server_commit_that_fails_after_the_changes_were_applied_keeps_them_to_send_again(server, tmp_path):
    spool = tmp_path / "spool.db"
    _spool_parts(spool, "c", "L", range(1, 4))
    sent = _outbox(spool)
    assert len(sent) >= 4  # the lot and its three parts
    fwd = Forwarder(spool, server.url, "c")
    try:
        server.refuse("disk full")
        with pytest.raises(sa.exc.DBAPIError, match="commit refused: disk full"):
            fwd.send_once()
        # the whole batch rolled back on the server, the cell's mark too; the spool still holds every change
        assert (server.count(ts.parts, "c"), server.count(ts.lots, "c"), server.mark("c")) == (0, 0, None)
        assert _outbox(spool) == sent and fwd.pending_count() == len(sent)
        server.refuse(None)
        assert fwd.send_once() == len(sent)  # all of them applied now, none taken as already there
        assert (server.count(ts.parts, "c"), server.count(ts.lots, "c"), server.mark("c")) == (3, 1, sent[-1])
        assert fwd.pending_count() == 0 and fwd.send_once() == 0
        # the next batch: the cell's mark exists now and its update is what the failed commit loses
        _spool_parts(spool, "c", "L", range(4, 6))
        more = _outbox(spool)
        assert more and more[0] > sent[-1]
        server.refuse("serialization failure")
        with pytest.raises(sa.exc.DBAPIError, match="serialization failure"):
            fwd.send_once()
        assert (server.count(ts.parts, "c"), server.mark("c")) == (3, sent[-1])
        assert _outbox(spool) == more
        server.refuse(None)
        assert fwd.send_once() == len(more)
        assert (server.count(ts.parts, "c"), server.mark("c")) == (5, more[-1])
    finally:
        fwd.stop(0)


def test_changes_the_server_has_applied_are_not_applied_twice(server, tmp_path):
    """The cell died between the server's commit and the local delete: the batch comes again, partly new."""
    spool = tmp_path / "spool.db"
    _spool_parts(spool, "c", "L", range(1, 3))
    fwd = Forwarder(spool, server.url, "c")
    try:
        first = _outbox(spool)
        t0 = time.time()
        assert fwd.send_once() == len(first)
        t1 = server.mark_time("c")
        assert t0 <= t1 <= time.time()  # when the mark last moved
        _spool_parts(spool, "c", "L", range(3, 4))
        later = _outbox(spool)
        with TraceDB(spool, cell_id="c", spool=True) as db, db.transaction():
            # the first batch back in the outbox, as an insert the server must not apply again (an empty row
            # would fail there), in front of the part not sent yet
            for seq in first:
                change = {"op": "insert", "table": "parts", "row": {}}
                db._conn.execute(ts.outbox.insert().values(seq=seq, change=json.dumps(change)))
        assert fwd.send_once() == len(later)
        assert (server.count(ts.parts, "c"), server.mark("c"), fwd.pending_count()) == (3, later[-1], 0)
        t2 = server.mark_time("c")
        assert t2 > t1
        with TraceDB(spool, cell_id="c", spool=True) as db, db.transaction():  # all of it again: nothing new
            for seq in later:
                change = {"op": "insert", "table": "parts", "row": {}}
                db._conn.execute(ts.outbox.insert().values(seq=seq, change=json.dumps(change)))
        assert fwd.send_once() == 0 and fwd.pending_count() == 0
        assert (server.mark("c"), server.mark_time("c")) == (later[-1], t2)  # the mark did not move
    finally:
        fwd.stop(0)


def test_two_senders_of_one_spool_at_once_apply_each_change_once(server, tmp_path):
    """The forwarder's thread and a drain at close, or two starts: the second waits for the first's commit on
    the cell's mark row, then finds the changes applied."""
    spool = tmp_path / "spool.db"
    _spool_parts(spool, "c", "L", range(1, 2))
    a, b = Forwarder(spool, server.url, "c"), Forwarder(spool, server.url, "c")
    try:
        assert a.send_once() > 0  # the cell's mark row exists from here on
        _spool_parts(spool, "c", "L", range(2, 4))
        new = len(_outbox(spool))
        server.slow(0.6)
        got: list[int] = []
        first = threading.Thread(target=lambda: got.append(a.send_once()))
        first.start()
        time.sleep(0.2)
        got.append(b.send_once())
        first.join(10)
        assert sorted(got) == [0, new]
    finally:
        server.slow(0)
        a.stop(0)
        b.stop(0)
    assert server.count(ts.parts, "c") == 3


def test_inserts_of_other_columns_updates_and_deletes_reach_the_server_as_the_spool_has_them(
    server, tmp_path
):
    spool = tmp_path / "spool.db"
    with TraceDB(spool, cell_id="c", spool=True) as db:
        db.start_lot("L", recipe_name="ka-20", recipe_digest="d")
        db.new_part("L", part_id="L-1", status="picked", verdict="good")  # one column more than L-2
        db.new_part("L", part_id="L-2", status="picked")
        db.new_part("L", part_id="L-3", status="picked", verdict="good")
        db.update_part("L-1", verdict="reject", status="done")
        db.load_pallet(2, 3)
        db.confirm_physical_state(occupied=[(0, 0), (1, 2)], bin_count=1, source="test")
        db.confirm_physical_state(occupied=[(1, 2)], bin_count=2, source="test")  # deletes slot rows
        db.end_lot("L", "complete")
    fwd = Forwarder(spool, server.url, "c")
    try:
        assert fwd.send_once() > 0 and fwd.pending_count() == 0
    finally:
        fwd.stop(0)
    local, remote = _rows(spool, "c"), _rows(server.url, "c")
    assert remote == local
    assert len(remote["parts"]) == 3 and len(remote["pallet_slots"]) == 1


def test_a_spool_change_of_an_unknown_kind_is_refused_by_name(server, tmp_path):
    spool = tmp_path / "spool.db"
    _spool_parts(spool, "c", "L", range(1, 2))
    with TraceDB(spool, cell_id="c", spool=True) as db, db.transaction():
        change = {"op": "merge", "table": "parts", "key": {"cell_id": "c", "part_id": "L-1"}}
        db._conn.execute(ts.outbox.insert().values(seq=99, change=json.dumps(change)))
    fwd = Forwarder(spool, server.url, "c")
    try:
        with pytest.raises(TraceError, match=r"^spooled change 'merge' of parts: unknown operation$"):
            fwd.send_once()
        assert server.count(ts.parts, "c") == 0 and server.mark("c") is None  # nothing of the batch applied
    finally:
        fwd.stop(0)


def test_while_commits_fail_the_cell_is_reported_behind_and_caught_up_after(server, tmp_path):
    spool = tmp_path / "spool.db"
    _spool_parts(spool, "c", "L", range(1, 3))
    pending = len(_outbox(spool))
    reports: list[tuple[bool, str]] = []
    changed = threading.Event()

    def on_behind(behind: bool, message: str) -> None:
        reports.append((behind, message))
        changed.set()

    server.refuse("read-only")
    with captured_logs() as logs:
        fwd = Forwarder(spool, server.url, "c", behind_alarm_s=0.2, on_behind=on_behind)
        _reported_behind_then_caught_up(fwd, server, changed, reports, pending, spool)
    # one line each: the outage (once, however often it is retried), the alarm, the server back, caught up
    events = [(e["event"], e.get("error"), e.get("pending"), e.get("sent")) for e in logs]
    assert events == [
        ("trace.server_unreachable", "commit refused: read-only", None, None),
        ("trace.behind", None, pending, None),
        ("trace.server_back", "commit refused: read-only", None, None),
        ("trace.caught_up", None, None, pending),
    ]
    assert all(e["log_level"] == ("warning" if i < 2 else "info") for i, e in enumerate(logs))


def _reported_behind_then_caught_up(fwd, server, changed, reports, pending, spool) -> None:
    fwd.start()
    try:
        _until(changed.is_set, "a behind report while every commit fails", fwd)
        status = fwd.status()
        assert (
            status.behind is True
            and status.connected is False
            and status.sent == 0
            and status.pending == pending
        )
        assert "commit refused: read-only" in status.last_error
        assert reports == [(True, reports[0][1])]
        assert f"unreachable for 0.2 s: {pending} changes kept in the local spool {spool}" in reports[0][1]
        assert "commit refused: read-only" in reports[0][1]
        changed.clear()
        server.refuse(None)
        fwd.kick()
        _until(changed.is_set, "a caught-up report after the commits went through", fwd)
        status = fwd.status()
        assert status.behind is False and status.connected and status.sent == pending and status.pending == 0
        assert reports[1] == (False, "the trace server has every change of this cell again")
        assert server.count(ts.parts, "c") == 2
    finally:
        assert fwd.stop(1)
    assert len(reports) == 2  # one report each way


class _Waits(threading.Event):
    """The forwarder's wake-up event, recording how long each wait would be instead of waiting it out."""

    def __init__(self) -> None:
        super().__init__()
        self.seen: list[float | None] = []

    def wait(self, timeout: float | None = None) -> bool:
        self.seen.append(timeout)
        time.sleep(0.002)
        return self.is_set()


def _until(check, what: str, fwd: Forwarder | None = None) -> None:
    """Wait for ``check()``; with ``fwd``: fail at once when its thread died or it failed for a reason other
    than the commits this test refuses (a forwarder that cannot send is not waited for)."""
    deadline = time.monotonic() + 10
    while not check():
        assert time.monotonic() < deadline, what
        if fwd is not None:
            assert any(t.name == "trace-forwarder-c" for t in threading.enumerate()), f"{what}: thread ended"
            error = fwd.status().last_error
            assert error is None or error.startswith("commit refused"), f"{what}: {error}"
        time.sleep(0.01)


def test_retries_wait_longer_each_time_and_start_short_again_after_a_success(server, tmp_path):
    assert RETRY_S == (0.2, 0.5, 1.0, 2.0)  # the waits below: doubled, about, up to the last one
    spool = tmp_path / "spool.db"
    _spool_parts(spool, "c", "L", range(1, 2))
    server.refuse("a while")
    with captured_logs() as logs:
        fwd = Forwarder(spool, server.url, "c", behind_alarm_s=30)
        waits = fwd._kick = _Waits()
        _retried(fwd, server, waits, spool)
    # the outage once however often it is retried, from its first try; a new one after the server was back
    assert [(e["event"], e.get("error")) for e in logs][:3] == [  # (then the stop sends the last change)
        ("trace.server_unreachable", "commit refused: a while"),
        ("trace.server_back", "commit refused: a while"),
        ("trace.server_unreachable", "commit refused: again"),
    ]


def _retried(fwd: Forwarder, server: Server, waits: _Waits, spool: Path) -> None:
    fwd.start()
    try:
        _until(lambda: len(waits.seen) >= 6, "six tries", fwd)
        assert waits.seen[:6] == [0.2, 0.5, 1.0, 2.0, 2.0, 2.0]
        server.refuse(None)
        _until(lambda: fwd.pending_count() == 0, "sent", fwd)
        idle = len(waits.seen) + 1
        _until(lambda: len(waits.seen) >= idle + 3, "idle", fwd)
        assert set(waits.seen[idle:]) == {0.5}  # idle: a look at the spool every 0.5 s, or when kicked
        server.refuse("again")
        _spool_parts(spool, "c", "L", range(2, 3))

        def tries() -> list[float | None]:  # without the idle waits (0.5 is also the second try's)
            return [w for w in waits.seen[idle:] if w != 0.5]

        _until(lambda: len(tries()) >= 3, "three tries of the new change", fwd)
        assert tries()[:3] == [0.2, 1.0, 2.0]
    finally:
        server.refuse(None)
        fwd._kick = threading.Event()
        fwd._kick.set()
        fwd.stop(1)


def test_drain_waits_until_the_server_has_every_change_or_the_time_is_up(server, tmp_path):
    spool = tmp_path / "spool.db"
    with TraceDB(spool, cell_id="c", spool=True) as db:
        db.start_lot("L", recipe_name="ka-20", recipe_digest="d")
    server.refuse("a while")
    fwd = Forwarder(spool, server.url, "c", behind_alarm_s=30)
    fwd.start()
    try:
        assert fwd.pending_count() == 1
        t0 = time.monotonic()
        assert fwd.drain(0.3) is False
        assert time.monotonic() - t0 >= 0.3  # it waited its time
        server.refuse(None)
        assert fwd.drain(10) is True and fwd.pending_count() == 0
        assert fwd.drain(0) is True  # nothing to send: at once
    finally:
        fwd.stop(1)


def test_a_short_failure_is_retried_without_a_behind_report(server, tmp_path):
    spool = tmp_path / "spool.db"
    _spool_parts(spool, "c", "L", range(1, 2))
    reports: list[bool] = []
    server.refuse("a moment")
    fwd = Forwarder(spool, server.url, "c", behind_alarm_s=30, on_behind=lambda b, _m: reports.append(b))
    fwd.start()
    try:
        _until(lambda: fwd.status().last_error is not None, "a failed try", fwd)
        assert not fwd.status().connected
        server.refuse(None)
        _until(lambda: fwd.pending_count() == 0, "sent", fwd)
        assert fwd.status().connected and server.count(ts.parts, "c") == 1
    finally:
        fwd.stop(1)
    assert reports == []


def test_the_start_sends_the_spool_first_or_refuses_two_pcs_writing_as_one_cell(server, tmp_path):
    a, b = tmp_path / "a.db", tmp_path / "b.db"
    _spool_parts(a, "c", "L", range(1, 4))
    fwd = Forwarder(a, server.url, "c")
    assert fwd.sync_at_start() == "local" and fwd.pending_count() == 0 and fwd.status().connected
    fwd.stop(0)
    assert server.count(ts.parts, "c") == 3
    # a second PC with a spool of its own, behind the server and with changes of its own: refused, nothing sent
    _spool_parts(b, "c", "M", range(1, 2))
    fwd = Forwarder(b, server.url, "c")
    try:
        with pytest.raises(TraceError, match=r"two cell PCs write as one cell id") as err:
            fwd.sync_at_start()
        assert f"up to {server.mark('c')}" in str(err.value)
        assert fwd.pending_count() > 0 and server.count(ts.lots, "c") == 1
    finally:
        fwd.stop(0)
    # the first PC again, nothing new: its spool is as fresh as the server
    fwd = Forwarder(a, server.url, "c")
    assert fwd.sync_at_start() == "local"
    fwd.stop(0)


def test_a_new_cell_starts_from_its_spool_whatever_other_cells_have_on_the_server(server, tmp_path):
    TraceDB(tmp_path / "spool.db", cell_id="c", spool=True).close()
    fwd = Forwarder(tmp_path / "spool.db", server.url, "c")
    assert fwd.sync_at_start() == "local" and fwd.status().connected  # a new server too
    fwd.stop(0)
    with TraceDB(server.url, cell_id="other") as db:
        db.start_lot("X", recipe_name="ka-15", recipe_digest="x")
    fwd = Forwarder(tmp_path / "spool.db", server.url, "c")
    assert fwd.sync_at_start() == "local"
    fwd.stop(0)
    assert _rows(tmp_path / "spool.db", "other")["lots"] == []


def test_the_start_sends_the_whole_outbox_also_changes_the_server_has_already(server, tmp_path):
    """More changes than one batch, and in front of them the changes of the last batch the server applied
    before the cell died (its mark equals the spool's): all sent at start, none applied twice."""
    spool = tmp_path / "spool.db"
    _spool_parts(spool, "c", "L", range(1, 2))
    fwd = Forwarder(spool, server.url, "c")
    sent = _outbox(spool)
    assert fwd.send_once() == len(sent)
    fwd.stop(0)
    with TraceDB(spool, cell_id="c", spool=True) as db, db.transaction():
        change = {"op": "insert", "table": "parts", "row": {}}  # the server must not take it again
        for seq in sent:
            db._conn.execute(ts.outbox.insert().values(seq=seq, change=json.dumps(change)))
    fwd = Forwarder(spool, server.url, "c")
    assert fwd.sync_at_start() == "local" and fwd.pending_count() == 0
    fwd.stop(0)
    # 2100 new parts: more than one batch of BATCH changes
    with TraceDB(spool, cell_id="c", spool=True) as db, db.transaction():
        for n in range(2, 2102):
            db.new_part("L", part_id=f"L-{n}")
    fwd = Forwarder(spool, server.url, "c")
    assert fwd.sync_at_start() == "local" and fwd.pending_count() == 0
    fwd.stop(0)
    assert server.count(ts.parts, "c") == 2101


def test_a_spool_restored_from_an_old_backup_is_refreshed_from_the_server_and_goes_on_above_its_mark(
    server, tmp_path
):
    import shutil

    spool, backup = tmp_path / "spool.db", tmp_path / "backup.db"
    with TraceDB(server.url, cell_id="other") as db:  # another cell of the plant, on the same server
        db.start_lot("X", recipe_name="ka-15", recipe_digest="x")
        db.new_part("X", part_id="X-1")
    _spool_parts(spool, "c", "L", range(1, 3))
    fwd = Forwarder(spool, server.url, "c")
    assert fwd.sync_at_start() == "local"
    fwd.stop(0)
    shutil.copy(spool, backup)  # everything sent: the backup's outbox is empty
    _spool_parts(spool, "c", "L", range(3, 5))
    fwd = Forwarder(spool, server.url, "c")
    assert fwd.send_once() > 0
    fwd.stop(0)
    mark = server.mark("c")
    # the cell PC's disk restored from the backup: behind the server, nothing unsent
    with captured_logs() as logs:
        fwd = Forwarder(backup, server.url, "c")
        assert fwd.sync_at_start() == "server" and fwd.status().connected
        fwd.stop(0)
    assert [(e["event"], e["log_level"], e.get("last_seq")) for e in logs] == [
        ("trace.spool_refreshed_from_server", "warning", mark)
    ]
    assert _rows(backup, "c") == _rows(server.url, "c") and _rows(backup, "other")["parts"] == []
    # its next changes come after the server's mark, so the server takes them (none is taken as sent)
    _spool_parts(backup, "c", "L", range(5, 6))
    assert _outbox(backup)[0] == mark + 1
    fwd = Forwarder(backup, server.url, "c")
    assert fwd.sync_at_start() == "local"
    fwd.stop(0)
    assert server.count(ts.parts, "c") == 5 and server.count(ts.parts, "other") == 1


def test_a_new_spool_is_behind_a_server_that_has_a_single_change_of_the_cell(server, tmp_path):
    """The server's mark at 1 and no lot of the cell there: a spool that never wrote anything is behind it."""
    first = tmp_path / "first.db"
    with TraceDB(first, cell_id="c", spool=True) as db:
        db.operator_action("reset", {"why": "test"}, source="test")
    assert _outbox(first) == [1]
    fwd = Forwarder(first, server.url, "c")
    assert fwd.send_once() == 1 and server.mark("c") == 1 and server.count(ts.lots, "c") == 0
    fwd.stop(0)
    fresh = tmp_path / "fresh.db"
    TraceDB(fresh, cell_id="c", spool=True).close()
    fwd = Forwarder(fresh, server.url, "c")
    assert fwd.sync_at_start() == "server"
    fwd.stop(0)
    assert _rows(fresh, "c") == _rows(server.url, "c") and len(_rows(fresh, "c")["operator_actions"]) == 1


def test_a_new_spool_takes_the_rows_a_cell_wrote_on_the_server_without_one(server, tmp_path):
    with TraceDB(server.url, cell_id="c") as db:  # the cell wrote straight to the server: no mark there
        db.start_lot("L", recipe_name="ka-20", recipe_digest="d")
        db.new_part("L", part_id="L-1", status="picked")
    assert server.mark("c") is None
    spool = tmp_path / "spool.db"
    TraceDB(spool, cell_id="c", spool=True).close()
    fwd = Forwarder(spool, server.url, "c")
    assert fwd.sync_at_start() == "server"
    fwd.stop(0)
    assert _rows(spool, "c") == _rows(server.url, "c")
    fwd = Forwarder(spool, server.url, "c")
    assert fwd.sync_at_start() == "local"  # now it has them
    fwd.stop(0)


def test_an_unreachable_server_at_start_leaves_the_spool_as_it_is(tmp_path):
    import socket

    with socket.socket() as s:  # a port nothing listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    spool = tmp_path / "spool.db"
    _spool_parts(spool, "c", "L", range(1, 2))
    pending = len(_outbox(spool))
    fwd = Forwarder(spool, f"postgresql://cell@127.0.0.1:{port}/x", "c")
    try:
        assert fwd.sync_at_start() == "unreachable"
        status = fwd.status()
        assert not status.connected and status.pending == pending
        assert f"port {port} failed" in status.last_error and "\n" not in status.last_error
    finally:
        assert not fwd.stop(0)
