"""PackML (ISA-TR88.00.02-2015 / OPC 30050) unit state machine with the washer workflow nested in Execute.

The machine is a readable table (:data:`TRANSITIONS`) plus a mode table (:data:`MODE_STATES`); the
``transitions`` hierarchical machine is built from those two tables and nothing else, so what
:func:`format_table` prints is exactly what runs.

Conventions
-----------
* State, command and unit-mode numbers are the standard ones (``StateCurrent``, ``CntrlCmd``,
  ``UnitMode`` PackTags).
* Operator commands (:class:`Command`) and internal events (``SC`` = state complete of an acting
  state, ``suspend``/``unsuspend`` = starved or blocked and cleared, ``hold`` = internal pause on a
  recoverable alarm, ``abort`` = device fault, ``complete`` = lot done) are separate trigger names even
  where they lead to the same state, so the trace shows who asked.
* Execute has the workflow steps as substates (``Execute_feed`` ...). ``transitions`` has no history
  state: the machine remembers the last step itself and Unholding/Unsuspending return to it.
* Times come from the injected ``clock`` (seconds, monotonic by default).

Threading: single-threaded by design. The workflow controller owns the machine from one asyncio
task and is the only caller, so a plain (unlocked) ``HierarchicalMachine`` is used; commands from an
HMI or OPC UA must be queued to that task, never called from another thread.
"""

from __future__ import annotations

import enum
import time
from collections.abc import Callable, Sequence
from typing import NamedTuple

import structlog
from transitions.extensions import HierarchicalMachine

log = structlog.get_logger("cell.packml")


class State(enum.IntEnum):
    """PackML ``StateCurrent`` numbers."""

    CLEARING = 1
    STOPPED = 2
    STARTING = 3
    IDLE = 4
    SUSPENDED = 5
    EXECUTE = 6
    STOPPING = 7
    ABORTING = 8
    ABORTED = 9
    HOLDING = 10
    HELD = 11
    UNHOLDING = 12
    SUSPENDING = 13
    UNSUSPENDING = 14
    RESETTING = 15
    COMPLETING = 16
    COMPLETE = 17

    @property
    def label(self) -> str:
        return self.name.title()


class Command(enum.IntEnum):
    """PackML ``CntrlCmd`` numbers (operator / supervisory commands)."""

    RESET = 1
    START = 2
    STOP = 3
    HOLD = 4
    UNHOLD = 5
    SUSPEND = 6
    UNSUSPEND = 7
    ABORT = 8
    CLEAR = 9
    COMPLETE = (
        10  # state complete of Execute: end the lot now (OPC 30050 ToComplete; Tc3_PackML_V3 E_PMLCommand)
    )

    @property
    def label(self) -> str:
        return self.name.title()

    @classmethod
    def parse(cls, text: str) -> Command:
        """``"hold"``, ``"Hold"`` or ``"4"`` -> ``Command.HOLD``; ValueError names the allowed values."""
        key = text.strip()
        if key.isdigit() and int(key) in cls._value2member_map_:
            return cls(int(key))
        try:
            return cls[key.upper()]
        except KeyError:
            allowed = ", ".join(c.label for c in cls)
            raise ValueError(f"unknown PackML command {text!r}; allowed: {allowed}") from None


class UnitMode(enum.IntEnum):
    """PackML ``UnitMode`` numbers."""

    PRODUCTION = 1
    MAINTENANCE = 2
    MANUAL = 3

    @property
    def label(self) -> str:
        return self.name.title()


#: Internal (machine-generated) events; everything else that triggers is a :class:`Command`.
EVENTS: tuple[str, ...] = ("SC", "suspend", "unsuspend", "hold", "abort", "complete")

#: Acting states: the controller does the work there, then fires ``SC``.
ACTING_STATES: frozenset[State] = frozenset(
    {
        State.STARTING,
        State.RESETTING,
        State.CLEARING,
        State.STOPPING,
        State.ABORTING,
        State.HOLDING,
        State.UNHOLDING,
        State.SUSPENDING,
        State.UNSUSPENDING,
        State.COMPLETING,
    }
)


