"""The workflow core by itself: every step and every device outcome, no simulator, renderer or classifier.

The core is driven the way the runner drives it: ``next_action()``, then the result method of that action. The
invariant checked throughout: every washer the core reserved a part id for is in exactly one place of its books
(the gripper, a pallet slot, the reject bin, lost, or a question to the operator), never two, never none.
"""

from __future__ import annotations

import subprocess
import sys

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cell.core.workflow import (
    STEP_TABLE,
    STEPS,
    CellMemory,
    Complete,
    Fault,
    Feed,
    Hold,
    InFlight,
    Inspect,
    Intent,
    Look,
    PalletMap,
    Pick,
    Place,
    Reject,
    RejectBin,
    Suspend,
    Workflow,
    WorkflowSettings,
)
from cell.strategy import DEFAULT_TABLE, Action, FeederCounts, FeederStrategy, StrategyRow

LOT = "L1"
PICKABLE = FeederCounts(pickable_correct=1, correct=1, total=3)
ONLY_WRONG_SIDE = FeederCounts(incorrect=3, total=3)
EMPTY = FeederCounts()
TARGET = object()  # the core treats targets as opaque


def strategy() -> FeederStrategy:
    rows = [StrategyRow.model_validate(r) for r in DEFAULT_TABLE]
    return FeederStrategy(rows, {a: (3, 5) for a in Action if a is not Action.PICK})


def core(*, target=3, rows=2, cols=2, bin_capacity=2, flips=4, picks=3, dispenses=2, memory=None) -> Workflow:
    s = WorkflowSettings(LOT, target, rows, cols, bin_capacity, flips, picks, dispenses)
    memory = memory or CellMemory(PalletMap(1, rows, cols), RejectBin(0, bin_capacity))
    return Workflow(s, strategy(), memory)


def test_no_simulator_renderer_classifier_or_event_loop_is_imported():
    code = "import sys, cell.core.workflow; print(' '.join(sorted({m.split('.')[0] for m in sys.modules})))"
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True
    ).stdout.split()
    for name in ("sim_adapters", "vision", "sklearn", "cv2", "asyncio", "serial", "pymodbus"):
        assert name not in out, f"the core pulls in {name}"


def books(c: Workflow, reserved: set[str]) -> dict[str, list[str]]:
    """Where each reserved part id is according to the core."""
    m = c.memory
    where: dict[str, list[str]] = {pid: [] for pid in reserved}
    for slot, pid in m.pallet.occupied.items():
        where.setdefault(pid, []).append(f"slot{slot}")
    for slot, pid in m.pallet.uncertain.items():
        where.setdefault(pid, []).append(f"uncertain{slot}")
    if m.in_flight is not None and m.in_flight.held:
        where.setdefault(m.in_flight.part_id, []).append("gripper")
    return where


def pick_one(c: Workflow) -> str:
    assert isinstance(c.next_action(), Look)
    assert c.seen(PICKABLE, (TARGET,)) is None
    a = c.next_action()
    assert isinstance(a, Pick) and a.target is TARGET and a.intent == Intent("pick", a.part_id)
    assert c.picked(True) is not None
    return a.part_id


def deliver(c: Workflow, verdict: str = "good") -> Place | Reject:
    assert isinstance(c.next_action(), Inspect)
    c.inspected(verdict, () if verdict == "good" else ("short",))
    a = c.next_action()
    assert isinstance(a, Place | Reject)
    assert c.released(False) is None
    return a


# --------------------------------------------------------------------------------------------- step table


def test_step_table_names_every_step_and_the_action_it_performs():
    assert {row[0] for row in STEP_TABLE} == set(STEPS)
    c = core()
    performed = {}
    for step in ("identify", "pick", "inspect", "palletize"):
        c2 = core()
        if step in ("pick", "inspect", "palletize"):
            c2.seen(PICKABLE, (TARGET,))
        if step in ("inspect", "palletize"):
            c2.next_action()
            c2.picked(True)
        if step == "palletize":
            c2.next_action()
            c2.inspected("good", ())
        performed[step] = type(c2.next_action()).__name__
    c.seen(ONLY_WRONG_SIDE, ())
    performed["flip"] = type(c.next_action()).__name__
    c3 = core()
    c3.seen(EMPTY, ())
    performed["feed"] = type(c3.next_action()).__name__
    for step, action, _outcomes in STEP_TABLE:
        assert performed[step] in action.split(" | "), (step, performed[step], action)


# ------------------------------------------------------------------------------------------------ the cycle


