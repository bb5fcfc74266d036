"""Fault plans as data: the schema's one-line errors, the trigger engine, and the matrix's decisions (no
simulator runs here; tests/test_fault_matrix.py runs rows)."""

from __future__ import annotations

from pathlib import Path

import pytest

from cell.cli import main
from cell.core.workflow import STEPS as CELL_STEPS
from cell.faults.matrix import (
    DEFINED_REST_STATES,
    PLACES,
    Outcome,
    Row,
    alarm_matches,
    judge,
    places_text,
    rows,
    same_slots,
    sample,
)
from sim_adapters.fault_plan import (
    KINDS,
    STEPS,
    FaultPlanError,
    TriggerEngine,
    kinds_table,
    load_plan,
    plan_from_dict,
)


def test_plan_steps_are_the_cells_steps():
    assert STEPS == CELL_STEPS


def test_a_plan_loads_into_frozen_dataclasses(tmp_path):
    f = tmp_path / "p.yaml"
    f.write_text(
        "name: two\nfaults:\n"
        "  - {device: feeder, kind: servo_error, trigger: {at_step: flip, part: 3}, times: 2, params: {motor: 1}}\n"
        "  - {device: io, kind: door_open, trigger: {after_s: 1.5}, params: {duration_s: 0.5}}\n"
    )
    plan = load_plan(f)
    assert plan.name == "two" and len(plan.faults) == 2
    a, b = plan.faults
    assert (a.device, a.kind, a.trigger.at_step, a.trigger.part, a.times, a.param("motor")) == (
        "feeder",
        "servo_error",
        "flip",
        3,
        2,
        1,
    )
    assert b.trigger.form == "after_s" and b.duration_s == 0.5 and b.row.lasting
    with pytest.raises(AttributeError):
        a.kind = "timeout"  # frozen
    assert plan_from_dict(plan.to_dict(), "round-trip") == plan


BAD = [
    ("faults: 3", "p.yaml: faults: required: a list"),
    (
        "faults: [{device: arm, kind: timeout, trigger: {after_s: 1}}]",
        "faults[0].device: 'arm': must be one of",
    ),
    (
        "faults: [{device: robot, kind: servo_error, trigger: {after_s: 1}}]",
        "faults[0].kind: 'servo_error': robot kinds are",
    ),
    ("faults: [{device: robot, kind: timeout}]", "faults[0].trigger: required field is missing"),
    ("faults: [{device: robot, kind: timeout, trigger: {after_s: 1, at_step: pick}}]", "exactly one of"),
    ("faults: [{device: robot, kind: timeout, trigger: {at_step: pik}}]", "faults[0].trigger.at_step: 'pik'"),
    (
        "faults: [{device: robot, kind: timeout, trigger: {probability: 1.5}}]",
        "trigger.probability: 1.5: must be within 0..1",
    ),
    (
        "faults: [{device: robot, kind: timeout, trigger: {after_s: .nan}}]",
        "trigger.after_s: nan: must be within",
    ),
    (
        "faults: [{device: robot, kind: timeout, trigger: {on_command: flip}}]",
        "trigger.on_command: 'flip': robot commands are",
    ),
    (
        "faults: [{device: robot, kind: timeout, trigger: {after_s: 1}, times: 0}]",
        "faults[0].times: 0: must be within",
    ),
    (
        "faults: [{device: robot, kind: timeout, trigger: {after_s: 1}, params: {volts: 3}}]",
        "params.volts: unknown key",
    ),
    (
        "faults: [{device: feeder, kind: servo_error, trigger: {after_s: 1}, params: {motor: 3}}]",
        "params.motor: 3: must be 1 or 2",
    ),
    ("faults: []\nextra: 1", "p.yaml: extra: unknown key"),
    ("faults: [\n", "p.yaml:2:1: YAML syntax error"),
    ("faults: []\nname: a\nname: b\n", "p.yaml:3:1: YAML syntax error: duplicate key 'name'"),
]


