"""Full-cycle tests of the cell on the in-process simulated cell (digital twin).

The vision pipeline, not the twin, decides what to pick; the twin only knows where every washer really
is. After every run the twin's books and the trace database must agree: every part that left the feeder
is traced exactly once and is on the pallet, in the reject bin, or (with an alarm) lost.
"""

from __future__ import annotations

import asyncio
import contextlib
import sqlite3
from collections import Counter

import pytest

from adapters.errors import DeviceFault
from cell.config import load_config
from cell.core.packml import TRANSITIONS, Command, CommandRefused, State
from cell.core.strategy import Action, FeederCounts
from cell.recipe import derive_recipe, load_recipe
from cell.session import open_session
from cell.trace import TraceDB


@pytest.fixture(scope="module")
def cell_files():
    cfg, path = load_config("sim")
    return cfg, path, load_recipe("ka-real")


def session(cell_files, tmp_path, parts, **kw):
    cfg, path, recipe = cell_files
    return open_session(cfg, path, recipe, db_path=tmp_path / "cell.db", lot_id="LOT-T", parts=parts, **kw)


def db_parts(path):
    with sqlite3.connect(path) as conn:
        conn.row_factory = sqlite3.Row
        return [dict(r) for r in conn.execute("SELECT * FROM parts")]


def check_books(s, *, lost_ok: int = 0):
    """Twin, controller and trace agree; nothing appeared or vanished."""
    twin = s.sim.twin
    books = twin.conservation()
    assert books["ok"], books
    parts = db_parts(s.db_path)
    ids = [p["part_id"] for p in parts]
    assert len(ids) == len(set(ids)), "a part id is traced twice"
    verdicts = Counter(p["verdict"] for p in parts)
    assert verdicts["good"] == books["pallet"] == s.controller.stats.good
    assert verdicts["reject"] == books["reject_bin"] == s.controller.stats.reject
    assert verdicts["lost"] == books["floor"] <= lost_ok
    in_gripper = books["gripper"]
    assert in_gripper == (1 if s.controller.in_flight else 0)
    taken = books["pallet"] + books["reject_bin"] + books["floor"] + in_gripper
    assert taken == len(parts), "every part taken from the feeder is traced once"
    with TraceDB(s.db_path, readonly=True) as db:
        assert set(twin.pallet_contents()) == set(db.pallet_map()), (
            "the DB's pallet map differs from the twin's"
        )
    return books, parts


def run(s, coro=None, timeout_s=120.0):
    """Run the session and, concurrently, the operator ``coro``; a failure of either ends the test."""

    async def main():
        task = asyncio.create_task(s.run())
        if coro is not None:
            op = asyncio.create_task(coro(s.controller))
            done, _ = await asyncio.wait({task, op}, timeout=timeout_s, return_when=asyncio.FIRST_EXCEPTION)
            for t in (op, task):
                if t in done and t.exception() is not None:
                    (task if t is op else op).cancel()
                    raise t.exception()
            if op not in done:
                task.cancel()
                raise AssertionError(f"operator scenario did not finish; cell in {s.controller.state.label}")
        return await asyncio.wait_for(task, timeout_s)

    return asyncio.run(main())


async def send(c, cmd):
    return await asyncio.wait_for(c.send(cmd), 30.0)


async def clear_reset_start(c):
    """The operator's recovery after an Abort: Clear, Reset, Start, each once the previous one has ended."""
    await send(c, Command.CLEAR)
    await until(c, lambda c: c.state == State.STOPPED)
    await send(c, Command.RESET)
    await until(c, lambda c: c.state == State.IDLE)
    await send(c, Command.START)


async def until(controller, predicate, timeout_s=60.0):
    loop = asyncio.get_running_loop()
    end = loop.time() + timeout_s
    while not predicate(controller):
        if loop.time() > end:
            raise AssertionError(f"timed out in {controller.state.label} waiting for {predicate}")
        await asyncio.sleep(0.002)


