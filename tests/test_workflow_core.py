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

from cell.core.strategy import DEFAULT_TABLE, Action, FeederCounts, FeederStrategy, StrategyRow
from cell.core.workflow import (
    STEP_TABLE,
    STEPS,
    CellMemory,
    Complete,
    Fault,
    Feed,
    Finding,
    Hold,
    InFlight,
    Inspect,
    Intent,
    Look,
    PalletMap,
    Pick,
    Place,
    Question,
    Reject,
    RejectBin,
    Suspend,
    Workflow,
    WorkflowSettings,
)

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
    assert isinstance(a, Reject) and c.in_flight.defects == ("pallet_full_at_stop",)
    assert c.in_flight.verdict == "reject"  # traced as what it became
    c.released(False)
    assert (c.counts.good, c.counts.reject) == (1, 1)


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


# ------------------------------------------------------------- exact outcomes (what the runner reads back)


def restart(c: Workflow) -> None:
    """What the controller's Starting does to the core: the last decision and target are stale."""
    c.decision = c.target = None


def test_pick_record_counts_attempts_flips_and_all_feeder_motions_since_the_last_pick():
    c = core(flips=5, picks=3)
    c.seen(PICKABLE, (TARGET,))
    c.next_action()
    assert c.picked(True) == (1, 0, 0)  # a fresh core: first try, no motion
    deliver(c)
    for counts in (ONLY_WRONG_SIDE, ONLY_WRONG_SIDE, FeederCounts(correct=2, total=3)):
        c.seen(counts, ())
        c.fed(c.next_action().decision)
    assert c.counts.feeder_actions == {"flip": 2, "feed-forward": 1}
    c.seen(PICKABLE, (TARGET,))
    c.next_action()
    assert c.picked(False) is None
    c.seen(PICKABLE, (TARGET,))
    c.next_action()
    assert c.picked(True) == (2, 2, 3)  # second attempt, 2 flips among 3 motions
    deliver(c)
    c.seen(PICKABLE, (TARGET,))
    c.next_action()
    assert c.picked(True) == (1, 0, 0)  # the counters start again after a held washer


def test_feeder_counts_carry_the_cores_counters_to_the_table():
    c = core(flips=5, dispenses=5)
    c.seen(ONLY_WRONG_SIDE, ())
    c.fed(c.next_action().decision)
    c.seen(EMPTY, ())
    c.fed(c.next_action().decision)
    c.seen(EMPTY, ())  # an empty image after a dispense
    assert c.feeder_counts(PICKABLE) == FeederCounts(
        pickable_correct=1, correct=1, total=3, flips_since_pick=1, empty_dispenses=1
    )


def test_the_decision_for_the_log_is_the_tables_answer():
    c = core()
    assert c.last_decision is None  # nothing to log before the first image (the controller skips None)
    c.seen(ONLY_WRONG_SIDE, ())
    assert c.last_decision == c.strategy.decide(c.feeder_counts(ONLY_WRONG_SIDE))
    assert c.last_decision.action is Action.FLIP


def test_parts_are_placed_and_rejected_with_their_own_id_and_intent_and_counted_each():
    c = core(target=4, rows=1, cols=2, bin_capacity=3)
    books_at = []
    for verdict in ("good", "good", "reject", "reject"):
        pid = pick_one(c)
        a = c.next_action()
        assert a == Inspect(pid) and c.step == "inspect"
        c.inspected(verdict, () if verdict == "good" else ("short",))
        a = c.next_action()
        assert c.step == "palletize"
        part = c.in_flight
        if verdict == "good":
            slot = (0, len(c.memory.pallet.occupied))
            assert a == Place(pid, 1, slot, Intent("place", pid, 1, slot))
        else:
            assert a == Reject(pid, Intent("reject", pid))
        assert c.released(False) is None and c.step == "identify"
        books_at.append(part.destination)
    assert books_at == ["pallet 1 slot 0,0", "pallet 1 slot 0,1", "reject bin", "reject bin"]
    assert c.memory.reject_bin.count == 2
    assert (c.counts.parts_done, c.counts.good, c.counts.reject) == (4, 2, 2)


def test_part_numbers_of_a_lot_id_with_dashes_continue():
    s = WorkflowSettings("2026-12-A", 3, 2, 2, 2, 4, 3, 2)
    c = Workflow(s, strategy(), CellMemory(PalletMap(1, 2, 2), RejectBin(0, 2)))
    for n in (1, 2):
        c.seen(PICKABLE, (TARGET,))
        a = c.next_action()
        assert a.part_id == f"2026-12-A-{n:05d}"
        c.picked(True)
        assert c.memory.part_seq == n
        deliver(c)