class Row(NamedTuple):
    """One transition: ``trigger`` is a :class:`Command` (operator) or an event name from :data:`EVENTS`."""

    source: State
    trigger: Command | str
    dest: State

    @property
    def kind(self) -> str:
        return "command" if isinstance(self.trigger, Command) else "event"

    @property
    def trigger_name(self) -> str:
        return self.trigger.label if isinstance(self.trigger, Command) else self.trigger


S, C = State, Command

# Stop is refused where the unit is already stopping/stopped or on the abort path (Clearing leads to
# Stopped anyway); Abort is accepted everywhere except on the abort path itself.
_STOP_SOURCES = tuple(s for s in State if s not in {S.STOPPED, S.STOPPING, S.ABORTING, S.ABORTED, S.CLEARING})
_ABORT_SOURCES = tuple(s for s in State if s not in {S.ABORTING, S.ABORTED})

#: The whole PackML state model. Hold from the suspend family is the 2015 optional extension
#: (OPC 30050 ``SuspendedToHolding`` etc.): an operator can hold a starved cell to intervene.
TRANSITIONS: tuple[Row, ...] = (
    # wait states -> acting states (operator commands)
    Row(S.STOPPED, C.RESET, S.RESETTING),
    Row(S.COMPLETE, C.RESET, S.RESETTING),
    Row(S.IDLE, C.START, S.STARTING),
    Row(S.EXECUTE, C.HOLD, S.HOLDING),
    Row(S.SUSPENDING, C.HOLD, S.HOLDING),
    Row(S.SUSPENDED, C.HOLD, S.HOLDING),
    Row(S.UNSUSPENDING, C.HOLD, S.HOLDING),
    Row(S.HELD, C.UNHOLD, S.UNHOLDING),
    Row(S.EXECUTE, C.SUSPEND, S.SUSPENDING),
    Row(S.SUSPENDED, C.UNSUSPEND, S.UNSUSPENDING),
    Row(S.ABORTED, C.CLEAR, S.CLEARING),
    Row(S.EXECUTE, C.COMPLETE, S.COMPLETING),
    *(Row(s, C.STOP, S.STOPPING) for s in _STOP_SOURCES),
    *(Row(s, C.ABORT, S.ABORTING) for s in _ABORT_SOURCES),
    # acting states complete
    Row(S.RESETTING, "SC", S.IDLE),
    Row(S.STARTING, "SC", S.EXECUTE),
    Row(S.HOLDING, "SC", S.HELD),
    Row(S.UNHOLDING, "SC", S.EXECUTE),
    Row(S.SUSPENDING, "SC", S.SUSPENDED),
    Row(S.UNSUSPENDING, "SC", S.EXECUTE),
    Row(S.COMPLETING, "SC", S.COMPLETE),
    Row(S.STOPPING, "SC", S.STOPPED),
    Row(S.ABORTING, "SC", S.ABORTED),
    Row(S.CLEARING, "SC", S.STOPPED),
    # machine-generated events
    Row(S.EXECUTE, "suspend", S.SUSPENDING),
    Row(S.SUSPENDED, "unsuspend", S.UNSUSPENDING),
    Row(S.EXECUTE, "hold", S.HOLDING),
    # an interlock (guard door) holds a starved or blocked cell as the operator's Hold does
    *(Row(s, "hold", S.HOLDING) for s in (S.SUSPENDING, S.SUSPENDED, S.UNSUSPENDING)),
    Row(S.EXECUTE, "complete", S.COMPLETING),
    *(Row(s, "abort", S.ABORTING) for s in _ABORT_SOURCES),
)


def settles_in(state: State) -> State:
    """The state the unit heads for: an acting state's state-complete destination, else ``state`` itself
    (PackTags ``StateRequested`` while ``StateChangeInProcess``)."""
    row = _lookup(state, "SC") if state in ACTING_STATES else None
    return row.dest if row is not None else state


#: Transitions into Execute that resume the remembered step instead of starting at the first one.
RESUME_SOURCES: frozenset[State] = frozenset({S.UNHOLDING, S.UNSUSPENDING})