@pytest.mark.slow  # a long lot: the whole suite (CI) runs it, the quick loop does not
def test_lot_of_200_parts_every_part_traced_once_and_sorted_right(cell_files, tmp_path):
    s = session(cell_files, tmp_path, 200)
    assert run(s) == State.COMPLETE
    books, parts = check_books(s)
    assert len(parts) == 200 and books["pallet"] + books["reject_bin"] == 200
    assert all(p["status"] == "done" for p in parts)
    # the trace holds what an integrator needs for each part
    p = parts[0]
    for field in (
        "recipe_digest",
        "model_version",
        "feeder_image_ref",
        "pick_px_x",
        "pick_feeder_x_mm",
        "pick_robot_x_mm",
        "orientation_score",
        "teeth_json",
        "verdict",
        "t_done",
    ):
        assert p.get(field) is not None, field
    # inspection against the twin's hidden truth: no defective washer reached the pallet
    twin = s.sim.twin
    escapes = [(q.uid, q.defects) for q in twin.parts if q.location == "pallet" and q.defects]
    assert escapes == []
    good_rejected = sum(1 for q in twin.parts if q.location == "reject_bin" and not q.defects)
    assert good_rejected <= 4, f"{good_rejected} good washers rejected"
    # every good part has its own pallet slot
    slots = Counter((q.slot) for q in twin.parts if q.location == "pallet")
    assert sum(slots.values()) == books["pallet"] > 0 and max(slots.values()) == 1
    report = s.report()
    assert report.parts == 200 and report.good + report.reject == 200


def test_flips_when_the_surface_shows_only_upside_down_washers(cell_files, tmp_path):
    s = session(cell_files, tmp_path, 1, hopper_parts=30)
    twin = s.sim.twin
    assert twin.pour_on_surface(8, correct=False) == 8
    assert run(s) == State.COMPLETE
    first = s.sim.devices.feeder.commands[0]
    assert first[0] == "flip"
    check_books(s)


def test_dispenses_when_the_surface_is_empty(cell_files, tmp_path):
    s = session(cell_files, tmp_path, 2, hopper_parts=40)
    assert s.sim.twin.conservation()["surface"] == 0
    assert run(s) == State.COMPLETE
    assert s.sim.devices.feeder.commands[0][0] == "dispense"
    check_books(s)


@pytest.mark.slow  # a few seconds: the fast suite stays under its budget
def test_empty_hopper_suspends_and_resumes_after_refill(cell_files, tmp_path):
    s = session(cell_files, tmp_path, 8, hopper_parts=5)
    twin = s.sim.twin
    states: list[State] = []

    async def scenario(c):
        await until(c, lambda c: c.state == State.SUSPENDED)
        states.append(c.state)
        assert any(code == "HOPPER_EMPTY" for code, _ in c.alarms)
        assert c.in_flight is None
        done_when_starved = c.stats.parts_done
        assert done_when_starved <= 5
        twin.add_to_hopper(30)  # the operator refills the bulk container
        await until(c, lambda c: c.state == State.EXECUTE)
        states.append(c.state)

    assert run(s, scenario) == State.COMPLETE
    assert states == [State.SUSPENDED, State.EXECUTE]
    books, parts = check_books(s)
    assert len(parts) == 8


@pytest.mark.slow  # a few seconds: the fast suite stays under its budget
def test_full_pallet_suspends_blocked_and_resumes_after_exchange(cell_files, tmp_path):
    cfg, path, recipe = cell_files
    from cell.recipe import derive_recipe

    small = derive_recipe(recipe, ["pallet.rows=1", "pallet.cols=3"])
    s = open_session(cfg, path, small, db_path=tmp_path / "c.db", lot_id="LOT-P", parts=8)
    s.controller.operator = None  # nobody exchanges pallets by themselves in this test
    twin = s.sim.twin

    exchanges = []

    async def scenario(c):
        while c.state != State.COMPLETE:
            await until(c, lambda c: c.state in (State.SUSPENDED, State.COMPLETE))
            if c.state == State.COMPLETE:
                break
            assert c.alarms[-1][0] == "PALLET_FULL"
            assert c.in_flight is not None and c.in_flight.verdict == "good"  # held, with a defined next step
            twin.exchange_pallet()
            c.actions.action("pallet", source="console")
            exchanges.append(c.stats.parts_done)
            await until(c, lambda c: c.state != State.SUSPENDED)

    assert run(s, scenario) == State.COMPLETE
    books, parts = check_books(s)
    assert len(parts) == 8
    assert len(exchanges) >= 2
    assert {q.slot[0] for q in twin.parts if q.location == "pallet"} >= {1, 2, 3}  # slot = (pallet, row, col)