def test_a_part_goes_look_pick_inspect_place_and_is_counted_once():
    c = core()
    pid = pick_one(c)
    assert pid == "L1-00001" and c.in_flight.held and c.step == "inspect"
    a = deliver(c)
    assert isinstance(a, Place) and a.slot == (0, 0) and a.pallet_id == 1
    assert c.memory.pallet.occupied == {(0, 0): pid}
    assert (c.counts.parts_done, c.counts.good, c.counts.reject) == (1, 1, 0)
    assert c.in_flight is None and isinstance(c.next_action(), Look)


def test_reject_goes_to_the_bin():
    c = core()
    pick_one(c)
    a = deliver(c, "reject")
    assert isinstance(a, Reject) and c.memory.reject_bin.count == 1 and c.counts.reject == 1


def test_lot_completes_at_its_target_and_not_before():
    c = core(target=2)
    for _ in range(2):
        assert not isinstance(c.next_action(), Complete)
        pick_one(c)
        deliver(c)
    assert isinstance(c.next_action(), Complete)


def test_part_numbers_continue_from_the_memory_and_are_not_consumed_by_a_missed_pick():
    c = core(memory=CellMemory(PalletMap(1, 2, 2), RejectBin(0, 2), part_seq=41))
    c.seen(PICKABLE, (TARGET,))
    assert c.next_action().part_id == "L1-00042"
    assert c.picked(False) is None
    c.seen(PICKABLE, (TARGET,))
    assert c.next_action().part_id == "L1-00042"  # the missed pick left no part record


# ----------------------------------------------------------------------------------- feeder and budgets


@pytest.mark.parametrize(
    ("counts", "step", "action"),
    [
        (ONLY_WRONG_SIDE, "flip", Action.FLIP),
        (EMPTY, "feed", Action.DISPENSE),
        (FeederCounts(correct=2, total=3), "feed", Action.FEED_FORWARD),
        (FeederCounts(total=41, incorrect=41), "feed", Action.PURGE),
    ],
)
def test_a_feeder_motion_is_performed_then_the_surface_looked_at_again(counts, step, action):
    c = core()
    assert c.seen(counts, ()) is None and c.step == step
    a = c.next_action()
    assert isinstance(a, Feed) and a.decision.action is action
    c.fed(a.decision)
    assert c.step == "identify" and c.counts.feeder_actions == {action.value: 1}
    assert isinstance(c.next_action(), Look)


def test_flip_budget_holds_the_unit():
    c = core(flips=2)
    for _ in range(2):
        c.seen(ONLY_WRONG_SIDE, ())
        c.fed(c.next_action().decision)
    out = c.seen(ONLY_WRONG_SIDE, ())
    assert isinstance(out, Hold) and out.code == "FLIP_BUDGET"
    assert c.flips_since_pick == 0  # Unhold starts a fresh budget


def test_pick_budget_holds_the_unit():
    c = core(picks=2)
    c.seen(PICKABLE, (TARGET,))
    c.next_action()
    assert c.picked(False) is None
    c.seen(PICKABLE, (TARGET,))
    c.next_action()
    out = c.picked(False)
    assert isinstance(out, Hold) and out.code == "PICK_BUDGET" and c.counts.picks_failed == 2


def test_empty_dispenses_suspend_starved_and_a_refill_resets_the_count():
    c = core(dispenses=2)
    for _ in range(2):
        c.seen(EMPTY, ())
        c.fed(c.next_action().decision)
    out = c.seen(EMPTY, ())
    assert isinstance(out, Suspend) and (out.reason, out.code) == ("starved", "HOPPER_EMPTY")
    assert c.starved_probe().action is Action.DISPENSE
    c.refilled()
    assert c.empty_dispenses == 0


def test_look_ahead_runs_feeder_motions_but_never_picks_or_spends_the_last_flip():
    c = core(flips=2)
    assert c.background_decision(PICKABLE) is None
    d = c.background_decision(ONLY_WRONG_SIDE)
    assert d is not None and d.action is Action.FLIP
    c.fed(d)
    assert c.background_decision(ONLY_WRONG_SIDE) is None  # the last flip is the main path's, with its budget


# -------------------------------------------------------------------------------------- pallet and bin full


def test_full_pallet_suspends_blocked_with_the_washer_held_until_exchanged():
    c = core(rows=1, cols=1)
    pick_one(c)
    deliver(c)
    pick_one(c)
    assert isinstance(c.next_action(), Inspect)
    c.inspected("good", ())
    out = c.next_action()
    assert isinstance(out, Suspend) and out.code == "PALLET_FULL" and c.in_flight.held
    c.pallet_exchanged(2)
    a = c.next_action()
    assert isinstance(a, Place) and (a.pallet_id, a.slot) == (2, (0, 0))


