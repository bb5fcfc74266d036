"""Interlocks as data: which input guards the cell, what PackML does when it opens, and the pure decisions.

No I/O here (no asyncio, no adapters): the monitor (``cell.interlock_monitor``) reads the inputs and hands a
:class:`Snapshot` to these functions; a runner asks them what to do.

* :data:`SOURCES` -- every input an interlock can read and the value that means "safe" (closed).
* :class:`InterlockRow` / :data:`DEFAULT_TABLE` -- the reaction table (the config's ``interlocks.rows``).
* :func:`evaluate` -- the open interlocks of a snapshot, as :class:`Trip` values (level, not edge).
* :func:`motion_refusal` / :func:`may_move` -- whether a motion command may be sent now.
* :func:`command_refusal` -- whether an operator command is refused while an interlock is open.
* :func:`respond` -- the PackML event and the alarms for the open interlocks in a given state.
"""

from __future__ import annotations

import enum
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field

from adapters.errors import DeviceError
from adapters.protocols import MOTION_STOPPED
from cell.core.packml import TRANSITIONS, Command, State


class Reaction(enum.StrEnum):
    """The PackML event an open interlock fires."""

    HOLD = "hold"
    ABORT = "abort"


@dataclass(frozen=True)
class Source:
    """One monitored input: ``group`` says which read delivers it (``io``: ``CellIO.read_inputs()``,
    ``robot``: ``Robot.state()``), ``safe`` is the value with which the interlock is closed."""

    name: str
    group: str
    field: str
    safe: bool
    meaning: str


#: Every input an interlock row may read, keyed by the name used in the config (``input: io.door_closed``).
SOURCES: Mapping[str, Source] = {
    s.name: s
    for s in (
        Source("io.door_closed", "io", "door_closed", True, "guard door switch (Modbus input)"),
        Source("io.estop_ok", "io", "estop_ok", True, "E-stop chain closed (Modbus input)"),
        Source("robot.estop", "robot", "estop", False, "robot controller reports E-stop"),
        Source("robot.power_on", "robot", "power_on", True, "robot high power on"),
    )
}
GROUPS: tuple[str, ...] = ("io", "robot")

#: Operator commands that lead to motion; by default each is refused while any interlock is open.
MOTION_LEADING_COMMANDS: tuple[Command, ...] = (
    Command.RESET,
    Command.START,
    Command.UNHOLD,
    Command.UNSUSPEND,
    Command.CLEAR,
)

#: Device methods that move something (the motion guard checks the interlocks before each of them).
MOTION_METHODS: Mapping[str, frozenset[str]] = {
    "robot": frozenset({"move_to", "approach", "depart", "move_rel_world", "gripper"}),
    "feeder": frozenset({"run", "init", "reset"}),
}


#: The oldest reading of a group the guard accepts immediately before a motion command is written (None: one
#: poll period). The I/O inputs (door, E-stop chain) are re-read before every motion: a reading one poll period
#: old let a motion start ~90 ms after the door opened. The robot's own E-stop and power need no re-read: the
#: controller refuses a motion itself while they are off (E_ESTOP / E_POWER_OFF), which the table maps to its row.
MOTION_READ_MAX_AGE_S: Mapping[str, float | None] = {"io": 0.005, "robot": None}

#: The fault code of a robot motion that the interlocks halted (the robot's ``halt()`` when one opened).
STOPPED_CODE = MOTION_STOPPED


@dataclass(frozen=True)
class InterlockRow:
    """One interlock. ``fault_codes``: device fault codes that mean this interlock opened (a robot motion
    answered ``E_ESTOP`` is the E-stop, not a device fault)."""

    name: str
    input: str
    reaction: Reaction
    alarm: str
    remedy: str
    blocks: tuple[Command, ...] = MOTION_LEADING_COMMANDS
    fault_codes: tuple[str, ...] = ()
    implied_by: tuple[str, ...] = ()  # interlocks whose opening explains this one (no second alarm)

    def __post_init__(self) -> None:
        if self.input not in SOURCES:
            raise ValueError(f"interlock {self.name}: unknown input {self.input!r} ({', '.join(SOURCES)})")

    @property
    def source(self) -> Source:
        return SOURCES[self.input]


DEFAULT_TABLE: tuple[InterlockRow, ...] = (
    InterlockRow(
        "estop",
        "io.estop_ok",
        Reaction.ABORT,
        "ESTOP",
        "release the E-stop, then Clear, Reset and Start",
    ),
    InterlockRow(
        "robot_estop",
        "robot.estop",
        Reaction.ABORT,
        "ESTOP",
        "release the E-stop at the robot controller, then Clear, Reset and Start",
        fault_codes=("E_ESTOP",),
    ),
    InterlockRow(
        "robot_power",
        "robot.power_on",
        Reaction.ABORT,
        "ROBOT_POWER_OFF",
        "enable robot high power, then Clear, Reset and Start",
        fault_codes=("E_POWER_OFF",),
        implied_by=("estop", "robot_estop"),  # an E-stop drops high power
    ),
    InterlockRow("door", "io.door_closed", Reaction.HOLD, "DOOR_OPEN", "close the guard door, then Unhold"),
)
DEFAULT_POLL_PERIOD_S = 0.1