@pytest.mark.slow  # a few seconds: the fast suite stays under its budget
def test_hold_and_unhold_mid_lot(cell_files, tmp_path):
    s = session(cell_files, tmp_path, 12)

    async def scenario(c):
        await until(c, lambda c: c.stats.parts_done >= 3)
        await send(c, Command.HOLD)
        await until(c, lambda c: c.state == State.HELD)
        held_at = c.stats.parts_done
        with pytest.raises(CommandRefused, match="Start is not accepted in Held"):
            await send(c, Command.START)
        await asyncio.sleep(0.05)
        assert c.stats.parts_done == held_at, "nothing moves while held"
        await send(c, Command.UNHOLD)

    assert run(s, scenario) == State.COMPLETE
    books, parts = check_books(s)
    assert len(parts) == 12


def test_an_operators_suspend_holds_until_their_unsuspend(cell_files, tmp_path):
    """The simulated cell runs at time scale 0: a starved-style retry would unsuspend it at once."""
    s = session(cell_files, tmp_path, 3)
    seen = {}

    async def scenario(c):
        await until(c, lambda c: c.stats.parts_done >= 1)
        await send(c, Command.SUSPEND)
        await until(c, lambda c: c.state == State.SUSPENDED)
        at = c.stats.parts_done
        await asyncio.sleep(0.3)  # many safe points of the runner (the old undo came at the first)
        seen["state"], seen["reason"], seen["moved"] = c.state, c.suspend_reason, c.stats.parts_done - at
        await send(c, Command.UNSUSPEND)

    assert run(s, scenario) == State.COMPLETE
    assert seen == {"state": State.SUSPENDED, "reason": None, "moved": 0}
    with sqlite3.connect(s.db_path) as conn:
        entered = [r[0] for r in conn.execute("SELECT state_name FROM state_changes ORDER BY id")]
    assert entered.count("Suspended") == 1 and entered.count("Unsuspending") == 1
    check_books(s)


@pytest.mark.parametrize(
    "device,op", [("robot", "move_to"), ("feeder", "flip"), ("inspection_camera", "grab")]
)
def test_abort_on_device_fault_then_clear_reset_and_continue(cell_files, tmp_path, device, op):
    s = session(cell_files, tmp_path, 10)
    dev = getattr(s.sim.devices, device)

    async def scenario(c):
        await until(c, lambda c: c.stats.parts_done >= 2)
        dev.faults.arm(
            op, DeviceFault(dev.name, "servo error (injected)", code="m23" if device == "feeder" else "E_X")
        )
        await until(c, lambda c: c.state == State.ABORTED, timeout_s=60)
        assert any(code.startswith("DEVICE_") for code, _ in c.alarms)
        with pytest.raises(CommandRefused):
            await send(c, Command.START)
        await clear_reset_start(c)

    if device == "feeder":
        s.sim.twin.pour_on_surface(10, correct=False)  # make sure the feeder must flip soon
    assert run(s, scenario) == State.COMPLETE
    books, parts = check_books(s)
    assert len(parts) == 10
    with sqlite3.connect(s.db_path) as conn:
        codes = [r[0] for r in conn.execute("SELECT code FROM alarms")]
    assert any(c.startswith("DEVICE_") for c in codes)


