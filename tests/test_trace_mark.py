"""The intent mark decided on its own: what a trace's mark is, when a trace is behind its mark (a lost
intent, another intent in its place, an intent open that the mark has settled, a pallet lost or with fewer
occupied slots), which slot of the mark file is read after a torn write, and a DB missing under its mark."""

from __future__ import annotations

import dataclasses
import json
import zlib
from pathlib import Path

import pytest

from cell.trace import TraceDB
from cell.trace import mark as tm
from cell.trace.mark import SLOT_BYTES, Mark, MarkFile, TraceLost, behind, db_mark, known_mark, read_mark


def _part(db: TraceDB, n: int, pallet: int) -> str:
    pid = f"K-{n:05d}"
    db.intend("K", pid, "pick")
    db.new_part("K", part_id=pid, status="picked")
    db.settle_intent("picked")
    db.intend("K", pid, "place", pallet_id=pallet, slot=divmod(n - 1, 8))
    db.settle_intent("placed")
    return pid


@pytest.fixture
def db(tmp_path: Path):
    with TraceDB(tmp_path / "cell.db", cell_id="sim") as t:
        t.start_lot("K", recipe_name="r", recipe_digest="d" * 64)
        pallet = t.load_pallet(5, 8)
        _part(t, 1, pallet)
        _part(t, 2, pallet)
        yield t


def test_the_mark_of_a_trace_is_its_last_intent_and_its_pallet(db):
    m = db_mark(db)
    assert (m.kind, m.part_id, m.outcome) == ("place", "K-00002", "placed")
    assert m.intent_id == max(i.intent_id for i in db.intents())
    assert (m.occupied, m.rows, m.cols) == (2, 5, 8) and m.pallet_id == db.physical_state().pallet_id
    assert behind(db, m) is None


def test_the_mark_is_read_alike_on_both_engines(trace_db):
    with TraceDB(trace_db, cell_id="sim") as t:
        assert db_mark(t) == Mark()
        t.start_lot("K", recipe_name="r", recipe_digest="d" * 64)
        pallet = t.load_pallet(5, 8)
        _part(t, 1, pallet)
        _part(t, 2, pallet)
        m = db_mark(t)
        assert (m.intent_id, m.kind, m.part_id, m.outcome) == (4, "place", "K-00002", "placed")
        assert (m.pallet_id, m.occupied, m.rows, m.cols) == (pallet, 2, 5, 8)
        t.intend("K", "K-00003", "pick")
        assert (db_mark(t).intent_id, db_mark(t).outcome, db_mark(t).occupied) == (5, None, 2)


def test_an_empty_trace_has_an_empty_mark(tmp_path):
    with TraceDB(tmp_path / "new.db", cell_id="sim") as t:
        assert db_mark(t) == Mark()
        assert behind(t, Mark()) is None


def test_a_lost_intent_is_named(db):
    m = db_mark(db)
    lost = dataclasses.replace(m, intent_id=m.intent_id + 1, kind="pick", part_id="K-00003", outcome=None)
    assert behind(db, lost) == (
        f"its last intent is {m.intent_id}, its mark says intent {m.intent_id + 1} (pick K-00003)"
    )


def test_another_intent_under_the_mark_s_number_is_named(db):
    m = db_mark(db)
    assert behind(db, dataclasses.replace(m, kind="reject")) == (
        f"intent {m.intent_id} is place K-00002 in the DB, reject K-00002 in its mark"
    )
    assert behind(db, dataclasses.replace(m, part_id="K-00009")) == (
        f"intent {m.intent_id} is place K-00002 in the DB, place K-00009 in its mark"
    )
    # a mark written without the part id (a very long one) is checked on the kind alone
    assert behind(db, dataclasses.replace(m, part_id=None)) is None
    assert "in its mark" in behind(db, dataclasses.replace(m, part_id=None, kind="pick"))


def test_an_intent_open_in_the_db_that_its_mark_has_settled_is_named(db):
    pallet = db.physical_state().pallet_id
    db.intend("K", "K-00003", "pick")
    m = db_mark(db)
    assert m.outcome is None and behind(db, m) is None  # open in both
    assert behind(db, dataclasses.replace(m, outcome="picked")) == (
        f"intent {m.intent_id} (pick K-00003) is open, its mark has it picked"
    )
    db.new_part("K", part_id="K-00003", status="picked")
    db.settle_intent("picked")
    assert behind(db, dataclasses.replace(m, outcome="picked")) is None
    assert pallet is not None


