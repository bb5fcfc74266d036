"""The trace's books of the physical cell: pallets, slots, reject bin, gripper, write-ahead intents and the
operator's answers, on both engines."""

from __future__ import annotations

import pytest
import sqlalchemy as sa
from log_capture import captured_logs

from cell.trace import schema as ts
from cell.trace.db import IntentRow, PhysicalState, TraceDB, TraceError, summarize_parts


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        self.t += 1.0
        return self.t


@pytest.fixture
def db(trace_db):
    with TraceDB(trace_db, clock=Clock()) as d:
        d.start_lot("L", recipe_name="ka-20", recipe_digest="x")
        yield d


def held(db: TraceDB, pid: str) -> None:
    """A washer picked: its record and a confirmed pick intent."""
    db.new_part("L", part_id=pid, status="picked")
    db.intend("L", pid, "pick")
    db.settle_intent("picked")


def test_an_empty_trace_has_no_pallet_an_empty_bin_and_nothing_in_the_gripper(db):
    assert db.physical_state() == PhysicalState(None, None, None, {}, 0, None, None, None)


def test_loading_a_pallet_removes_the_one_in_place(db):
    assert db.load_pallet(2, 3) == 1
    assert db.load_pallet(4, 5) == 2
    ps = db.physical_state()
    assert (ps.pallet_id, ps.pallet_rows, ps.pallet_cols) == (2, 4, 5)
    assert db.load_pallet(1, 1, pallet_id=9) == 9
    assert db.physical_state().pallet_id == 9
    assert db.load_pallet(2, 2) == 10  # above every pallet id given out
    assert db.load_pallet(3, 3, pallet_id=5) == 5  # in place, though a removed pallet has a higher id
    assert db.physical_state().pallet_id == 5


def rows(db: TraceDB, table: sa.Table, *cols: str) -> list[tuple]:
    """The trace's own record of a table (what a plant reads with SQL), in key order."""
    with db.reading() as conn:
        stmt = sa.select(*(table.c[c] for c in cols)).where(table.c.cell_id == db.cell_id)
        return [tuple(r) for r in conn.execute(stmt.order_by(table.c[cols[0]]))]


def test_the_pallet_record_keeps_when_each_pallet_was_loaded_and_removed(db):
    db.load_pallet(2, 2, t=10.0)
    db.load_pallet(2, 2, t=20.0)
    db.load_pallet(2, 2, t=30.0)
    assert rows(db, ts.pallets, "pallet_id", "t_loaded", "t_removed") == [
        (1, 10.0, 20.0),
        (2, 20.0, 30.0),
        (3, 30.0, None),
    ]


def test_slots_are_those_of_the_pallet_in_place(db):
    db.load_pallet(2, 2)
    held(db, "L-1")
    db.intend("L", "L-1", "place", pallet_id=1, slot=(0, 0))
    db.settle_intent("placed")
    db.load_pallet(2, 2)
    assert db.physical_state().slots == {} and db.pallet_map() == {(1, 0, 0): "L-1"}


def test_only_the_pallet_in_place_blocks_an_exchange_with_its_unconfirmed_slots(db):
    """A placement on pallet 1 left open while the operator exchanged the pallet: its question concerns the
    removed pallet and does not stop the next exchange."""
    db.load_pallet(2, 2)
    held(db, "L-1")
    db.intend("L", "L-1", "place", pallet_id=1, slot=(0, 0))
    db.load_pallet(2, 2)
    db.settle_intent("asked")
    assert db.physical_state().slots == {}
    assert db.load_pallet(2, 2) == 3