@pytest.mark.parametrize("inspected", [False, True])
@pytest.mark.parametrize(
    ("counts", "look_failed"),
    [(EMPTY, False), (ONLY_WRONG_SIDE, False), (PICKABLE, False), (PICKABLE, True)],
    ids=["feed", "flip", "pick", "identify"],
)
def test_the_washer_in_hand_comes_before_any_feeder_step(counts, look_failed, inspected):
    """A look-ahead image analysed (or a Look failed) while a washer is held moves the step to feed, flip,
    pick or identify: the next action is still that washer's inspection or palletizing."""
    c = core()
    pid = pick_one(c)
    if inspected:
        c.next_action()
        c.inspected("good", ())
    c.seen(counts, (TARGET,))
    if look_failed:
        c.failed(Look())
        assert c.step == "identify"
    a = c.next_action()
    if inspected:
        assert isinstance(a, Place) and a.part_id == pid and c.step == "palletize"
    else:
        assert a == Inspect(pid) and c.step == "inspect"


@pytest.mark.parametrize("counts", [EMPTY, ONLY_WRONG_SIDE])
def test_a_feeder_step_without_its_decision_after_a_restart_looks_first(counts):
    c = core()
    c.seen(counts, ())
    assert c.step in ("feed", "flip")
    restart(c)
    assert isinstance(c.next_action(), Look) and c.step == "identify"


def test_a_pick_step_without_its_target_after_a_restart_looks_first():
    c = core()
    c.seen(PICKABLE, (TARGET,))
    restart(c)
    assert isinstance(c.next_action(), Look) and c.step == "identify" and c.in_flight is None


def test_a_washer_seen_resets_the_empty_dispense_count_and_a_second_look_does_not():
    c = core(dispenses=2)
    c.seen(EMPTY, ())
    c.fed(c.next_action().decision)  # dispense
    c.seen(EMPTY, ())
    assert c.empty_dispenses == 1
    c.failed(Look())
    assert c.seen(EMPTY, ()) is None and c.empty_dispenses == 1  # the same surface again: no dispense between
    c.seen(FeederCounts(incorrect=1, total=1), ())  # one washer: the hopper is not empty
    assert c.empty_dispenses == 0
    c.fed(c.next_action().decision)  # flip
    c.seen(EMPTY, ())
    c.fed(c.next_action().decision)  # dispense
    assert c.seen(EMPTY, ()) is None and c.empty_dispenses == 1
    c.fed(c.next_action().decision)
    out = c.seen(EMPTY, ())
    assert out == Suspend("starved", "HOPPER_EMPTY", "no washers after 2 dispenses: refill the hopper")


def test_the_starved_probe_asks_the_table_with_the_dispense_count():
    c = core(dispenses=2)
    for _ in range(2):
        c.seen(EMPTY, ())
        c.fed(c.next_action().decision)
    c.seen(EMPTY, ())
    probe = c.starved_probe()
    assert probe == c.strategy.decide(FeederCounts(total=0, empty_dispenses=2))
    assert probe.rule_index == 1  # the "after an empty dispense" row, not the plain empty-surface one


def test_look_ahead_leaves_an_empty_dispense_to_the_main_path_but_answers_other_empty_images():
    c = core(flips=5)
    c.seen(EMPTY, ())
    c.fed(c.next_action().decision)  # the main path's dispense
    assert c.background_decision(EMPTY) is None
    c2 = core(flips=5)
    c2.seen(ONLY_WRONG_SIDE, ())
    c2.fed(c2.next_action().decision)  # a flip emptied nothing: an empty image is the table's question
    d = c2.background_decision(EMPTY)
    assert d is not None and d.action is Action.DISPENSE


def test_budget_holds_name_the_count_and_start_both_budgets_afresh():
    c = core(flips=2, picks=2)
    c.seen(PICKABLE, (TARGET,))
    c.next_action()
    c.picked(False)  # one failed pick
    for _ in range(2):
        c.seen(ONLY_WRONG_SIDE, ())
        c.fed(c.next_action().decision)
    assert c.seen(ONLY_WRONG_SIDE, ()) == Hold("FLIP_BUDGET", "2 flips without a pickable washer")
    c.seen(PICKABLE, (TARGET,))
    c.next_action()
    assert c.picked(False) is None  # the failed pick before the hold is not counted again
    c.seen(PICKABLE, (TARGET,))
    c.next_action()
    out = c.picked(False)
    assert out == Hold("PICK_BUDGET", "2 picks in a row found no part in the gripper (io part_present off)")
    c.seen(ONLY_WRONG_SIDE, ())
    c.fed(c.next_action().decision)
    assert c.seen(ONLY_WRONG_SIDE, ()) is None  # one flip after the hold: within the budget of 2
    c.seen(PICKABLE, (TARGET,))
    c.next_action()
    assert c.picked(False) is None