@dataclass(frozen=True)
class InterlockSettings:
    """The config's ``interlocks`` section in the form the monitor and runner take."""

    table: tuple[InterlockRow, ...] = DEFAULT_TABLE
    poll_period_s: float = DEFAULT_POLL_PERIOD_S

    def groups(self) -> tuple[str, ...]:
        """The reads the table needs (a table without robot rows never polls the robot)."""
        used = {row.source.group for row in self.table}
        return tuple(g for g in GROUPS if g in used)


@dataclass(frozen=True)
class Snapshot:
    """The latest value of every source (None: never read, or the device could not tell) and, per group,
    the monotonic time (s) of the read that delivered it."""

    values: Mapping[str, bool | None] = field(default_factory=dict)
    read_at_s: Mapping[str, float] = field(default_factory=dict)

    def age_s(self, group: str, now_s: float) -> float:
        t = self.read_at_s.get(group)
        return float("inf") if t is None else now_s - t

    def stale_groups(
        self, groups: Iterable[str], now_s: float, max_age_s: float | Mapping[str, float]
    ) -> tuple[str, ...]:
        """The groups read longer ago than ``max_age_s`` (one age for all, or one per group)."""
        groups = tuple(groups)
        ages = max_age_s if isinstance(max_age_s, Mapping) else dict.fromkeys(groups, max_age_s)
        return tuple(g for g in groups if self.age_s(g, now_s) > ages[g])

    def with_group(self, group: str, values: Mapping[str, bool | None], t_s: float) -> Snapshot:
        return Snapshot({**self.values, **values}, {**self.read_at_s, group: t_s})


def io_values(inputs) -> dict[str, bool | None]:
    """Source values of an ``IOInputs``."""
    return {n: bool(getattr(inputs, s.field)) for n, s in SOURCES.items() if s.group == "io"}


def robot_values(state) -> dict[str, bool | None]:
    """Source values of a ``RobotState``; a state the robot could not tell (``known`` False, or a field it
    did not report, ``None``) is unknown."""
    known = bool(getattr(state, "known", False))

    def value(field: str) -> bool | None:
        v = getattr(state, field, None)
        return None if not known or v is None else bool(v)

    return {n: value(s.field) for n, s in SOURCES.items() if s.group == "robot"}


@dataclass(frozen=True)
class Trip:
    """An open interlock: its row and the value read (None: unknown, which counts as open)."""

    row: InterlockRow
    value: bool | None

    @property
    def name(self) -> str:
        return self.row.name

    @property
    def alarm(self) -> str:
        return self.row.alarm

    @property
    def reaction(self) -> Reaction:
        return self.row.reaction

    @property
    def message(self) -> str:
        read = "unknown" if self.value is None else str(self.value).lower()
        codes = "".join(f", {c}" for c in self.row.fault_codes)  # the device's own code for this interlock
        return f"interlock {self.row.name} open ({self.row.input} = {read}{codes}): {self.row.remedy}"


def evaluate(snapshot: Snapshot, table: Sequence[InterlockRow]) -> list[Trip]:
    """The open interlocks of ``snapshot`` in table order. A source never read is not reported here (the
    monitor reads every source before the first motion); one the device could not tell is."""
    trips = []
    for row in table:
        if row.input not in snapshot.values:
            continue
        value = snapshot.values[row.input]
        if value is None or value != row.source.safe:
            trips.append(Trip(row, value))
    return trips


def motion_refusal(snapshot: Snapshot, table: Sequence[InterlockRow]) -> str | None:
    """Why no motion may be sent now (every input the table reads must be known and safe), or None."""
    missing = [row.input for row in table if row.input not in snapshot.values]
    if missing:
        return f"interlock inputs not read yet: {', '.join(dict.fromkeys(missing))}"
    trips = evaluate(snapshot, table)
    return "; ".join(t.message for t in trips) if trips else None


def may_move(snapshot: Snapshot, table: Sequence[InterlockRow]) -> bool:
    return motion_refusal(snapshot, table) is None


def command_refusal(command: Command, trips: Sequence[Trip]) -> str | None:
    """Why ``command`` is refused while ``trips`` are open (e.g. Unhold with the door open), or None."""
    blocking = [t for t in trips if command in t.row.blocks]
    if not blocking:
        return None
    return f"{command.label} refused: " + "; ".join(t.message for t in blocking)


def _sources_of(event: str) -> frozenset[State]:
    return frozenset(row.source for row in TRANSITIONS if row.trigger == event)


