"""PackML unit state machine: every command in every state, modes, SC chains, step resume, state times."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cell.core.packml import (
    DEFAULT_STEPS,
    EVENTS,
    Command,
    CommandRefused,
    PackMLMachine,
    State,
    UnitMode,
    format_table,
    to_mermaid,
)

# Written from the ISA-TR88.00.02-2015 diagram, independently of cell.core.packml.TRANSITIONS:
# state -> {command: dest}; a command missing from a state's dict must be refused.
EXPECTED_PRODUCTION: dict[str, dict[str, str]] = {
    "Stopped": {"Reset": "Resetting", "Abort": "Aborting"},
    "Resetting": {"Stop": "Stopping", "Abort": "Aborting"},
    "Idle": {"Start": "Starting", "Stop": "Stopping", "Abort": "Aborting"},
    "Starting": {"Stop": "Stopping", "Abort": "Aborting"},
    "Execute": {
        "Hold": "Holding",
        "Suspend": "Suspending",
        "Stop": "Stopping",
        "Abort": "Aborting",
        "Complete": "Completing",  # the state-complete command (OPC 30050 ToComplete, CntrlCmd 10)
    },
    "Holding": {"Stop": "Stopping", "Abort": "Aborting"},
    "Held": {"Unhold": "Unholding", "Stop": "Stopping", "Abort": "Aborting"},
    "Unholding": {"Stop": "Stopping", "Abort": "Aborting"},
    "Suspending": {"Hold": "Holding", "Stop": "Stopping", "Abort": "Aborting"},
    "Suspended": {"Hold": "Holding", "Unsuspend": "Unsuspending", "Stop": "Stopping", "Abort": "Aborting"},
    "Unsuspending": {"Hold": "Holding", "Stop": "Stopping", "Abort": "Aborting"},
    "Completing": {"Stop": "Stopping", "Abort": "Aborting"},
    "Complete": {"Reset": "Resetting", "Stop": "Stopping", "Abort": "Aborting"},
    "Stopping": {"Abort": "Aborting"},
    "Aborting": {},
    "Aborted": {"Clear": "Clearing"},
    "Clearing": {"Abort": "Aborting"},
}

# How to reach each state from Stopped, with commands (capitalised) and events (lower case / SC).
_EXEC = ["Reset", "SC", "Start", "SC"]
PATHS: dict[str, list[str]] = {
    "Stopped": [],
    "Resetting": ["Reset"],
    "Idle": ["Reset", "SC"],
    "Starting": ["Reset", "SC", "Start"],
    "Execute": _EXEC,
    "Holding": [*_EXEC, "Hold"],
    "Held": [*_EXEC, "Hold", "SC"],
    "Unholding": [*_EXEC, "Hold", "SC", "Unhold"],
    "Suspending": [*_EXEC, "Suspend"],
    "Suspended": [*_EXEC, "Suspend", "SC"],
    "Unsuspending": [*_EXEC, "Suspend", "SC", "Unsuspend"],
    "Completing": [*_EXEC, "complete"],
    "Complete": [*_EXEC, "complete", "SC"],
    "Stopping": ["Reset", "SC", "Stop"],
    "Aborting": ["Abort"],
    "Aborted": ["Abort", "SC"],
    "Clearing": ["Abort", "SC", "Clear"],
}

# Mode differences on top of the Production table (state, command) that the mode refuses, and the
# states a mode never enters.
MODE_REFUSED = {
    UnitMode.MAINTENANCE: {("Execute", "Suspend"), ("Execute", "Complete")},
    UnitMode.MANUAL: {("Idle", "Start")},
}
MODE_UNREACHABLE = {
    UnitMode.PRODUCTION: set(),
    UnitMode.MAINTENANCE: {"Suspending", "Suspended", "Unsuspending", "Completing", "Complete"},
    UnitMode.MANUAL: {
        "Suspending",
        "Suspended",
        "Unsuspending",
        "Completing",
        "Complete",
        "Starting",
        "Execute",
        "Holding",
        "Held",
        "Unholding",
    },
}


class FakeClock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t

    def advance(self, dt_s: float) -> None:
        self.t += dt_s


def _apply(m: PackMLMachine, token: str) -> None:
    if token[0].isupper() and token != "SC":
        m.command(Command[token.upper()])
    else:
        m.event(token)


def _machine_in(state: str, mode: UnitMode = UnitMode.PRODUCTION, **kw) -> PackMLMachine:
    m = PackMLMachine(mode=mode, **kw)
    for token in PATHS[state]:
        _apply(m, token)
    assert m.state == State[state.upper()]
    return m


def test_expected_table_covers_all_17_states_and_10_commands():
    assert sum(1 for m, _, _ in CASES if m == UnitMode.PRODUCTION) == 17 * 10
    assert set(EXPECTED_PRODUCTION) == {s.label for s in State} and len(State) == 17
    assert len(Command) == 10 and Command.COMPLETE == 10
    assert [s.value for s in State] == list(range(1, 18))
    assert [(c.name, c.value) for c in Command][:3] == [("RESET", 1), ("START", 2), ("STOP", 3)]
    assert State.EXECUTE == 6 and State.COMPLETE == 17 and Command.CLEAR == 9 and UnitMode.MANUAL == 3


# Production: all 17 x 9; the other modes: every command in every state the mode uses.
CASES = [
    (m, s, c) for m in UnitMode for s in EXPECTED_PRODUCTION if s not in MODE_UNREACHABLE[m] for c in Command
]


@pytest.mark.parametrize(
    ("mode", "state", "cmd"), CASES, ids=[f"{m.label}-{s}-{c.label}" for m, s, c in CASES]
)
def test_every_command_in_every_state(mode: UnitMode, state: str, cmd: Command):
    m = _machine_in(state, mode)
    expected = EXPECTED_PRODUCTION[state].get(cmd.label)
    if (state, cmd.label) in MODE_REFUSED.get(mode, set()):
        expected = None
    if expected is None:
        with pytest.raises(CommandRefused) as exc:
            m.command(cmd)
        assert exc.value.state == State[state.upper()]
        assert exc.value.command == cmd
        assert f"{cmd.label} is not accepted in {state}" in exc.value.reason
        assert m.state == State[state.upper()]
    else:
        m.command(cmd)
        assert m.state == State[expected.upper()]
        assert (m.step is None) == (m.state != State.EXECUTE)


def test_refusal_messages():
    m = _machine_in("Idle")
    with pytest.raises(CommandRefused, match="^Hold is not accepted in Idle$"):
        m.command(Command.HOLD)
    manual = _machine_in("Idle", UnitMode.MANUAL)
    with pytest.raises(CommandRefused, match="Start is not accepted in Idle in Manual mode"):
        manual.command(Command.START)
    with pytest.raises(CommandRefused, match="event SC is not accepted in Idle"):
        m.event("SC")
    with pytest.raises(ValueError, match="unknown event"):
        m.event("explode")
    with pytest.raises(TypeError):
        m.command("Hold")  # type: ignore[arg-type]


ACTING_SC = {
    "Resetting": "Idle",
    "Starting": "Execute",
    "Holding": "Held",
    "Unholding": "Execute",
    "Suspending": "Suspended",
    "Unsuspending": "Execute",
    "Completing": "Complete",
    "Stopping": "Stopped",
    "Aborting": "Aborted",
    "Clearing": "Stopped",
}


@pytest.mark.parametrize(("state", "dest"), ACTING_SC.items())
def test_acting_state_completes_with_sc(state: str, dest: str):
    m = _machine_in(state)
    m.event("SC")
    assert m.state == State[dest.upper()]


@pytest.mark.parametrize("state", [s for s in EXPECTED_PRODUCTION if s not in ACTING_SC])
def test_sc_refused_in_wait_states(state: str):
    m = _machine_in(state)
    with pytest.raises(CommandRefused):
        m.event("SC")
    assert m.state == State[state.upper()]


def test_internal_events():
    m = _machine_in("Execute")
    m.event("suspend")
    assert m.state == State.SUSPENDING
    m.event("SC")
    m.event("unsuspend")
    assert m.state == State.UNSUSPENDING
    m.event("SC")
    m.event("hold")
    assert m.state == State.HOLDING
    m.event("abort")
    assert m.state == State.ABORTING
    with pytest.raises(CommandRefused):
        m.event("abort")
    m2 = _machine_in("Execute", UnitMode.MAINTENANCE)
    with pytest.raises(CommandRefused, match="Maintenance"):
        m2.event("complete")
    with pytest.raises(CommandRefused, match="Maintenance"):
        m2.event("suspend")


def test_on_enter_chain_reset_to_idle_and_abort_clear_reset():
    """A controller that completes every acting state at once: commands land in the next wait state."""
    seen: list[tuple[State, str | None]] = []

    def on_enter(state: State, step: str | None) -> None:
        seen.append((state, step))
        if state in {State.RESETTING, State.STARTING, State.ABORTING, State.CLEARING, State.STOPPING}:
            m.event("SC")

    m = PackMLMachine(on_enter=on_enter)
    m.command(Command.RESET)
    assert m.state == State.IDLE
    m.command(Command.START)
    assert (m.state, m.step) == (State.EXECUTE, "feed")
    m.command(Command.ABORT)
    assert m.state == State.ABORTED
    m.command(Command.CLEAR)
    assert m.state == State.STOPPED
    assert [s for s, _ in seen] == [
        State.RESETTING,
        State.IDLE,
        State.STARTING,
        State.EXECUTE,
        State.ABORTING,
        State.ABORTED,
        State.CLEARING,
        State.STOPPED,
    ]
    assert seen[3] == (State.EXECUTE, "feed")


def test_steps_and_resume_after_hold_and_suspend():
    entered: list[tuple[State, str | None]] = []
    m = _machine_in("Execute", on_enter=lambda s, step: entered.append((s, step)))
    assert m.step == "feed"
    for step in ("flip", "identify", "pick"):
        m.goto_step(step)
        assert (m.state, m.step) == (State.EXECUTE, step)
    m.command(Command.HOLD)
    assert m.step is None
    m.event("SC")
    mark = len(entered)
    m.command(Command.UNHOLD)
    m.event("SC")
    assert (m.state, m.step) == (State.EXECUTE, "pick")
    # resume enters the remembered step directly, without passing through the first step
    assert entered[mark:] == [(State.UNHOLDING, None), (State.EXECUTE, "pick")]
    m.goto_step("inspect")
    m.event("suspend")
    m.event("SC")
    m.event("unsuspend")
    m.event("SC")
    assert (m.state, m.step) == (State.EXECUTE, "inspect")
    # Hold while suspended, then Unhold: still back to the step that was interrupted
    m.event("suspend")
    m.event("SC")
    m.command(Command.HOLD)
    m.event("SC")
    m.command(Command.UNHOLD)
    m.event("SC")
    assert m.step == "inspect"
    m.goto_step("inspect")  # retry of the same step is allowed
    assert m.step == "inspect"
    # a new Start begins at the first step again
    m.command(Command.STOP)
    m.event("SC")
    for token in ["Reset", "SC", "Start", "SC"]:
        _apply(m, token)
    assert m.step == "feed"


def test_goto_step_refusals():
    m = _machine_in("Idle")
    with pytest.raises(CommandRefused, match="needs Execute"):
        m.goto_step("pick")
    m = _machine_in("Execute")
    with pytest.raises(ValueError, match="unknown step"):
        m.goto_step("weld")


def test_custom_steps_and_bad_step_names():
    m = PackMLMachine(steps=("feed", "pick"))
    for token in _EXEC:
        _apply(m, token)
    m.goto_step("pick")
    assert m.step == "pick"
    with pytest.raises(ValueError, match="without '_'"):
        PackMLMachine(steps=("feed", "pick_place"))
    with pytest.raises(ValueError, match="duplicate"):
        PackMLMachine(steps=("feed", "feed"))


def test_set_mode_only_at_rest():
    m = PackMLMachine()
    m.set_mode(UnitMode.MANUAL)
    assert m.mode == UnitMode.MANUAL
    m.command(Command.RESET)
    with pytest.raises(CommandRefused, match="only in"):
        m.set_mode(UnitMode.PRODUCTION)
    m.event("SC")
    m.set_mode(UnitMode.PRODUCTION)
    m.command(Command.START)
    m.event("SC")
    with pytest.raises(CommandRefused):
        m.set_mode(UnitMode.MAINTENANCE)
    assert m.mode == UnitMode.PRODUCTION
    m.command(Command.ABORT)
    m.event("SC")
    m.set_mode(UnitMode.MAINTENANCE)
    assert m.mode == UnitMode.MAINTENANCE


def test_state_time_accounting_and_listeners():
    clock = FakeClock()
    changes: list[tuple[State, State, float, float]] = []
    m = PackMLMachine(clock=clock)
    m.add_listener(lambda old, new, t, d: changes.append((old, new, t, d)))
    clock.advance(2.0)
    m.command(Command.RESET)
    clock.advance(0.5)
    m.event("SC")
    clock.advance(1.0)
    m.command(Command.START)
    clock.advance(0.25)
    m.event("SC")
    clock.advance(10.0)
    m.goto_step("pick")  # a step change is not a PackML state change
    clock.advance(5.0)
    m.command(Command.HOLD)
    clock.advance(1.0)
    m.event("SC")
    clock.advance(3.0)
    times = m.state_times_s
    assert times[State.STOPPED] == pytest.approx(2.0)
    assert times[State.RESETTING] == pytest.approx(0.5)
    assert times[State.IDLE] == pytest.approx(1.0)
    assert times[State.STARTING] == pytest.approx(0.25)
    assert times[State.EXECUTE] == pytest.approx(15.0)
    assert times[State.HOLDING] == pytest.approx(1.0)
    assert times[State.HELD] == pytest.approx(3.0)  # current state, counted so far
    assert times[State.ABORTED] == 0.0
    assert m.state_entered_at == pytest.approx(100.0 + 2 + 0.5 + 1 + 0.25 + 15 + 1)
    assert [(o, n) for o, n, _, _ in changes] == [
        (State.STOPPED, State.RESETTING),
        (State.RESETTING, State.IDLE),
        (State.IDLE, State.STARTING),
        (State.STARTING, State.EXECUTE),
        (State.EXECUTE, State.HOLDING),
        (State.HOLDING, State.HELD),
    ]
    assert changes[4][2] == pytest.approx(118.75) and changes[4][3] == pytest.approx(15.0)


def test_table_and_mermaid_printing():
    text = format_table()
    assert "Execute" in text and "Suspending" in text and "(last step)" in text
    assert len(text.splitlines()) > 60
    manual = format_table(UnitMode.MANUAL)
    idle_start = next(line for line in manual.splitlines() if "Idle" in line and "Start" in line)
    assert idle_start.rstrip().endswith("no")
    mer = to_mermaid()
    assert mer.startswith("stateDiagram-v2")
    assert "state Execute {" in mer and "Held --> Unholding: Unhold" in mer
    assert "feed --> flip" in mer


def test_available_commands():
    assert _machine_in("Execute").available_commands() == [
        Command.STOP,
        Command.HOLD,
        Command.SUSPEND,
        Command.ABORT,
        Command.COMPLETE,
    ]
    assert _machine_in("Aborting").available_commands() == []


_TOKENS = (
    [c for c in Command]
    + list(EVENTS)
    + [f"goto:{s}" for s in DEFAULT_STEPS]
    + [f"mode:{m.name}" for m in UnitMode]
)


@settings(max_examples=150, deadline=None)
@given(st.lists(st.sampled_from(_TOKENS), max_size=60))
def test_random_sequences_stay_in_defined_states(tokens):
    clock = FakeClock()
    m = PackMLMachine(clock=clock)
    for token in tokens:
        clock.advance(0.1)
        before = (m.state, m.step, m.mode)
        try:
            if isinstance(token, Command):
                m.command(token)
            elif token.startswith("goto:"):
                m.goto_step(token[5:])
            elif token.startswith("mode:"):
                m.set_mode(UnitMode[token[5:]])
            else:
                m.event(token)
        except CommandRefused:
            assert (m.state, m.step, m.mode) == before
        assert m.state in set(State)
        assert (m.step is not None) == (m.state == State.EXECUTE)
        if m.step is not None:
            assert m.step in DEFAULT_STEPS
        assert m.state in _reachable(m.mode)  # mode changes only at rest, so never strands the unit
    total = sum(m.state_times_s.values())
    assert total == pytest.approx(0.1 * len(tokens))


def _reachable(mode: UnitMode) -> set[State]:
    return {State[s.upper()] for s in EXPECTED_PRODUCTION if s not in MODE_UNREACHABLE[mode]}


def test_state_times_per_unit_mode_split_at_the_mode_change():
    clock = FakeClock()
    m = PackMLMachine(clock=clock)
    clock.advance(5)
    m.set_mode(UnitMode.MAINTENANCE)
    clock.advance(3)
    m.command(Command.RESET)
    clock.advance(2)
    t = m.state_times_by_mode_s
    assert t[(UnitMode.PRODUCTION, State.STOPPED)] == 5
    assert t[(UnitMode.MAINTENANCE, State.STOPPED)] == 3
    assert t[(UnitMode.MAINTENANCE, State.RESETTING)] == 2
    assert sum(t.values()) == sum(m.state_times_s.values()) == 10
    assert m.mode_entered_at == 105