_ALL = frozenset(State)
_SUSPEND_FAMILY = frozenset({S.SUSPENDING, S.SUSPENDED, S.UNSUSPENDING})
_COMPLETION = frozenset({S.COMPLETING, S.COMPLETE})
_RUNNING = frozenset({S.STARTING, S.EXECUTE, S.HOLDING, S.HELD, S.UNHOLDING})

#: States each unit mode may use; a transition is allowed in a mode iff both its ends are in the set.
#: Production: the full model. Maintenance: dry runs and jog cycles that may be held, but no
#: starved/blocked suspension and no lot completion (not production). Manual: no automatic execution at
#: all (devices are jogged from Idle/Stopped), so Start is refused.
MODE_STATES: dict[UnitMode, frozenset[State]] = {
    UnitMode.PRODUCTION: _ALL,
    UnitMode.MAINTENANCE: _ALL - _SUSPEND_FAMILY - _COMPLETION,
    UnitMode.MANUAL: _ALL - _SUSPEND_FAMILY - _COMPLETION - _RUNNING,
}

#: States in which the unit mode may change (the unit is at rest in every mode).
MODE_CHANGE_STATES: frozenset[State] = frozenset({S.STOPPED, S.IDLE, S.ABORTED})

DEFAULT_STEPS: tuple[str, ...] = ("feed", "flip", "identify", "pick", "inspect", "palletize")


class CommandRefused(Exception):
    """A command or event that the current state (or mode) does not accept; the state is unchanged."""

    def __init__(self, state: State, command: Command | str, reason: str) -> None:
        self.state = state
        self.command = command
        self.reason = reason
        super().__init__(reason)


def _lookup(state: State, trigger: Command | str) -> Row | None:
    for row in TRANSITIONS:
        if row.source == state and row.trigger == trigger:
            return row
    return None


def _trigger_label(trigger: Command | str) -> str:
    return trigger.label if isinstance(trigger, Command) else f"event {trigger}"