#: Where the machine takes each reaction's event (from the PackML table itself).
EVENT_SOURCES: Mapping[Reaction, frozenset[State]] = {r: _sources_of(r.value) for r in Reaction}
#: States in which nothing moves: an open door there needs no reaction (the operator may open it to intervene);
#: the commands that would move are refused instead (``blocks``).
AT_REST: frozenset[State] = frozenset(
    {State.IDLE, State.STOPPED, State.COMPLETE, State.HELD, State.HOLDING, State.ABORTED, State.ABORTING}
)
#: Acting states without motion: the next motion (in Execute) is refused and reacts there.
NO_MOTION_ACTING: frozenset[State] = frozenset({State.STARTING, State.UNHOLDING})


@dataclass(frozen=True)
class Response:
    """What a runner does for the open interlocks in a state: fire ``event`` (None: nothing) and raise an
    alarm for each of ``alarms``."""

    event: str | None
    alarms: tuple[Trip, ...]


def respond(trips: Sequence[Trip], state: State) -> Response:
    """The PackML reaction to the open interlocks ``trips`` in ``state``.

    An abort row aborts wherever Abort is accepted and always alarms. A hold row holds where the machine
    holds (Execute, the suspend family); in an acting state that moves but cannot hold (Resetting, Clearing,
    Stopping, Completing) it aborts, so nothing half-done is reported complete; at rest it does nothing.
    """
    aborts = [t for t in trips if t.reaction is Reaction.ABORT]
    holds = [t for t in trips if t.reaction is Reaction.HOLD]
    if aborts:
        event = "abort" if state in EVENT_SOURCES[Reaction.ABORT] else None
        return Response(event, _alarms(trips, aborts + (holds if state not in AT_REST else [])))
    if not holds or state in AT_REST or state in NO_MOTION_ACTING:
        return Response(None, ())
    if state in EVENT_SOURCES[Reaction.HOLD]:
        return Response("hold", _alarms(trips, holds))
    return Response("abort", _alarms(trips, holds))


def _alarms(all_open: Sequence[Trip], candidates: Sequence[Trip]) -> tuple[Trip, ...]:
    """One alarm per code, none for an interlock that another open one explains (E-stop drops power)."""
    open_names = {t.name for t in all_open}
    out: dict[str, Trip] = {}
    for t in candidates:
        if not open_names.intersection(t.row.implied_by):
            out.setdefault(t.alarm, t)
    return tuple(out.values())


def motion_read_ages(settings: InterlockSettings) -> dict[str, float]:
    """Per group, the oldest reading the guard accepts before a motion (:data:`MOTION_READ_MAX_AGE_S`)."""
    return {
        g: settings.poll_period_s if MOTION_READ_MAX_AGE_S.get(g) is None else MOTION_READ_MAX_AGE_S[g]
        for g in settings.groups()
    }


def trip_for_fault(exc: DeviceError, table: Sequence[InterlockRow]) -> InterlockRow | None:
    """The interlock a device fault stands for (a motion answered ``E_ESTOP``), or None."""
    for row in table:
        if exc.code is not None and exc.code in row.fault_codes:
            return row
    return None


class InterlockOpen(DeviceError):
    """A motion command refused before sending because an interlock is open; nothing went on the wire."""

    kind = "interlock_open"

    def __init__(self, device: str, command: str, trips: Sequence[Trip], detail: str | None = None) -> None:
        self.command = command
        self.trips = tuple(trips)
        names = ", ".join(t.name for t in self.trips) or "interlock"
        super().__init__(
            device,
            f"{command} refused, nothing sent: {detail or '; '.join(t.message for t in self.trips)}",
            code=names,
        )


def format_table(settings: InterlockSettings) -> str:
    """The interlock table as aligned text (``cell packml table``)."""
    head = ["interlock", "input", "safe", "reaction", "alarm", "refuses", "remedy"]
    rows = [head]
    for r in settings.table:
        rows.append(
            [
                r.name,
                r.input,
                str(r.source.safe).lower(),
                f"{r.reaction.value} ({_event_target(r.reaction)})",
                r.alarm,
                ",".join(c.label for c in r.blocks) or "-",
                r.remedy,
            ]
        )
    widths = [max(len(row[i]) for row in rows) for i in range(len(head))]
    out = ["  ".join(c.ljust(w) for c, w in zip(row, widths, strict=True)).rstrip() for row in rows]
    out.insert(1, "  ".join("-" * w for w in widths))
    period_ms = round(settings.poll_period_s * 1000)
    fresh_ms = round(MOTION_READ_MAX_AGE_S["io"] * 1000)
    head_line = (
        f"Interlocks (inputs polled every {period_ms} ms; the I/O inputs re-read within {fresh_ms} ms before"
        " every motion; a motion in progress stopped when one opens):"
    )
    return head_line + "\n" + "\n".join(out)


def _event_target(reaction: Reaction) -> str:
    return "Holding -> Held" if reaction is Reaction.HOLD else "Aborting -> Aborted"