def test_estop_during_a_move_with_a_part_in_the_gripper_is_finished_after_recovery(cell_files, tmp_path):
    s = session(cell_files, tmp_path, 6)
    robot = s.sim.devices.robot

    async def scenario(c):
        await until(c, lambda c: c.in_flight is not None and c.stats.parts_done >= 1)
        robot.faults.arm("move_to", DeviceFault(robot.name, "E-stop pressed", code="E_ESTOP"))
        await until(c, lambda c: c.state == State.ABORTED)
        assert c.in_flight is not None, "the washer in the gripper keeps its record"
        assert "ESTOP" in [code for code, _ in c.alarms]
        with pytest.raises(CommandRefused, match="robot_estop open"):
            await send(c, Command.CLEAR)  # refused while the E-stop is pressed
        assert c.state == State.ABORTED
        robot.estop = False  # the operator releases the E-stop
        await clear_reset_start(c)

    assert run(s, scenario) == State.COMPLETE
    books, parts = check_books(s)
    assert len(parts) == 6


def test_stop_finishes_the_held_washer_before_stopping(cell_files, tmp_path):
    s = session(cell_files, tmp_path, 20)

    async def scenario(c):
        await until(c, lambda c: c.in_flight is not None and c.stats.parts_done >= 2)
        await send(c, Command.STOP)
        await until(c, lambda c: c.state == State.STOPPED)
        assert c.in_flight is None
        c.shutdown()

    assert run(s, scenario) == State.STOPPED
    books, parts = check_books(s)
    assert books["gripper"] == 0 and all(p["status"] == "done" for p in parts)


def test_complete_command_finishes_the_held_washer_and_ends_the_lot_early(cell_files, tmp_path):
    s = session(cell_files, tmp_path, 20)

    async def scenario(c):
        await until(c, lambda c: c.in_flight is not None and c.stats.parts_done >= 2)
        await send(c, Command.COMPLETE)  # CntrlCmd 10, with a washer in the gripper

    assert run(s, scenario) == State.COMPLETE
    books, parts = check_books(s)
    assert books["gripper"] == 0 and all(p["status"] == "done" for p in parts)
    assert 3 <= len(parts) < 20


def test_failed_picks_spend_the_budget_and_raise_a_named_alarm(cell_files, tmp_path):
    cfg, path, recipe = cell_files
    s = open_session(cfg, path, recipe, db_path=tmp_path / "c.db", lot_id="LOT-M", parts=3)
    twin = s.sim.twin
    twin.config = type(twin.config)(**{**twin.config.__dict__, "miss_rate": 1.0})  # every grip slips

    async def scenario(c):
        await until(c, lambda c: c.state == State.HELD)
        assert c.alarms[-1][0] == "PICK_BUDGET"
        twin.config = type(twin.config)(**{**twin.config.__dict__, "miss_rate": 0.0})  # gripper repaired
        await send(c, Command.UNHOLD)

    assert run(s, scenario) == State.COMPLETE
    assert s.controller.stats.picks_failed >= recipe.feeder.max_failed_picks
    check_books(s)


def expected_decision(c: FeederCounts, params) -> tuple[str, int | None, int | None]:
    """The ka-real table (recipes/ka-real.yaml) written out by hand: an oracle that shares no code with
    ``cell.core.strategy``, so a wrong row order, operator or override there disagrees with it."""

    def motion(action: str, reps: int | None = None) -> tuple[str, int, int]:
        r, sp = params[Action(action)]
        return action, reps if reps is not None else r, sp

    if c.pickable_correct >= 1:
        return "pick", None, None
    if c.total == 0:
        return motion("dispense", 6 if c.empty_dispenses >= 1 else None)
    if c.total > 40:
        return motion("purge", 5)
    if c.piled >= 12:
        return motion("purge", 3)
    if c.clusters >= 1:
        return motion("flip")
    if c.correct >= 1:
        return motion("feed-backward" if c.total > 20 else "feed-forward")
    return motion("flip")


def is_subsequence(short, long) -> bool:
    it = iter(long)
    return all(any(x == y for y in it) for x in short)