def test_a_pick_intent_is_open_until_settled_and_blocks_a_second_one(db):
    db.new_part("L", part_id="L-1")
    assert db.intend("L", "L-1", "pick", detail={"why": "test"}, t=50.0) == 1
    with pytest.raises(
        TraceError, match=r"^an intent is still open: place L-1 must wait for its confirmation$"
    ):
        db.intend("L", "L-1", "place", pallet_id=1, slot=(0, 0))
    ps = db.physical_state()
    assert ps.open_intent == IntentRow(1, "L", "L-1", "pick", None, None, {"why": "test"}, 50.0, None, None)
    assert ps.gripper_part is None
    db.settle_intent("picked", t=60.0)
    ps = db.physical_state()
    assert ps.open_intent is None and ps.gripper_part == "L-1"
    (row,) = db.intents("L")
    assert (row.outcome, row.t_done) == ("picked", 60.0)
    with pytest.raises(TraceError, match="^intent kind 'drop': must be pick, place or reject$"):
        db.intend("L", "L-1", "drop")
    with pytest.raises(TraceError, match=r"^no open intent to settle as 'placed'$"):
        db.settle_intent("placed")


@pytest.mark.parametrize("outcome", ["missed", "not_done"])
def test_a_missed_or_not_done_motion_leaves_the_books_as_they_were(db, outcome):
    held(db, "L-1")
    db.load_pallet(2, 2)
    db.intend("L", "L-1", "place", pallet_id=1, slot=(1, 0))
    db.settle_intent(outcome)
    ps = db.physical_state()
    assert ps.slots == {} and ps.gripper_part == "L-1" and ps.open_intent is None
    assert db.intents("L")[-1].outcome == outcome


def test_an_unknown_outcome_is_refused_and_the_intent_stays_open(db):
    held(db, "L-1")
    db.intend("L", "L-1", "reject")
    with pytest.raises(
        TraceError,
        match="^intent outcome 'dropped' is not one of picked, missed, placed, rejected, not_done, asked, lost$",
    ):
        db.settle_intent("dropped")
    assert db.physical_state().open_intent.kind == "reject"


def test_placed_and_rejected_washers_move_in_the_books(db):
    db.load_pallet(2, 2)
    held(db, "L-1")
    db.intend("L", "L-1", "place", pallet_id=1, slot=(0, 1))
    db.settle_intent("placed")
    assert db.physical_state().gripper_part is None
    for pid in ("L-2", "L-3"):
        held(db, pid)
        db.intend("L", pid, "reject")
        db.settle_intent("rejected")
    ps = db.physical_state()
    assert ps.slots == {(0, 1): ("L-1", "occupied")}
    assert ps.reject_bin_count == 2 and ps.gripper_part is None
    assert db.pallet_map() == {(1, 0, 1): "L-1"} and db.pallet_map(1) == {(1, 0, 1): "L-1"}
    assert db.pallet_map(2) == {}


def test_a_slot_is_never_given_two_washers(db):
    db.load_pallet(2, 2)
    held(db, "L-1")
    db.intend("L", "L-1", "place", pallet_id=1, slot=(0, 1))
    db.settle_intent("placed")
    held(db, "L-2")
    db.intend("L", "L-2", "place", pallet_id=1, slot=(0, 1))
    with pytest.raises(TraceError, match=r"^pallet 1 slot 0,1 already holds L-1$"):
        db.settle_intent("placed")
    ps = db.physical_state()  # the whole settle rolled back
    assert ps.gripper_part == "L-2" and ps.open_intent.slot == (0, 1)
    db.settle_intent("not_done")
    db.intend("L", "L-2", "place", pallet_id=1, slot=(1, 0))
    db.settle_intent("placed")
    assert db.physical_state().slots == {(0, 1): ("L-1", "occupied"), (1, 0): ("L-2", "occupied")}