def test_a_pallet_lost_or_with_fewer_occupied_slots_is_named(db):
    m = db_mark(db)
    assert behind(db, dataclasses.replace(m, pallet_id=m.pallet_id + 5)) == (
        f"pallet {m.pallet_id + 5} of its mark is not in the DB"
    )
    assert behind(db, dataclasses.replace(m, occupied=3)) == (
        f"pallet {m.pallet_id} has 2 occupied slots, its mark says 3"
    )
    # a mark behind its DB (a power cut after the commit, before the mark) passes
    assert behind(db, dataclasses.replace(m, occupied=1)) is None
    assert behind(db, dataclasses.replace(m, intent_id=0, occupied=2)) is None
    assert behind(db, dataclasses.replace(m, intent_id=0, pallet_id=None, occupied=9)) is None


def test_another_cell_s_rows_do_not_stand_in_for_this_cell_s(tmp_path):
    path = tmp_path / "two.db"
    with TraceDB(path, cell_id="other") as o:
        o.start_lot("K", recipe_name="r", recipe_digest="d" * 64)
        pallet = o.load_pallet(5, 8)
        _part(o, 1, pallet)
        _part(o, 2, pallet)
        theirs = db_mark(o)
    with TraceDB(path, cell_id="sim") as t:
        assert db_mark(t) == Mark(), "the other cell's intents and pallet are not this cell's"
        assert behind(t, theirs) is not None
        no_pallet = dataclasses.replace(theirs, intent_id=0)
        assert behind(t, no_pallet) == f"pallet {theirs.pallet_id} of its mark is not in the DB"
        t.start_lot("S", recipe_name="r", recipe_digest="d" * 64)
        assert behind(t, dataclasses.replace(no_pallet, pallet_id=t.load_pallet(5, 8))).startswith("pallet ")


def test_the_newest_valid_slot_wins_and_a_torn_write_spoils_one_slot(tmp_path):
    path = tmp_path / "cell.db.mark"
    assert read_mark(path) is None
    f = MarkFile(path)
    f.write(Mark(intent_id=1, kind="pick", part_id="K-1"))
    assert read_mark(path).intent_id == 1 and read_mark(path).seq == 1
    f.write(Mark(intent_id=2, kind="place", part_id="K-1", outcome="placed", pallet_id=1, occupied=1))
    got = read_mark(path)
    assert (got.intent_id, got.outcome, got.occupied, got.seq) == (2, "placed", 1, 2)
    assert f.syncs == 2
    f.close()
    raw = bytearray(path.read_bytes())
    assert len(raw) == 2 * SLOT_BYTES
    raw[SLOT_BYTES - 3 : SLOT_BYTES] = b"xyz"  # seq 2 sits in slot 0: its tail torn does not matter (padding)
    raw[20] ^= 0xFF  # a torn byte inside slot 0's JSON: its crc fails, slot 1 (seq 1) is read
    path.write_bytes(bytes(raw))
    assert read_mark(path).intent_id == 1
    again = MarkFile(path)  # a writer reopening carries on after the newest valid slot
    again.write(Mark(intent_id=3, kind="pick", part_id="K-2"))
    again.close()
    assert (read_mark(path).intent_id, read_mark(path).seq) == (3, 2)


def test_a_mark_with_no_valid_slot_is_a_finding_and_an_empty_one_is_none(tmp_path):
    path = tmp_path / "m"
    path.write_bytes(b"\0" * (2 * SLOT_BYTES))
    assert read_mark(path) is None  # created, never written
    path.write_bytes(b"\0" * 3)
    assert read_mark(path) is None
    for junk in (b"\1" * 3, b"X" * (2 * SLOT_BYTES)):
        path.write_bytes(junk)
        with pytest.raises(TraceLost) as info:
            read_mark(path)
        assert info.value.where == str(path)
        assert info.value.message == "the trace's mark is unreadable (both slots damaged)"
    f = MarkFile(path)
    f.write(Mark(intent_id=4, kind="pick"))
    f.close()
    raw = bytearray(path.read_bytes())
    raw[SLOT_BYTES + 1] ^= 0xFF  # the length of the only written slot (seq 1 is slot 1)
    path.write_bytes(bytes(raw))
    with pytest.raises(TraceLost):
        read_mark(path)


def test_a_very_long_part_id_keeps_the_counts_in_the_slot(tmp_path):
    path = tmp_path / "m"
    f = MarkFile(path, sync=False)
    f.write(Mark(intent_id=7, kind="place", part_id="K-" + "9" * 600, pallet_id=2, occupied=5))
    f.close()
    got = read_mark(path)
    assert (got.intent_id, got.kind, got.part_id, got.pallet_id, got.occupied) == (7, "place", None, 2, 5)
    assert f.syncs == 0


def test_a_db_missing_under_its_mark_is_named(tmp_path):
    db = tmp_path / "cell.db"
    f = MarkFile(tm.mark_path(db))
    f.write(Mark(intent_id=12, kind="place", part_id="K-3"))
    f.close()
    assert tm.check(db) == "the trace DB is missing, its mark says intent 12"
    empty = tmp_path / "empty.db"
    f = MarkFile(tm.mark_path(empty))
    f.write(Mark())
    f.close()
    assert tm.check(empty) is None, "a mark with no intent yet: a new trace"
    empty.touch()
    assert tm.check(empty) is None
    gone = tmp_path / "gone.db"
    gone.touch()
    f = MarkFile(tm.mark_path(gone))
    f.write(Mark(intent_id=5, kind="pick", part_id="K-1"))
    f.close()
    assert tm.check(gone) == "the trace DB holds no trace, its mark says intent 5 (pick K-1)"