@pytest.mark.parametrize(
    ("pour", "parts", "first"),
    [
        ((6, False), 2, "flip"),  # only upside-down washers: flip until one lands right side up
        ((0, True), 2, "dispense"),  # an empty surface: dispense
        ((45, False), 1, "purge"),  # more than 40 and none to pick: purge (the pile would not separate)
    ],
    ids=["upside-down", "empty", "crowded"],
)
def test_every_decision_of_a_lot_follows_the_recipe_table(cell_files, tmp_path, pour, parts, first):
    s = session(cell_files, tmp_path, parts, hopper_parts=80)
    n, correct = pour
    if n:
        assert s.sim.twin.pour_on_surface(n, correct=correct) == n
    strategy = s.controller.core.strategy
    decide = strategy.decide
    decisions: list[tuple[FeederCounts, tuple]] = []

    def recording(counts):
        d = decide(counts)
        decisions.append((counts, (d.action.value, d.reps, d.speed)))
        return d

    strategy.decide = recording
    assert run(s) == State.COMPLETE
    params = cell_files[2].feeder.motion_params()
    wrong = [(c, got) for c, got in decisions if got != expected_decision(c, params)]
    assert decisions and wrong == []
    # what reached the feeder is what the table decided, in order (a decision may be dropped by a budget or a
    # look-ahead that finds nothing to do, never changed or invented)
    sent = list(s.sim.devices.feeder.commands)
    motions = [got for _, got in decisions if got[0] != "pick"]
    assert sent and is_subsequence(sent, motions), (sent, motions)
    assert sent[0][0] == first
    assert [got[0] for _, got in decisions].count("pick") >= parts
    check_books(s)


# ---------------------------------------------------------------------------------------------------------
# Random operator commands (and device faults) at random moments never leave the cell in an undefined state
# and never lose track of a part.

from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

FAULTS = (None, ("robot", "move_to"), ("feeder", "flip"), ("feeder_camera", "grab"), ("robot", "gripper"))


async def recover_and_finish(c, twin, timeout_s=60.0):
    """What an operator does to bring any state back to a completed lot."""
    loop = asyncio.get_running_loop()
    end = loop.time() + timeout_s
    answer = {
        State.ABORTED: Command.CLEAR,
        State.STOPPED: Command.RESET,
        State.IDLE: Command.START,
        State.HELD: Command.UNHOLD,
        State.SUSPENDED: Command.UNSUSPEND,  # an operator's Suspend holds until their Unsuspend
        State.COMPLETE: None,
    }
    while c.state != State.COMPLETE:
        assert loop.time() < end, f"stuck in {c.state.label}"
        for dev in (c.raw_devices.robot,):
            dev.estop = False
        if c.state == State.SUSPENDED:
            twin.add_to_hopper(20)
        cmd = answer.get(c.state)
        if cmd is not None:
            with contextlib.suppress(CommandRefused):
                await send(c, cmd)
        await asyncio.sleep(0.005)


@settings(max_examples=15, deadline=None, suppress_health_check=list(HealthCheck), derandomize=True)
@given(
    # Complete ends the lot early (and the run with it): its own test is test_complete_command_finishes_...
    plan=st.lists(
        st.tuples(st.integers(0, 40), st.sampled_from([c for c in Command if c != Command.COMPLETE])),
        min_size=1,
        max_size=6,
    ),
    fault=st.sampled_from(FAULTS),
)
@pytest.mark.slow  # the whole suite (CI) runs it; the quick loop does not
def test_random_commands_and_faults_never_lose_a_part(cell_files, tmp_path_factory, plan, fault):
    tmp = tmp_path_factory.mktemp("rnd")
    s = session(cell_files, tmp, 6, hopper_parts=60)
    twin = s.sim.twin
    outcomes = []

    async def scenario(c):
        if fault is not None:
            dev = getattr(c.raw_devices, fault[0])
            dev.faults.arm(fault[1], DeviceFault(dev.name, "injected fault", code="E_TEST"))
        for pause_ms, cmd in plan:
            await asyncio.sleep(pause_ms / 1000)
            before = c.state
            try:
                await send(c, cmd)
                outcomes.append((before, cmd, "done"))
            except CommandRefused as exc:
                # refused only where the state table has no such transition, or by the unit mode
                assert exc.command == cmd and exc.reason
                in_table = any(r.source == exc.state and r.trigger == cmd for r in TRANSITIONS)
                assert not in_table or "mode" in exc.reason, (exc.state, cmd, exc.reason)
                outcomes.append((before, cmd, "refused"))
            assert (c.machine.step is not None) == (c.state == State.EXECUTE)
        await recover_and_finish(c, twin)

    assert run(s, scenario) == State.COMPLETE
    books, parts = check_books(s)
    assert books["pallet"] + books["reject_bin"] == s.controller.stats.parts_done == 6
    assert len(outcomes) == len(plan)