@pytest.mark.parametrize("there", [True, False])
def test_an_unconfirmed_placement_waits_for_the_operator(db, there):
    db.load_pallet(2, 2)
    held(db, "L-1")
    db.intend("L", "L-1", "place", pallet_id=1, slot=(1, 1))
    db.settle_intent("asked")
    ps = db.physical_state()
    assert ps.slots == {(1, 1): ("L-1", "uncertain")} and ps.gripper_part is None
    with pytest.raises(
        TraceError, match="^the pallet in place has unconfirmed slots: answer them before exchanging"
    ):
        db.load_pallet(2, 2)
    assert db.answer_uncertain("L-1", there, source="cli", t=500.0) == "slot"
    part = db.part("L-1")
    assert part.t_updated == 500.0
    assert rows(db, ts.pallet_slots, "pallet_id", "state", "t") == ([(1, "occupied", 500.0)] if there else [])
    if there:
        assert db.physical_state().slots == {(1, 1): ("L-1", "occupied")}
        assert (part.status, part.pallet_id, part.slot_row, part.slot_col, part.t_done) == (
            "done",
            "1",
            1,
            1,
            500.0,
        )
    else:
        assert db.physical_state().slots == {}
        assert (part.status, part.verdict, part.t_done) == ("lost", "lost", 500.0)
    (action,) = db.operator_actions()
    assert (action["action"], action["detail"], action["source"], action["t"]) == (
        "confirm_part",
        {"part_id": "L-1", "there": there},
        "cli",
        500.0,
    )
    assert db.load_pallet(2, 2) == 2  # answered: the pallet may be exchanged


@pytest.mark.parametrize("there", [True, False])
def test_an_unconfirmed_drop_waits_for_the_operator(db, there):
    held(db, "L-1")
    db.intend("L", "L-1", "reject")
    db.settle_intent("rejected")
    held(db, "L-2")
    db.intend("L", "L-2", "reject")
    db.settle_intent("asked")
    ps = db.physical_state()
    assert (ps.reject_bin_count, ps.reject_bin_uncertain, ps.gripper_part) == (1, "L-2", None)
    with pytest.raises(
        TraceError, match="^the reject bin has an unconfirmed drop: answer it before emptying"
    ):
        db.empty_reject_bin(source="console")
    assert db.answer_uncertain("L-2", there, source="hmi", t=600.0) == "bin"
    ps = db.physical_state()
    assert ps.reject_bin_uncertain is None and ps.reject_bin_count == (2 if there else 1)
    part = db.part("L-2")
    assert part.t_updated == 600.0 and db.operator_actions()[-1]["t"] == 600.0
    if there:
        assert (part.status, part.reject_bin, part.t_done) == ("done", "reject", 600.0)
    else:
        assert (part.status, part.verdict) == ("lost", "lost")
    db.empty_reject_bin(source="console", t=700.0)
    assert db.physical_state().reject_bin_count == 0
    assert [(a["action"], a["detail"], a["t"]) for a in db.operator_actions()] == [
        ("confirm_part", {"part_id": "L-2", "there": there}, 600.0),
        ("bin_emptied", None, 700.0),
    ]
    with pytest.raises(TraceError, match=r"^part 'L-2' has no unconfirmed placement$"):
        db.answer_uncertain("L-2", True, source="hmi")


def test_an_answer_concerns_the_named_part_only(db):
    db.load_pallet(2, 2)
    for pid, kind, slot in (("L-1", "place", (0, 0)), ("L-2", "place", (0, 1)), ("L-3", "reject", None)):
        held(db, pid)
        db.intend("L", pid, kind, pallet_id=1 if slot else None, slot=slot)
        db.settle_intent("asked" if pid != "L-2" else "placed")
    with pytest.raises(TraceError, match="^part 'L-2' has no unconfirmed placement$"):
        db.answer_uncertain("L-2", True, source="hmi")  # placed and confirmed: nothing to answer
    assert db.answer_uncertain("L-3", True, source="hmi") == "bin"
    ps = db.physical_state()
    assert (
        ps.slots == {(0, 0): ("L-1", "uncertain"), (0, 1): ("L-2", "occupied")} and ps.reject_bin_count == 1
    )
    assert db.part("L-3").t_done is not None  # the DB's clock when the caller gives no time


def test_a_washer_lost_from_the_gripper_leaves_it_empty(db):
    held(db, "L-1")
    db.intend("L", "L-1", "place", pallet_id=1, slot=(0, 0))
    db.settle_intent("lost")
    ps = db.physical_state()
    assert ps.gripper_part is None and ps.slots == {} and ps.reject_bin_count == 0