def test_full_bin_suspends_until_emptied():
    c = core(bin_capacity=1)
    pick_one(c)
    deliver(c, "reject")
    pick_one(c)
    c.next_action()
    c.inspected("reject", ("bent",))
    out = c.next_action()
    assert isinstance(out, Suspend) and out.code == "REJECT_BIN_FULL"
    c.bin_emptied()
    assert isinstance(c.next_action(), Reject)


def test_stop_with_a_full_pallet_rejects_the_good_washer_rather_than_keep_it():
    c = core(rows=1, cols=1)
    pick_one(c)
    deliver(c)
    pick_one(c)
    c.next_action()
    c.inspected("good", ())
    c.stopping = True
    a = c.next_action()
    assert isinstance(a, Reject) and "pallet_full_at_stop" in c.in_flight.defects


def test_a_washer_still_held_after_release_is_a_fault_and_stays_in_flight():
    c = core()
    pick_one(c)
    c.next_action()
    c.inspected("good", ())
    c.next_action()
    out = c.released(True)
    assert isinstance(out, Fault) and out.code == "PART_STUCK" and c.in_flight is not None


# -------------------------------------------------------------------- faults, restarts and reconciliation


def test_fault_during_pick_then_part_present_confirms_the_pick():
    c = core()
    c.seen(PICKABLE, (TARGET,))
    a = c.next_action()
    c.failed(a)
    (f,) = c.reconcile(part_present=True)
    assert f.kind == "pick_confirmed" and f.part_id == a.part_id
    assert c.in_flight.held and isinstance(c.next_action(), Inspect)


def test_fault_during_pick_then_gripper_empty_means_no_part():
    c = core()
    c.seen(PICKABLE, (TARGET,))
    a = c.next_action()
    c.failed(a)
    (f,) = c.reconcile(part_present=False)
    assert f.kind == "pick_missed" and c.in_flight is None and c.counts.lost == 0


def test_fault_during_place_with_the_washer_still_held_continues_as_that_part():
    c = core()
    pid = pick_one(c)
    c.next_action()
    c.inspected("good", ())
    a = c.next_action()
    c.failed(a)
    (f,) = c.reconcile(part_present=True)
    assert f.kind == "continues" and c.in_flight.part_id == pid and c.in_flight.intent is None
    again = c.next_action()
    assert isinstance(again, Place) and again.slot == a.slot


@pytest.mark.parametrize("there", [True, False])
def test_placement_intended_not_confirmed_and_gripper_empty_asks_the_operator(there):
    c = core()
    pid = pick_one(c)
    c.next_action()
    c.inspected("good", ())
    a = c.next_action()
    c.failed(a)
    (f,) = c.reconcile(part_present=False)
    assert f.kind == "ask" and f.question.slot == a.slot and c.memory.pallet.uncertain == {a.slot: pid}
    # that pallet receives nothing until answered
    pick_one(c)
    c.next_action()
    c.inspected("good", ())
    out = c.next_action()
    assert isinstance(out, Suspend) and out.code == "PLACE_UNCONFIRMED"
    c.answer(f.question, there)
    assert not c.memory.pallet.uncertain and not c.questions
    nxt = c.next_action()
    assert isinstance(nxt, Place)
    if there:
        assert c.memory.pallet.occupied == {a.slot: pid} and nxt.slot != a.slot and c.counts.good == 1
    else:
        assert nxt.slot == a.slot and c.counts.lost == 1


def test_reject_intended_not_confirmed_asks_about_the_bin():
    c = core()
    pick_one(c)
    c.next_action()
    c.inspected("reject", ("missing",))
    a = c.next_action()
    c.failed(a)
    (f,) = c.reconcile(part_present=False)
    assert f.question.where == "bin" and c.memory.reject_bin.uncertain == a.part_id
    c.answer(f.question, True)
    assert c.memory.reject_bin.count == 1 and c.counts.reject == 1


def test_held_washer_gone_without_an_intent_is_lost():
    c = core()
    pick_one(c)
    (f,) = c.reconcile(part_present=False)
    assert f.kind == "lost" and c.counts.lost == 1 and c.in_flight is None


def test_washer_with_no_record_found_in_the_gripper_is_traced_under_a_new_id():
    c = core()
    (f,) = c.reconcile(part_present=True)
    assert f.kind == "found" and f.part_id == "L1-00001" and c.in_flight.held
    assert isinstance(c.next_action(), Inspect)


def test_nothing_in_flight_and_nothing_held_finds_nothing():
    assert core().reconcile(part_present=False) == []


def test_restored_memory_resumes_with_the_washer_in_hand():
    held = InFlight("L1-00007", None, held=True, inspected=True, verdict="good")
    c = core(memory=CellMemory(PalletMap(3, 2, 2, occupied={(0, 0): "L0-00001"}), RejectBin(1, 2), held, 7))
    a = c.next_action()
    assert isinstance(a, Place) and (a.pallet_id, a.slot) == (3, (0, 1))