def test_the_start_check_reads_the_cell_s_own_rows(tmp_path):
    path = tmp_path / "two.db"
    with TraceDB(path, cell_id="other") as o:
        o.start_lot("K", recipe_name="r", recipe_digest="d" * 64)
        _part(o, 1, o.load_pallet(5, 8))
    with TraceDB(path, cell_id="sim") as t:
        t.start_lot("S", recipe_name="r", recipe_digest="d" * 64)
        pallet = t.load_pallet(5, 8)
        t.intend("S", "S-00001", "pick")
        mark = db_mark(t)
    f = MarkFile(tm.mark_path(path))
    f.write(mark)
    f.close()
    assert tm.check(path, cell_id="sim") is None
    assert tm.check(path, cell_id="other") is not None, "the other cell's rows are not what the mark says"
    assert mark.pallet_id == pallet


def test_only_occupied_slots_of_the_mark_s_pallet_count(db):
    m = db_mark(db)
    # a place the operator must answer: its slot is uncertain, not occupied
    db.intend("K", "K-00003", "pick")
    db.new_part("K", part_id="K-00003", status="picked")
    db.settle_intent("picked")
    db.intend("K", "K-00003", "place", pallet_id=m.pallet_id, slot=(0, 2))
    db.settle_intent("asked")
    assert behind(db, dataclasses.replace(db_mark(db), occupied=3)) == (
        f"pallet {m.pallet_id} has 2 occupied slots, its mark says 3"
    )


def test_the_kept_mark_is_the_read_one_after_every_kind_of_write_a_rollback_or_another_connection_s_commit(
    db,
):
    """The writer's mark is kept by the connection's own intents and settles, without reading it; each way it can
    change otherwise is seen (a write of another kind, a rollback, another connection's commit): the kept mark
    is then what a fresh connection reads."""

    def fresh() -> Mark:
        with TraceDB(db.path, readonly=True, cell_id="sim") as other:
            return db_mark(other)

    assert known_mark(db) == db_mark(db) == fresh()
    pid = _part(db, 3, known_mark(db).pallet_id)  # intents, settles and a slot written on this connection
    assert known_mark(db) == fresh() and known_mark(db).occupied == 3
    with pytest.raises(RuntimeError), db.transaction():  # a slot written, its mark kept, then rolled back
        db.intend("K", "K-00004", "pick")
        db.new_part("K", part_id="K-00004", status="picked")
        assert known_mark(db).intent_id == db_mark(db).intent_id and known_mark(db).outcome is None
        db.settle_intent("picked")
        db.intend("K", "K-00004", "place", pallet_id=known_mark(db).pallet_id, slot=(0, 3))
        db.settle_intent("placed")
        assert known_mark(db) == db_mark(db) and known_mark(db).occupied == 4
        raise RuntimeError("rolled back")
    assert known_mark(db) == fresh() and known_mark(db).occupied == 3
    with TraceDB(db.path, cell_id="sim") as other:  # another connection takes a washer off the pallet
        other.confirm_physical_state(occupied=[(0, 0)], bin_count=0, source="test")
    assert known_mark(db) == fresh() and known_mark(db).occupied == 1
    db.confirm_physical_state(occupied=None, bin_count=0, source="test")  # a write of another kind here
    assert known_mark(db) == fresh() and known_mark(db).occupied == 0
    assert pid == "K-00003"


def test_the_slots_of_an_exchanged_pallet_are_not_the_new_one_s(db):
    new = db.load_pallet(5, 8)
    assert behind(db, dataclasses.replace(db_mark(db), pallet_id=new, occupied=1)) == (
        f"pallet {new} has 0 occupied slots, its mark says 1"
    )


def test_a_slot_is_read_within_its_own_512_bytes(tmp_path):
    path = tmp_path / "m"
    # a length that runs past slot 0 into slot 1, with a checksum that matches those bytes: still torn
    body = json.dumps({"intent_id": 9, "kind": "pick", "part_id": "K-" + "7" * 580, "seq": 5}).encode()
    assert SLOT_BYTES < 8 + len(body) < 2 * SLOT_BYTES
    path.write_bytes((tm._HEAD.pack(len(body), zlib.crc32(body)) + body).ljust(2 * SLOT_BYTES, b"\0"))
    with pytest.raises(TraceLost):
        read_mark(path)
    # bytes past the two slots are none of the mark's
    path.write_bytes(b"\0" * (2 * SLOT_BYTES) + b"junk")
    assert read_mark(path) is None