def _fail_read_after_release(s, *, kind: str) -> None:
    """The part-present read that confirms the first release onto the pallet (or into the bin) after the first
    finished part fails with a Modbus exception: the washer has been let go of, the cell cannot know it."""
    io, twin = s.sim.devices.io, s.sim.twin
    where = "pallet" if kind == "place" else "reject_bin"
    read = io.read_inputs
    seen = {"n": None, "fired": False}

    async def read_inputs():
        n = twin.where()[where]
        if (
            not seen["fired"]
            and seen["n"] is not None
            and n > seen["n"]
            and s.controller.stats.parts_done >= 1
        ):
            seen["fired"] = True
            raise DeviceFault(io.name, "Modbus exception 4 (device failure)", code="MODBUS_4")
        seen["n"] = n
        return await read()

    io.read_inputs = read_inputs


@pytest.mark.parametrize("kind", ["place", "reject"])
@pytest.mark.slow  # a few seconds: the fast suite stays under its budget
def test_fault_after_a_release_asks_where_the_washer_is_and_the_answer_books_it(cell_files, tmp_path, kind):
    """The washer was let go of, the confirmation failed: the gripper is empty, so only a look tells whether it
    is in the slot (or the bin). The simulated operator looks at the twin and answers."""
    n = 8 if kind == "place" else 30  # rejects are rarer: a longer lot holds one
    s = session(cell_files, tmp_path, n)

    _fail_read_after_release(s, kind=kind)

    async def scenario(c):
        await until(c, lambda c: c.state == State.ABORTED)
        await clear_reset_start(c)

    assert run(s, scenario) == State.COMPLETE
    books, parts = check_books(s)
    assert len(parts) == n and books["floor"] == 0
    with TraceDB(s.db_path, readonly=True) as db:
        outcomes = [i.outcome for i in db.intents()]
        codes = [a.code for a in db.alarms()]
        answers = [a for a in db.operator_actions() if a["action"] == "confirm_part"]
    assert "asked" in outcomes
    assert ("PLACE_UNCONFIRMED" if kind == "place" else "REJECT_UNCONFIRMED") in codes
    assert answers and answers[0]["detail"]["there"] is True and answers[0]["source"] == "sim-operator"


def test_without_an_operator_the_pallet_waits_for_the_answer(cell_files, tmp_path):
    s = session(cell_files, tmp_path, 6)
    s.controller.operator = None

    _fail_read_after_release(s, kind="place")

    async def scenario(c):
        await until(c, lambda c: c.state == State.ABORTED)
        await send(c, Command.CLEAR)
        await until(c, lambda c: c.state == State.STOPPED)
        (q,) = c.questions
        done_before = c.stats.parts_done
        await send(c, Command.RESET)
        await until(c, lambda c: c.state == State.IDLE)
        await send(c, Command.START)
        # the next good washer must not go onto the pallet while a slot is unconfirmed
        await until(c, lambda c: c.state == State.SUSPENDED and c.active_alarm == "PLACE_UNCONFIRMED", 60)
        assert c.in_flight is not None and c.stats.good == done_before - c.stats.reject
        truth = (q.pallet_id, *q.slot) in s.sim.twin.pallet_contents()
        c.actions.action("answer", q.part_id, truth, source="console")

    assert run(s, scenario) == State.COMPLETE
    books, parts = check_books(s)
    assert len(parts) == 6