@pytest.mark.parametrize("text,expected", BAD, ids=[b[1][:40] for b in BAD])
def test_bad_plans_name_the_file_and_the_field(tmp_path, text, expected):
    f = tmp_path / "p.yaml"
    f.write_text(text)
    with pytest.raises(FaultPlanError) as exc:
        load_plan(f)
    assert expected in str(exc.value) and str(exc.value).startswith(str(f))
    assert "\n" not in str(exc.value)


def test_binary_and_missing_plans_are_one_line_errors(tmp_path):
    f = tmp_path / "b.yaml"
    f.write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(FaultPlanError, match="not UTF-8"):
        load_plan(f)
    with pytest.raises(FaultPlanError, match="file not found"):
        load_plan(tmp_path / "none.yaml")


def test_cell_run_with_a_bad_plan_exits_2_with_one_line_and_writes_nothing(tmp_path, capsys):
    f = tmp_path / "p.yaml"
    f.write_text("faults: [{device: robot, kind: nope, trigger: {after_s: 1}}]")
    db = tmp_path / "cell.db"
    assert main(["run", "--sim", "--parts", "1", "--faults", str(f), "--db", str(db)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "faults[0].kind: 'nope'" in err[0]
    assert not db.exists()


def test_faults_kinds_prints_every_row(capsys):
    assert main(["faults", "kinds"]) == 0
    out = capsys.readouterr().out
    assert out == kinds_table() + "\n"
    for k in KINDS:
        assert any(line.split()[:2] == [k.device, k.kind] for line in out.splitlines())


# --------------------------------------------------------------------------------------------- the engine


def _engine(**fault):
    return TriggerEngine(plan_from_dict({"faults": [fault]}, "t"))


def test_a_step_trigger_fires_on_the_next_hit_command_after_the_step_of_that_part():
    e = _engine(device="feeder", kind="servo_error", trigger={"at_step": "flip", "part": 2})
    e.step_entered("flip", 1)
    assert e.command("feeder", "flip", 0.0) == ()  # part 1: not yet
    e.step_entered("identify", 2)
    assert e.command("feeder", "flip", 0.0) == ()  # not armed: another step
    e.step_entered("flip", 2)
    assert e.command("feeder", "init", 0.0) == ()  # a command the kind cannot hit
    assert e.command("robot", "move", 0.0) == ()  # another device
    (f,) = e.command("feeder", "flip", 1.0)
    assert f.kind == "servo_error" and e.fired[0].step == "flip" and e.fired[0].part == 2
    e.step_entered("flip", 2)
    assert e.command("feeder", "flip", 2.0) == () and e.pending == 0  # times: 1


def test_times_two_fires_again_when_the_step_is_retried():
    e = _engine(device="robot", kind="timeout", trigger={"at_step": "pick"}, times=2)
    e.step_entered("pick", 1)
    assert len(e.command("robot", "move", 0)) == 1
    assert e.command("robot", "move", 0) == ()  # same entry: fired once
    e.step_entered("pick", 1)  # the retry
    assert len(e.command("robot", "move", 0)) == 1 and e.pending == 0


def test_on_command_counts_only_that_command():
    e = _engine(device="feeder", kind="timeout", trigger={"on_command": "dispense", "nth": 3})
    hits = [bool(e.command("feeder", c, 0)) for c in ("dispense", "flip", "dispense", "flip", "dispense")]
    assert hits == [False, False, False, False, True]


def test_after_s_waits_for_the_time():
    e = _engine(device="io", kind="door_open", trigger={"after_s": 2.0})
    assert e.command("io", "read_inputs", 1.99) == ()
    assert len(e.command("io", "read_inputs", 2.0)) == 1


def test_probability_is_reproducible_under_its_seed():
    def firing(seed):
        e = _engine(device="robot", kind="timeout", trigger={"probability": 0.3, "seed": seed}, times=1000)
        return [bool(e.command("robot", "move", 0)) for _ in range(200)]

    a, b, c = firing(4), firing(4), firing(5)
    assert a == b and a != c and 30 < sum(a) < 90


# ------------------------------------------------------------------------------------- matrix decisions


def test_matrix_rows_cover_every_kind_and_explain_what_is_left_out():
    todo, na = rows()
    kinds = {(k.device, k.kind) for k in KINDS}
    assert {(r.device, r.kind) for r in todo} == kinds
    assert {r.attempt for r in todo} == {"first", "retry"}
    assert len(todo) == 2 * sum(len(k.steps) for k in KINDS)
    assert len(todo) // 2 + len(na) == len(KINDS) * len(STEPS)
    feeder_pick = next(n for n in na if (n.device, n.kind, n.step) == ("feeder", "servo_error", "pick"))
    assert "feeder" in feeder_pick.reason and "pick" in feeder_pick.reason
    assert all(r.key.startswith("robot/") for r in rows(["robot/*"])[0])
    picked = sample(todo, 12)
    assert len(picked) == 12 and len({(r.device, r.kind) for r in picked}) == 12


def _outcome(**kw):
    base = dict(
        fault_state="Aborted",
        end_state="Complete",
        alarms=(("DEVICE_FAULT", "feeder: m23 motor 2 servo error"),),
        twin={"pallet": 2, "feeder": 38},
        db={"pallet": 2, "feeder": 38},
        pallet_equal=True,
        fired=1,
    )
    return Outcome(**{**base, **kw})


def test_judge_passes_a_good_row_and_names_each_failure():
    row = Row("feeder", "servo_error", "flip", "first")
    assert judge(row, _outcome()).passed
    cases = {
        "never fired": _outcome(fired=0),
        "not Complete": _outcome(end_state="Aborted"),
        "no DEVICE_FAULT alarm": _outcome(alarms=(("DEVICE_FAULT", "feeder: servo error"),)),  # no m23
        "pallet: twin 2, DB 1": _outcome(db={"pallet": 1, "feeder": 38}),
        "pallet slots differ": _outcome(pallet_equal=False),
        "unit was in Execute": _outcome(fault_state="Execute"),
    }
    for why, o in cases.items():
        v = judge(row, o)
        assert not v.passed and any(why in r for r in v.reasons), (why, v.reasons)
    assert "Execute" not in DEFINED_REST_STATES


# the judge on outcomes built by hand: equal counts on other slots fail the row, every place is compared (an
# absent count is 0), the alarm must be the row's code naming the device and its code, each failure is named
SERVO = Row("feeder", "servo_error", "flip", "first")


def test_equal_counts_on_different_slots_fail_the_row():
    twin = {(1, 0, 0): 1, (1, 0, 1): 2}
    assert same_slots(twin, {(1, 0, 0): "L-1", (1, 0, 1): "L-2"})
    assert same_slots({}, {})
    moved = {(1, 0, 0): "L-1", (1, 1, 0): "L-2"}  # two washers either way, one on another slot
    assert not same_slots(twin, moved)
    assert not same_slots(twin, {(2, 0, 0): "L-1", (2, 0, 1): "L-2"}), "the same slots of another pallet"
    assert not same_slots(twin, {(1, 0, 0): "L-1"}) and not same_slots({(1, 0, 0): 1}, moved)
    o = _outcome(pallet_equal=same_slots(twin, moved))
    assert o.twin["pallet"] == o.db["pallet"]
    v = judge(SERVO, o)
    assert not v.passed and v.reasons == ("pallet slots differ between twin and DB",)


def test_a_good_row_passes_with_no_reason():
    v = judge(SERVO, _outcome())
    assert v.passed and v.reasons == ()


@pytest.mark.parametrize("place", PLACES)
def test_every_place_is_compared_and_a_missing_count_is_zero(place):
    twin = {p: 0 for p in PLACES} | {"pallet": 2, "feeder": 38}
    v = judge(SERVO, _outcome(twin=twin, db={**twin, place: twin[place] + 1}))
    assert not v.passed and v.reasons == (f"{place}: twin {twin[place]}, DB {twin[place] + 1}",)
    one_side = {k: n for k, n in twin.items() if k != place}
    v = judge(SERVO, _outcome(twin={**twin, place: 1}, db=one_side))
    assert not v.passed and v.reasons == (f"{place}: twin 1, DB 0",)
    v = judge(SERVO, _outcome(twin=one_side, db={**twin, place: 1}))
    assert not v.passed and v.reasons == (f"{place}: twin 0, DB 1",)
    # a place one side leaves out and the other counts as 0 agrees
    assert judge(SERVO, _outcome(twin={**twin, place: 0}, db=one_side)).passed


@pytest.mark.parametrize("state", ["Aborted", "Held", "Suspended", "Stopped", "Idle", "Complete"])
def test_each_defined_rest_state_is_accepted_after_the_fault(state):
    assert judge(SERVO, _outcome(fault_state=state)).passed


def test_each_failure_is_named():
    v = judge(SERVO, _outcome(error="boom", fired=0, fault_state="Execute", end_state="Held", alarms=()))
    assert not v.passed
    assert v.reasons[:4] == (
        "error: boom",
        "the fault never fired",
        "after the fault the unit was in Execute",
        "recovery ended in Held, not Complete",
    )
    assert v.reasons[4] == "no DEVICE_FAULT alarm naming feeder m23 (got none)"
    got = judge(SERVO, _outcome(alarms=(("DEVICE_TIMEOUT", "feeder: m23"), ("ESTOP", "io"))))
    assert got.reasons == ("no DEVICE_FAULT alarm naming feeder m23 (got DEVICE_TIMEOUT, ESTOP)",)
    no_code = Row("robot", "timeout", "pick", "first")
    assert judge(no_code, _outcome(alarms=())).reasons == ("no DEVICE_TIMEOUT alarm naming robot (got none)",)
    assert judge(SERVO, _outcome(fired=2)).passed, "a retry row fires twice"
    # the alarm a row needs is the one of its step: a sensor that stays off at the pick spends the pick budget
    budget = Row("io", "part_stuck_off", "pick", "first")
    assert judge(budget, _outcome(alarms=())).reasons == ("no PICK_BUDGET alarm naming io (got none)",)


def test_the_alarm_must_be_the_row_s_code_naming_the_device_and_its_code():
    assert alarm_matches(SERVO, "DEVICE_FAULT", "Feeder: M23 motor 2 servo error")  # case does not matter
    assert not alarm_matches(SERVO, "DEVICE_TIMEOUT", "feeder: m23 motor 2 servo error")
    assert not alarm_matches(SERVO, "DEVICE_FAULT", "robot: m23")  # another device
    assert not alarm_matches(SERVO, "DEVICE_FAULT", "feeder: m2 servo error")
    cam = Row("inspection_camera", "no_frames", "inspect", "first")
    for name in ("inspection_camera", "camera.inspection", "Inspection camera"):
        assert alarm_matches(cam, "DEVICE_TIMEOUT", f"{name}: no frame in 2 s")
    assert not alarm_matches(cam, "DEVICE_TIMEOUT", "feeder camera: no frame in 2 s")
    # a dropped washer is named by the part, not the robot
    dropped = Row("robot", "dropped_washer", "palletize", "first")
    assert alarm_matches(dropped, "PART_LOST", "part L-2 is no longer in the gripper")
    assert not alarm_matches(dropped, "DEVICE_FAULT", "robot: part lost")
    # a step whose alarm differs from the kind's
    budget = Row("io", "part_stuck_off", "pick", "first")
    assert alarm_matches(budget, "PICK_BUDGET", "io: vacuum never made on the pick")
    assert not alarm_matches(budget, "DEVICE_PART_MISSING", "io: vacuum never made on the pick")
    assert alarm_matches(
        Row("io", "part_stuck_off", "palletize", "first"), "DEVICE_PART_MISSING", "io: no part"
    )


def test_places_print_in_order_with_missing_ones_as_zero():
    assert places_text({"feeder": 3, "pallet": 2}) == "pallet=2 reject_bin=0 gripper=0 feeder=3 floor=0"


def test_the_shipped_example_plan_loads_and_names_every_device_kind_it_uses():
    example = Path(__file__).resolve().parents[1] / "cells" / "faults" / "example.yaml"
    plan = load_plan(example)
    assert plan.name == "example"
    assert {(f.device, f.kind) for f in plan.faults} == {
        ("feeder", "servo_error"),
        ("robot", "timeout"),
        ("feeder_camera", "lost_packets"),
        ("io", "door_open"),
    }
    assert [f.trigger.form for f in plan.faults] == ["at_step", "at_step", "at_step", "after_s"]