def format_table(mode: UnitMode | None = None) -> str:
    """The transition table as aligned text; with ``mode``, a column says whether the mode allows it."""
    head = ["source", "trigger", "kind", "dest"] + ([f"{mode.label}"] if mode else [])
    lines = [head]
    for row in TRANSITIONS:
        dest = row.dest.label + (
            " (last step)" if row.dest == S.EXECUTE and row.source in RESUME_SOURCES else ""
        )
        cells = [
            f"{row.source.value:>2} {row.source.label}",
            row.trigger_name,
            row.kind,
            f"{row.dest.value:>2} {dest}",
        ]
        if mode:
            ok = row.source in MODE_STATES[mode] and row.dest in MODE_STATES[mode]
            cells.append("yes" if ok else "no")
        lines.append(cells)
    widths = [max(len(r[i]) for r in lines) for i in range(len(head))]
    out = ["  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)).rstrip() for r in lines]
    out.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(out)


def to_mermaid(steps: Sequence[str] = DEFAULT_STEPS) -> str:
    """A ``stateDiagram-v2`` of the table, Execute drawn as a composite state with its steps."""
    lines = ["stateDiagram-v2", "    [*] --> Stopped", "    state Execute {"]
    lines.append(f"        [*] --> {steps[0]}")
    lines.extend(f"        {a} --> {b}" for a, b in zip(steps, steps[1:], strict=False))
    lines.append("    }")
    for row in TRANSITIONS:
        lines.append(f"    {row.source.label} --> {row.dest.label}: {row.trigger_name}")
    return "\n".join(lines) + "\n"


class _Model:
    """Bare model object for ``transitions``: no attributes that could shadow trigger names."""

    state: str


class PackMLMachine:
    """The cell's PackML unit state.

    ``steps`` are Execute's substates in workflow order (names without ``_``, which ``transitions``
    reads as a nesting separator). ``on_enter(state, step)`` runs after every entry into a state or an
    Execute step (``step`` is None outside Execute); it may itself fire the next event (e.g. ``SC``).
    ``clock()`` returns seconds.
    """

    def __init__(
        self,
        steps: Sequence[str] = DEFAULT_STEPS,
        mode: UnitMode = UnitMode.PRODUCTION,
        on_enter: Callable[[State, str | None], None] | None = None,
        clock: Callable[[], float] = time.monotonic,
        initial: State = State.STOPPED,
    ) -> None:
        steps = tuple(steps)
        if not steps:
            raise ValueError("Execute needs at least one step")
        for step in steps:
            if not step or "_" in step or not step.isidentifier():
                raise ValueError(f"step name {step!r} must be an identifier without '_'")
        if len(set(steps)) != len(steps):
            raise ValueError(f"duplicate step names in {steps}")
        if initial not in MODE_STATES[mode]:
            raise ValueError(f"{initial.label} is not a state of {mode.label} mode")
        self.steps = steps
        self._mode = mode
        self._on_enter = on_enter
        self._clock = clock
        self._listeners: list[Callable[[State, State, float, float], None]] = []
        self._last_step = steps[0]
        self._model = _Model()
        self._machine = self._build(initial)
        self._entered_at = self._mode_entered_at = self._segment_at = clock()
        self._state_times = {s: 0.0 for s in State}
        # per unit mode too (PackTags Admin.StateCumulativeTime[mode, state]); a segment ends at a state or mode change
        self._mode_state_times = {(m, s): 0.0 for m in UnitMode for s in State}
        self._log = log.bind(unit="cell")

    def _build(self, initial: State) -> HierarchicalMachine:
        states: list[object] = []
        for s in State:
            if s == S.EXECUTE:
                states.append({"name": s.label, "children": list(self.steps), "initial": self.steps[0]})
            else:
                states.append(s.label)
        machine = HierarchicalMachine(
            model=self._model, states=states, initial=initial.label, auto_transitions=False, send_event=False
        )
        for row in TRANSITIONS:
            trig = self._trigger_id(row.trigger)
            if row.dest == S.EXECUTE and row.source in RESUME_SOURCES:
                for step in self.steps:
                    machine.add_transition(
                        trig,
                        row.source.label,
                        f"Execute_{step}",
                        conditions=[lambda step=step: self._last_step == step],
                    )
            else:
                machine.add_transition(trig, row.source.label, row.dest.label)
        for step in self.steps:
            machine.add_transition(f"goto_{step}", S.EXECUTE.label, f"Execute_{step}")
        return machine

    @staticmethod
    def _trigger_id(trigger: Command | str) -> str:
        return f"cmd_{trigger.name.lower()}" if isinstance(trigger, Command) else f"evt_{trigger}"

    # --- what the unit is doing -------------------------------------------------------------------------

    @property
    def state(self) -> State:
        return State[self._model.state.split("_", 1)[0].upper()]

    @property
    def step(self) -> str | None:
        """Execute's current substate, None outside Execute."""
        parts = self._model.state.split("_", 1)
        return parts[1] if len(parts) == 2 else None

    @property
    def last_step(self) -> str:
        """The step Unhold/Unsuspend return to (the last step entered in Execute)."""
        return self._last_step

    @property
    def mode(self) -> UnitMode:
        return self._mode

    @property
    def state_entered_at(self) -> float:
        """Clock time (s) at which the current PackML state was entered."""
        return self._entered_at

    @property
    def state_times_s(self) -> dict[State, float]:
        """Cumulative time in each state (s), including the time so far in the current one."""
        times = dict(self._state_times)
        times[self.state] += self._clock() - self._entered_at
        return times

    @property
    def mode_entered_at(self) -> float:
        """Clock time (s) at which the current unit mode was entered."""
        return self._mode_entered_at

    @property
    def state_times_by_mode_s(self) -> dict[tuple[UnitMode, State], float]:
        """Cumulative time in each state per unit mode (s), including the time so far in the current one."""
        times = dict(self._mode_state_times)
        times[(self._mode, self.state)] += self._clock() - self._segment_at
        return times

    def add_listener(self, fn: Callable[[State, State, float, float], None]) -> None:
        """``fn(old_state, new_state, t, duration_s)`` on every PackML state change; ``t`` is the change
        time, ``duration_s`` the time spent in ``old_state``."""
        self._listeners.append(fn)

    def accepts(self, trigger: Command | str) -> bool:
        """True if ``trigger`` (command or event) would be performed now."""
        return self._refusal(trigger) is None

    def refusal(self, trigger: Command | str) -> str | None:
        """Why ``trigger`` would be refused now by the state and mode table (None: it would be performed)."""
        return self._refusal(trigger)

    def available_commands(self) -> list[Command]:
        return [c for c in Command if self.accepts(c)]

    # --- driving it -------------------------------------------------------------------------------------

    def command(self, cmd: Command) -> None:
        """Perform the operator command ``cmd`` or raise :class:`CommandRefused` (state unchanged)."""
        if not isinstance(cmd, Command):
            raise TypeError(f"command() takes a Command, got {cmd!r}; use event() for internal events")
        self._fire(cmd)

    def event(self, name: str) -> None:
        """Fire an internal event from :data:`EVENTS` or raise :class:`CommandRefused`."""
        if name not in EVENTS:
            raise ValueError(f"unknown event {name!r}; events are {', '.join(EVENTS)}")
        self._fire(name)

    def goto_step(self, step: str) -> None:
        """Move to Execute's substate ``step`` (re-entering the current step is allowed: a retry)."""
        if step not in self.steps:
            raise ValueError(f"unknown step {step!r}; steps are {', '.join(self.steps)}")
        if self.state != S.EXECUTE:
            raise CommandRefused(
                self.state, f"goto_{step}", f"step {step} needs Execute, the unit is in {self.state.label}"
            )
        old_state, old_step = self.state, self.step
        # A step change stays inside Execute: no PackML state is left or entered and steps have no callbacks,
        # so the substate is set directly (a full nested trigger costs ~0.2 ms, five times per part).
        self._machine.set_state(f"Execute_{step}", self._model)
        self._after(old_state, old_step)

    def set_mode(self, mode: UnitMode) -> None:
        """Change the unit mode; only at rest (Stopped, Idle, Aborted)."""
        if mode == self._mode:
            return
        if self.state not in MODE_CHANGE_STATES:
            allowed = ", ".join(s.label for s in sorted(MODE_CHANGE_STATES))
            raise CommandRefused(
                self.state,
                f"mode {mode.label}",
                f"unit mode can change only in {allowed}, not in {self.state.label}",
            )
        self._log.info("packml.mode", old=self._mode.label, new=mode.label, state=self.state.label)
        t = self._clock()
        self._mode_state_times[(self._mode, self.state)] += t - self._segment_at
        self._segment_at = self._mode_entered_at = t
        self._mode = mode

    # --- internals --------------------------------------------------------------------------------------

    def _refusal(self, trigger: Command | str) -> str | None:
        state = self.state
        name = _trigger_label(trigger)
        row = _lookup(state, trigger)
        if row is None:
            return f"{name} is not accepted in {state.label}"
        if row.dest not in MODE_STATES[self._mode]:
            return f"{name} is not accepted in {state.label} in {self._mode.label} mode ({row.dest.label} is not used in that mode)"
        return None

    def _fire(self, trigger: Command | str) -> None:
        reason = self._refusal(trigger)
        if reason is not None:
            self._log.info(
                "packml.refused", state=self.state.label, trigger=_trigger_label(trigger), reason=reason
            )
            raise CommandRefused(self.state, trigger, reason)
        old_state, old_step = self.state, self.step
        if not getattr(self._model, self._trigger_id(trigger))():
            raise RuntimeError(
                f"transition table and machine disagree on {trigger!r} from {self._model.state}"
            )
        self._after(old_state, old_step)

    def _after(self, old_state: State, old_step: str | None) -> None:
        new_state, new_step = self.state, self.step
        if new_step is not None:
            self._last_step = new_step
        if new_state != old_state:
            t = self._clock()
            duration_s = t - self._entered_at
            self._state_times[old_state] += duration_s
            self._mode_state_times[(self._mode, old_state)] += t - self._segment_at
            self._entered_at = self._segment_at = t
            self._log.info(
                "packml.state", old=old_state.label, new=new_state.label, step=new_step, duration_s=duration_s
            )
            for fn in list(self._listeners):
                fn(old_state, new_state, t, duration_s)
        elif new_step != old_step:
            self._log.debug("packml.step", old=old_step, new=new_step)
        if self._on_enter is not None:
            self._on_enter(new_state, new_step)