def test_hopper_zero_raises_hopper_empty_and_the_operator_refills(cell_files, tmp_path):
    cfg, path, recipe = cell_files
    cfg = cfg.model_copy(update={"simulation": cfg.simulation.model_copy(update={"refill_parts": 30})})
    s = open_session(cfg, path, recipe, db_path=tmp_path / "c.db", lot_id="LOT-H", parts=5, hopper_parts=0)
    assert run(s) == State.COMPLETE
    check_books(s)
    with TraceDB(s.db_path, readonly=True) as db:
        assert "HOPPER_EMPTY" in [a.code for a in db.alarms()]
        assert [a["action"] for a in db.operator_actions()].count("hopper_refilled") >= 1


def test_door_opened_between_release_and_depart_is_reconciled_on_unhold(cell_files, tmp_path):
    """The guard door opens right after the fingers let go over a slot: the depart is refused (no motion with
    the door open), the unit holds, and on Unhold the cell first asks where the washer is, since the placement
    was never confirmed; the simulated operator looks and the lot goes on. Nothing is placed twice."""
    s = session(cell_files, tmp_path, 6)
    robot, twin = s.sim.devices.robot, s.sim.twin
    grip = robot.gripper
    state = {"opened": False}

    async def gripper(open_):
        await grip(open_)
        released = open_ != s.controller.settings.grip_with_open
        if (
            released
            and not state["opened"]
            and twin.last_release() == "pallet"
            and s.controller.stats.good >= 1
        ):
            state["opened"] = True
            twin.door_closed = False
            await asyncio.sleep(0.3)  # longer than the poll period: the monitor sees the door open

    robot.gripper = gripper

    async def scenario(c):
        await until(c, lambda c: c.state == State.HELD)
        assert c.active_alarm == "DOOR_OPEN" or "DOOR_OPEN" in [code for code, _ in c.alarms]
        twin.door_closed = True
        await asyncio.sleep(0.3)
        await send(c, Command.UNHOLD)

    assert run(s, scenario) == State.COMPLETE
    books, parts = check_books(s)
    assert state["opened"] and len(parts) == 6 and books["floor"] == 0
    with TraceDB(s.db_path, readonly=True) as db:
        outcomes = [i.outcome for i in db.intents()]
    assert "asked" in outcomes and None not in outcomes


def test_an_answer_that_fills_the_pallet_asks_for_the_exchange(cell_files, tmp_path):
    """The slot of an unconfirmed placement was the pallet's last free one: once the operator says it is
    occupied, the cell stays suspended for a full pallet and says so (PALLET_FULL), not silently."""
    cfg, path, recipe = cell_files
    two_slots = derive_recipe(recipe, ["pallet.rows=1", "pallet.cols=2"])
    s = session((cfg, path, two_slots), tmp_path, 4)
    s.controller.operator = None
    io, twin = s.sim.devices.io, s.sim.twin
    read, fired = io.read_inputs, []

    async def read_inputs():  # the read confirming the second washer on the pallet fails
        if not fired and len(twin.pallet_contents()) == 2:
            fired.append(True)
            raise DeviceFault(io.name, "Modbus exception 4 (device failure)", code="MODBUS_4")
        return await read()

    io.read_inputs = read_inputs

    async def scenario(c):
        await until(c, lambda c: c.state == State.ABORTED)
        await clear_reset_start(c)
        (q,) = c.questions
        await until(c, lambda c: c.state == State.SUSPENDED and c.active_alarm == "PLACE_UNCONFIRMED", 60)
        # the unconfirmed slot is the second of two: the true answer, yes, fills the pallet
        assert len(c.pallet.occupied) == 1 and (q.pallet_id, *q.slot) in twin.pallet_contents()
        c.actions.action("answer", q.part_id, True, source="console")
        await until(c, lambda c: c.active_alarm == "PALLET_FULL", 10)
        assert c.state == State.SUSPENDED
        twin.exchange_pallet()
        c.actions.action("pallet", source="console")

    assert run(s, scenario) == State.COMPLETE
    books, parts = check_books(s)
    assert len(parts) == 4
