"""The trace's books of the physical cell: pallets, slots, reject bin, gripper, write-ahead intents and the
operator's answers, on both engines."""

from __future__ import annotations

import pytest

from cell.trace import IntentRow, PhysicalState, TraceDB, TraceError, summarize_parts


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
    with pytest.raises(TraceError, match="^intent outcome 'dropped' is not one of picked, missed, placed"):
        db.settle_intent("dropped")
    assert db.physical_state().open_intent.kind == "reject"


def test_placed_and_rejected_washers_move_in_the_books(db):
    db.load_pallet(2, 2)
    held(db, "L-1")
    db.intend("L", "L-1", "place", pallet_id=1, slot=(0, 1))
    db.settle_intent("placed")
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
    assert (action["action"], action["detail"], action["source"]) == (
        "confirm_part",
        {"part_id": "L-1", "there": there},
        "cli",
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
    if there:
        assert (part.status, part.reject_bin, part.t_done) == ("done", "reject", 600.0)
    else:
        assert (part.status, part.verdict) == ("lost", "lost")
    db.empty_reject_bin(source="console")
    assert db.physical_state().reject_bin_count == 0
    assert [a["action"] for a in db.operator_actions()] == ["confirm_part", "bin_emptied"]
    with pytest.raises(TraceError, match=r"^part 'L-2' has no unconfirmed placement$"):
        db.answer_uncertain("L-2", True, source="hmi")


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
    db.intend("L", "L-x", "pick")  # not a number
    db.settle_intent("missed")
    assert db.max_part_number("L") == 5
    assert db.max_part_number("M") == 9


def test_reconcile_marks_only_parts_in_flight_unknown(db):
    db.start_lot("M", recipe_name="ka-20", recipe_digest="x")
    for pid, status in (("L-1", "placed"), ("L-2", "picked"), ("L-3", "rejected"), ("L-4", "new")):
        db.new_part("L", part_id=pid, status=status, verdict="good" if status == "placed" else None)
    db.new_part("M", part_id="M-1", status="inspected")
    assert db.reconcile("L", t=700.0) == ["L-2", "L-4"]
    p = db.part("L-2")
    assert (p.status, p.verdict, p.t_updated) == ("unknown", "unknown", 700.0)
    assert db.part("L-1").verdict == "good" and db.part("M-1").status == "inspected"
    assert db.reconcile() == ["M-1"]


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