def test_highest_part_number_counts_pick_intents_of_the_lot_only(db):
    db.start_lot("M", recipe_name="ka-20", recipe_digest="x")
    db.new_part("L", part_id="L-00002")
    db.intend("L", "L-00005", "pick")
    db.settle_intent("missed")
    db.intend("M", "M-00009", "pick")  # another lot
    db.settle_intent("missed")
    db.intend("L", "L-00007", "reject")  # not a pick: its part has a record
    db.settle_intent("missed")
    for odd in ("L-x", "junk"):  # not a part number
        db.intend("L", odd, "pick")
        db.settle_intent("missed")
    assert db.max_part_number("L") == 5
    assert db.max_part_number("M") == 9
    db.start_lot("2026-12-A", recipe_name="ka-20", recipe_digest="x")  # a lot id with dashes
    db.intend("2026-12-A", "2026-12-A-00003", "pick")
    db.settle_intent("missed")
    assert db.max_part_number("2026-12-A") == 3


def test_reconcile_marks_only_parts_in_flight_unknown_in_lot_and_part_order(trace_db):
    with captured_logs() as logs, TraceDB(trace_db) as db:
        db.start_lot("M", recipe_name="ka-20", recipe_digest="x")
        db.start_lot("L", recipe_name="ka-20", recipe_digest="x")
        db.new_part("M", part_id="M-1", status="inspected")  # recorded first, reported after lot L
        for pid, status in (("L-4", "new"), ("L-1", "placed"), ("L-2", "picked"), ("L-3", "rejected")):
            db.new_part("L", part_id=pid, status=status, verdict="good" if status == "placed" else None)
        assert db.reconcile("L", t=700.0) == ["L-2", "L-4"]
        p = db.part("L-2")
        assert (p.status, p.verdict, p.t_updated) == ("unknown", "unknown", 700.0)
        assert db.part("L-1").verdict == "good" and db.part("M-1").status == "inspected"
        db.new_part("M", part_id="M-2", status="picked")
        assert db.reconcile() == ["M-1", "M-2"]
        db.update_part("L-3", status="picked")
        db.update_part("M-1", status="picked")
        assert db.reconcile() == ["L-3", "M-1"]
        assert db.reconcile() == []
    warned = [(e["event"], e.get("parts")) for e in logs if e["log_level"] == "warning"]
    assert warned == [
        ("trace.reconciled", ["L-2", "L-4"]),
        ("trace.reconciled", ["M-1", "M-2"]),
        ("trace.reconciled", ["L-3", "M-1"]),
    ]


def test_a_new_part_starts_with_no_motions_and_status_new(db):
    p = db.part(db.new_part("L"))
    assert (p.flips, p.feeder_moves, p.pick_attempts, p.status) == (0, 0, 0, "new")
    with pytest.raises(TraceError, match=r"^part id 'L-x' must be 'L-<n>'$"):
        db.new_part("L", part_id="L-x")


def test_only_an_unfinished_lot_is_resumed(db):
    with pytest.raises(TraceError, match="^no lot 'Z'$"):
        db.reopen_lot("Z")
    db.end_lot("L", "aborted")
    assert db.open_lots() == []
    db.reopen_lot("L")
    lot = db.lot("L")
    assert (lot.end_state, lot.t_ended) == (None, None) and [x.lot_id for x in db.open_lots()] == ["L"]
    db.end_lot("L", "complete")
    with pytest.raises(TraceError, match="^lot 'L' is complete: nothing to resume$"):
        db.reopen_lot("L")


def test_clearing_an_alarm_twice_keeps_the_first_clear_time(db):
    a = db.raise_alarm("L", "E1", "fault", "m")
    db.clear_alarm(a, t=10.0)
    db.clear_alarm(a, t=20.0)
    assert db.alarms("L")[0].t_cleared == 10.0
    with pytest.raises(TraceError, match="^no alarm 99$"):
        db.clear_alarm(99)


def test_summary_counts_each_verdict_and_a_missing_one_as_unknown(db):
    for n, verdict in enumerate(("good", "good", "reject", None, "lost"), start=1):
        db.new_part("L", part_id=f"L-{n}", verdict=verdict)
    assert summarize_parts(db.parts("L")) == {"good": 2, "reject": 1, "lost": 1, "unknown": 1}