def test_questions_are_rebuilt_from_a_restored_memory():
    pallet = PalletMap(1, 2, 2, uncertain={(1, 1): "L1-00003"})
    c = core(memory=CellMemory(pallet, RejectBin(0, 2, uncertain="L1-00004")))
    assert {(q.where, q.part_id) for q in c.questions} == {("slot", "L1-00003"), ("bin", "L1-00004")}


def test_exchanging_a_pallet_with_unconfirmed_slots_is_refused():
    c = core(memory=CellMemory(PalletMap(1, 2, 2, uncertain={(0, 0): "L1-00001"}), RejectBin(0, 2)))
    with pytest.raises(ValueError, match="unconfirmed"):
        c.pallet_exchanged(2)


def test_a_washer_of_an_earlier_lot_is_finished_but_not_counted_in_this_lot():
    held = InFlight("L0-00009", None, held=True, inspected=True, verdict="good")
    c = core(memory=CellMemory(PalletMap(1, 2, 2), RejectBin(0, 2), held))
    c.next_action()
    c.released(False)
    assert c.memory.pallet.occupied == {(0, 0): "L0-00009"} and c.counts.parts_done == 0


# ------------------------------------------------------------------------------ random outcomes, no loss

OUTCOMES = st.lists(
    st.tuples(
        st.sampled_from(["pickable", "wrong", "empty", "fault", "restart", "stuck", "exchange", "empty_bin"]),
        st.booleans(),
    ),
    max_size=80,
)


@settings(max_examples=150, deadline=None)
@given(OUTCOMES)
def test_random_outcomes_and_faults_never_lose_or_duplicate_a_washer(script):
    """A crude physical world beside the core: the gripper, slots, bin. After any sequence of results, faults
    and reconciliations, the core's books equal that world's, washer by washer."""
    c = core(target=10_000, rows=2, cols=3, bin_capacity=3)
    world = {"gripper": None, "slots": {}, "bin": [], "lost": []}
    pending = None
    for what, flag in script:
        a = c.next_action()
        if isinstance(a, Suspend):
            if a.code == "PALLET_FULL" and what == "exchange":
                c.pallet_exchanged(c.memory.pallet.pallet_id + 1)
                world["slots"] = {}
            elif a.code == "REJECT_BIN_FULL" and what == "empty_bin":
                c.bin_emptied()
                world["bin"] = []
            for q in list(c.questions):
                truth = (
                    (world["slots"].get(q.slot) == q.part_id)
                    if q.where == "slot"
                    else q.part_id in world["bin"]
                )
                c.answer(q, truth)
            continue
        if isinstance(a, Hold | Complete | Fault):
            continue
        if what == "fault" or what == "restart":
            # the motion may or may not have happened when the fault struck
            if flag and isinstance(a, Pick):
                world["gripper"] = a.part_id
            elif flag and isinstance(a, Place):
                world["slots"][a.slot] = world["gripper"]
                world["gripper"] = None
            elif flag and isinstance(a, Reject):
                world["bin"].append(world["gripper"])
                world["gripper"] = None
            c.failed(a)
            for f in c.reconcile(part_present=world["gripper"] is not None):
                assert f.kind != "found", "a washer with a record was taken for an unknown one"
            continue
        if isinstance(a, Look):
            counts = {"pickable": PICKABLE, "wrong": ONLY_WRONG_SIDE}.get(what, EMPTY)
            out = c.seen(counts, (TARGET,))
            assert out is None or isinstance(out, Suspend | Hold)
        elif isinstance(a, Feed):
            c.fed(a.decision)
        elif isinstance(a, Pick):
            world["gripper"] = a.part_id if flag else None
            c.picked(flag)
        elif isinstance(a, Inspect):
            c.inspected("good" if flag else "reject", ())
        elif isinstance(a, Place | Reject):
            if what == "stuck":
                assert isinstance(c.released(True), Fault)
                continue
            if isinstance(a, Place):
                assert a.slot not in world["slots"], "placed onto an occupied slot"
                world["slots"][a.slot] = world["gripper"]
            else:
                world["bin"].append(world["gripper"])
            world["gripper"] = None
            c.released(False)
        pending = a
    del pending
    held = c.in_flight.part_id if c.in_flight is not None and c.in_flight.held else None
    assert held == world["gripper"]
    assert {s: p for s, p in c.memory.pallet.occupied.items()} == {
        s: p for s, p in world["slots"].items() if s not in c.memory.pallet.uncertain
    }
    assert c.memory.reject_bin.count + (1 if c.memory.reject_bin.uncertain else 0) == len(world["bin"])