def test_results_reported_for_the_wrong_washer_state_are_refused():
    c = core()
    with pytest.raises(AssertionError):
        c.released(False)  # nothing to release
    c.seen(PICKABLE, (TARGET,))
    c.next_action()
    with pytest.raises(AssertionError):
        c.inspected("good", ())  # only intended, not held
    c.picked(True)
    c.next_action()
    c.inspected("good", ())
    c.next_action()  # a place intent
    with pytest.raises(AssertionError):
        c.picked(True)


def test_blocked_suspends_name_the_pallet_slot_or_bin_and_the_operator_command():
    c = core(rows=1, cols=1, bin_capacity=1)
    pid = pick_one(c)
    c.next_action()
    c.inspected("good", ())
    c.failed(c.next_action())
    c.reconcile(part_present=False)  # the slot is now unconfirmed
    pick_one(c)
    c.next_action()
    c.inspected("good", ())
    assert c.next_action() == Suspend(
        "blocked",
        "PLACE_UNCONFIRMED",
        f"pallet 1 slot 0,0 (part {pid}) unconfirmed: is it occupied?",
    )
    c.answer(c.questions[0], True)
    assert c.next_action() == Suspend("blocked", "PALLET_FULL", "pallet 1 is full")


def test_reject_bin_suspends_name_the_unconfirmed_part_or_the_full_bin():
    c = core(bin_capacity=1)
    pid = pick_one(c)
    c.next_action()
    c.inspected("reject", ("bent",))
    c.failed(c.next_action())
    c.reconcile(part_present=False)
    pick_one(c)
    c.next_action()
    c.inspected("reject", ("bent",))
    assert c.next_action() == Suspend("blocked", "REJECT_UNCONFIRMED", f"reject bin: part {pid} unconfirmed")
    with pytest.raises(
        ValueError, match="^the reject bin has an unconfirmed drop: answer it before emptying$"
    ):
        c.bin_emptied()
    c.answer(c.questions[0], True)
    assert c.next_action() == Suspend("blocked", "REJECT_BIN_FULL", "reject bin is full")
    c.bin_emptied()
    assert c.memory.reject_bin.count == 0 and isinstance(c.next_action(), Reject)


def test_stuck_washer_fault_names_the_io_device_and_the_part():
    c = core()
    pid = pick_one(c)
    c.next_action()
    c.inspected("good", ())
    c.next_action()
    assert c.released(True) == Fault("io", "PART_STUCK", f"part {pid} still in the gripper after release")


def test_held_check_faults_only_when_a_held_washer_is_gone_and_drops_its_intent():
    c = core()
    assert c.held_check(False) is None  # nothing in flight
    c.seen(PICKABLE, (TARGET,))
    c.next_action()
    assert c.held_check(False) is None  # only intended: the pick result decides
    pid = c.in_flight.part_id
    c.picked(True)
    assert c.held_check(True) is None
    c.next_action()
    c.inspected("good", ())
    c.next_action()  # the place intent
    assert c.held_check(True) is None and c.in_flight.intent is not None
    out = c.held_check(False)
    assert out == Fault(
        "io",
        "PART_MISSING",
        f"part {pid} is not in the gripper before palletize (io part_present off: dropped, or the sensor fails)",
    )
    assert c.in_flight.intent is None and c.memory.pallet.occupied == {}
    (f,) = c.reconcile(part_present=False)
    assert f.kind == "lost" and c.counts.lost == 1 and not c.memory.pallet.uncertain


def test_reconcile_findings_name_the_part():
    c = core()
    c.seen(PICKABLE, (TARGET,))
    a = c.next_action()
    c.failed(a)
    assert c.reconcile(part_present=False) == [
        Finding("pick_missed", a.part_id, f"pick of {a.part_id} did not take a washer")
    ]
    c.seen(PICKABLE, (TARGET,))
    a = c.next_action()
    c.failed(a)
    assert c.reconcile(part_present=True) == [
        Finding("pick_confirmed", a.part_id, f"part {a.part_id} is in the gripper")
    ]
    # a fault during the inspection: the washer is still held and not inspected yet
    assert c.reconcile(part_present=True) == [
        Finding("continues", a.part_id, f"part {a.part_id} is still in the gripper")
    ]
    assert c.next_action() == Inspect(a.part_id) and c.step == "inspect"
    c.inspected("good", ())
    assert c.reconcile(part_present=True)[0].kind == "continues"
    assert isinstance(c.next_action(), Place) and c.step == "palletize"
    c.released(False)
    first, second = pick_one(c), None
    assert c.reconcile(part_present=False) == [
        Finding("lost", first, f"part {first} is no longer in the gripper")
    ]
    assert isinstance(c.next_action(), Look) and c.step == "identify"
    second = pick_one(c)
    c.reconcile(part_present=False)
    assert c.counts.lost == 2 and second != first


def test_a_washer_with_no_record_is_announced_under_its_new_id():
    c = core()
    (f,) = c.reconcile(part_present=True)
    assert f == Finding("found", "L1-00001", "a washer was in the gripper with no record: traced as L1-00001")
    assert c.memory.part_seq == 1 and c.step == "inspect"


def test_ask_finding_carries_the_question_and_the_answers_are_counted():
    c = core(target=10, rows=2, cols=2, bin_capacity=3)
    asked = []
    for verdict in ("good", "reject", "good", "reject"):
        pid = pick_one(c)
        c.next_action()
        c.inspected(verdict, ())
        a = c.next_action()
        c.failed(a)
        (f,) = c.reconcile(part_present=False)
        q = Question(pid, "slot", 1, a.slot) if verdict == "good" else Question(pid, "bin")
        assert f == Finding("ask", pid, q.text, q) and c.questions == [q]
        assert c.next_action() == Look() and c.step == "identify"
        there = len(asked) < 2
        expected = (
            Finding("delivered", pid, f"operator: part {pid} is there")
            if there
            else Finding("lost", pid, f"operator: part {pid} is not there")
        )
        assert c.answer(q, there) == expected and c.questions == []
        asked.append(q)
    assert "pallet 1 slot" in asked[0].text
    assert c.memory.pallet.occupied == {asked[0].slot: asked[0].part_id}
    assert c.memory.reject_bin.count == 1
    assert (c.counts.good, c.counts.reject, c.counts.lost) == (1, 1, 2)
    # a second drop confirmed into a bin that already holds one
    pid = pick_one(c)
    c.next_action()
    c.inspected("reject", ())
    c.failed(c.next_action())
    c.reconcile(part_present=False)
    c.answer(c.questions[0], True)
    assert c.memory.reject_bin.count == 2 and c.counts.reject == 2


def test_restored_memory_rebuilds_each_question_with_its_pallet_and_slot():
    pallet = PalletMap(4, 2, 2, uncertain={(1, 0): "L1-00003"})
    c = core(memory=CellMemory(pallet, RejectBin(0, 2)))
    assert c.questions == [Question("L1-00003", "slot", 4, (1, 0))]


@pytest.mark.parametrize(("inspected", "step"), [(False, "inspect"), (True, "palletize")])
def test_restored_memory_with_a_held_washer_resumes_at_its_step(inspected, step):
    held = InFlight("L1-00007", None, held=True, inspected=inspected, verdict="good" if inspected else None)
    c = core(memory=CellMemory(PalletMap(1, 2, 2), RejectBin(0, 2), held, 7))
    assert c.step == step
    a = c.next_action()
    assert c.step == step
    assert (a == Inspect("L1-00007")) if not inspected else isinstance(a, Place)


def test_the_surface_after_a_pick_is_the_image_less_the_picked_washer():
    """The look-ahead decides its first feeder motion from the pick's image less the washer picked: one pickable
    washer left means no motion; the last one picked means the table's motion for what remains."""
    c = core()
    two = FeederCounts(pickable_correct=2, correct=2, incorrect=1, total=3)
    assert c.counts_after_pick(two) == FeederCounts(pickable_correct=1, correct=1, incorrect=1, total=2)
    assert c.background_decision(c.counts_after_pick(two)) is None  # one left to pick: keep it
    last = FeederCounts(pickable_correct=1, correct=1, incorrect=2, total=3)
    after = c.counts_after_pick(last)
    assert after == FeederCounts(incorrect=2, total=2)
    assert c.background_decision(after) == c.strategy.decide(c.feeder_counts(after))
    assert c.counts_after_pick(FeederCounts(incorrect=1, total=1)) == FeederCounts(incorrect=1, total=1)


def test_a_few_washers_that_flips_do_not_free_get_a_dispense_then_the_flip_budget_holds():
    """Two washers that stay touching: four flips, then the table tops the surface up (row 3) instead of
    flipping on to the budget; a dispense that brought nothing (an empty hopper) leaves the budget to end it."""
    pair = FeederCounts(total=2, clusters=1, piled=2)
    c = core(flips=10)
    actions = []
    for _ in range(13):
        out = c.seen(pair, ())
        if out is not None:
            actions.append(out)
            break
        decision = c.next_action().decision
        actions.append(decision.action)
        c.fed(decision)
    flip, dispense = Action.FLIP, Action.DISPENSE
    assert actions[:10] == [flip] * 4 + [dispense] + [flip] * 4 + [dispense]
    assert actions[10:] == [flip, flip, Hold("FLIP_BUDGET", "10 flips without a pickable washer")]
    # a pick starts the count afresh: the next stuck pair is flipped four times again before a dispense
    c.seen(PICKABLE, (TARGET,))
    c.next_action()
    c.picked(True)
    assert c.flips_since_dispense == 0 and c.flips_since_pick == 0
