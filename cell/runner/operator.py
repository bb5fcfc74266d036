"""The operator's actions on the physical state, checked against the table (cell.core.operator_actions) and
performed: by a running cell at its next safe point (:class:`OperatorDesk`), or by ``cell lot`` with no
controller holding the cell (:class:`TraceCell`), both through :func:`perform`, the one dispatch of the
table's rows, and the trace port."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace
from typing import TYPE_CHECKING, Any, Protocol

import structlog

from cell.core import operator_actions
from cell.core.workflow import Question
from cell.trace import TraceWriteFailed

if TYPE_CHECKING:
    from structlog.typing import FilteringBoundLogger

    from cell.core.packml import PackMLMachine
    from cell.core.workflow import Workflow
    from cell.runner.alarms import AlarmBook
    from cell.runner.settings import RunSettings
    from cell.trace import TracePort


class SimulatedOperator(Protocol):
    """The simulated operator some configs have (cell.sim.operator): each returns whether it did it."""

    def exchange_pallet(self) -> bool: ...

    def empty_bin(self) -> bool: ...

    def refill_hopper(self) -> bool: ...

    def answer(self, question: Question) -> bool | None: ...


class DeskRunner(Protocol):
    """What the operator's desk uses of the runner."""

    machine: PackMLMachine
    core: Workflow
    trace: TracePort
    settings: RunSettings  # replaced by a new speed
    alarm_book: AlarmBook
    operator: SimulatedOperator | None
    on_progress: Callable[[Any], None] | None  # told the runner itself
    speed_pending: bool

    @property
    def questions(self) -> list[Question]: ...

    @property
    def lot_started(self) -> bool: ...


class ActionCell(Protocol):
    """What an operator action changes besides the trace: a running cell's memory (:class:`RunnerCell`), or
    nothing but the trace when no controller holds the cell (:class:`TraceCell`, ``cell lot``). Each refuses
    (ValueError) what the cell's memory refuses."""

    @property
    def lot(self) -> str | None:
        """The lot an action's row belongs to (None: no lot running)."""
        ...

    def exchange_pallet(self) -> tuple[int | None, int, int]:
        """The pallet in place taken away: its id, rows and columns (the new one has the same size)."""
        ...

    def pallet_loaded(self, pallet_id: int) -> None: ...

    def bin_emptied(self) -> None: ...

    def hopper_refilled(self) -> None: ...

    def answered(self, part_id: str, there: bool) -> str:
        """The answer taken on the open question about ``part_id``; what the operator said, as a message."""
        ...

    def settled(self, part_id: str, there: bool, message: str) -> None:
        """After the trace has the answer: a washer not there is lost (alarm PART_LOST)."""
        ...

    def acknowledged(self, alarm_id: int, source: str) -> None: ...


def perform(
    name: str, args: tuple, *, cell: ActionCell, trace: TracePort, source: str, log: FilteringBoundLogger
) -> str:
    """Perform the table's action ``name`` (already checked) on ``cell`` and the trace: the one dispatch of the
    operator's words, whoever gave them. Returns what was done, one line; ValueError (the cell's memory) or
    TraceError (the trace) when refused."""
    if name == "pallet":
        old, rows, cols = cell.exchange_pallet()  # refuses while slots are unconfirmed
        new = trace.load_pallet(rows, cols)
        cell.pallet_loaded(new)
        record = operator_actions.BY_NAME["pallet"].record
        trace.operator_action(record, {"removed": old, "loaded": new}, source=source, lot_id=cell.lot)
        log.info("cell.pallet_exchanged", removed=old, loaded=new, source=source)
        return f"pallet {old} removed, pallet {new} in place"
    if name == "bin":
        cell.bin_emptied()
        trace.empty_reject_bin(source=source)
        log.info("cell.bin_emptied", source=source)
        return "reject bin emptied"
    if name == "hopper":
        cell.hopper_refilled()
        trace.operator_action(operator_actions.BY_NAME["hopper"].record, None, source=source, lot_id=cell.lot)
        return "hopper refilled"
    if name == "answer":
        part_id, there = args
        message = cell.answered(part_id, there)
        trace.answer_uncertain(part_id, there, source=source)
        cell.settled(part_id, there, message)
        log.info("cell.answered", part=part_id, there=there, source=source)
        return f"{part_id}: {'there' if there else 'gone (traced lost)'}"
    if name == "ack":
        (alarm_id,) = args
        cell.acknowledged(alarm_id, source)
        record = operator_actions.BY_NAME["ack"].record
        trace.operator_action(record, {"alarm_id": alarm_id}, source=source, lot_id=cell.lot)
        return f"alarm {alarm_id} acknowledged"
    raise ValueError(f"{name}: not performed on the physical cell")  # ``slot`` is an answer by then


class RunnerCell:
    """A running cell's memory as the actions change it: the runner's core, its settings and alarm book."""

    def __init__(self, runner: DeskRunner) -> None:
        self.runner = runner

    @property
    def lot(self) -> str | None:
        return self.runner.settings.lot_id if self.runner.lot_started else None

    def exchange_pallet(self) -> tuple[int | None, int, int]:
        old = self.runner.core.memory.pallet.pallet_id
        self.runner.core.pallet_exchanged(old + 1)  # refuses while slots are unconfirmed
        return old, self.runner.settings.pallet_rows, self.runner.settings.pallet_cols

    def pallet_loaded(self, pallet_id: int) -> None:
        self.runner.core.memory.pallet.pallet_id = pallet_id

    def bin_emptied(self) -> None:
        self.runner.core.bin_emptied()

    def hopper_refilled(self) -> None:
        self.runner.core.refilled()

    def answered(self, part_id: str, there: bool) -> str:
        q = next((q for q in self.runner.core.questions if q.part_id == part_id), None)
        if q is None:
            raise ValueError(f"no open question about part {part_id}")
        return self.runner.core.answer(q, there).message

    def settled(self, part_id: str, there: bool, message: str) -> None:
        book = self.runner.alarm_book
        if not there:
            book.alarm("PART_LOST", "fault", message)
        if book.active_alarm_id and book.active_alarm_id[0] in ("PLACE_UNCONFIRMED", "REJECT_UNCONFIRMED"):
            book.clear()

    def acknowledged(self, alarm_id: int, source: str) -> None:
        self.runner.alarm_book.acknowledged[alarm_id] = source


class TraceCell:
    """The cell with no controller holding it (``cell lot``): the trace is its only memory, and the trace
    refuses what the memory would (a pallet exchange or an emptied bin while something is unconfirmed, an
    answer to no question)."""

    lot = None

    def __init__(self, trace: TracePort) -> None:
        self.trace = trace

    def exchange_pallet(self) -> tuple[int | None, int, int]:
        ps = self.trace.physical_state()
        return ps.pallet_id, ps.pallet_rows or 1, ps.pallet_cols or 1

    # No memory besides the trace: what these change is the trace's rows, which perform() writes.
    def pallet_loaded(self, pallet_id: int) -> None:
        return None

    def bin_emptied(self) -> None:
        return None  # the trace refuses an emptied bin while a reject is unconfirmed

    def hopper_refilled(self) -> None:
        return None

    def answered(self, part_id: str, there: bool) -> str:
        return f"operator: {part_id} is gone"

    def settled(self, part_id: str, there: bool, message: str) -> None:
        if not there:
            lot = self.trace.part(part_id).lot_id
            self.trace.raise_alarm(lot, "PART_LOST", "fault", message, part_id=part_id)

    def acknowledged(self, alarm_id: int, source: str) -> None:
        raise ValueError("ack: an alarm is acknowledged on a running cell")


def perform_offline(name: str, args: tuple, trace: TracePort) -> str:
    """The action ``name`` given with ``cell lot`` (source ``cli``), checked against the table and performed on
    the trace alone; the caller holds the cell (:func:`cell.cell_lock.offline_action`)."""
    operator_actions.lookup(name).check("cli", args)
    return perform(
        name, args, cell=TraceCell(trace), trace=trace, source="cli", log=structlog.get_logger("cell.lot")
    )


class OperatorDesk:
    """The operator's actions (pallet exchanged, bin emptied, hopper refilled, answers, acknowledgements):
    checked against the table when asked, performed at the runner's next safe point; the simulated operator's too."""

    def __init__(self, runner: DeskRunner, log: FilteringBoundLogger) -> None:
        self.runner = runner  # this part uses only what its Protocol above lists
        self.cell = RunnerCell(runner)  # what the actions change besides the trace
        self._log = log
        self._events: list[tuple[str, tuple, str]] = []

    def action(self, name: str, *args, source: str = "console") -> None:
        """The operator's action ``name`` with its arguments (:mod:`cell.core.operator_actions`), checked against
        the table now and performed at the next safe point. Raises ValueError when refused (a channel not
        allowed it, wrong arguments; ``slot`` with no open slot question)."""
        action = operator_actions.lookup(name)
        action.check(source, args, self.runner.machine.state)
        if name == "slot":  # the console's short form: the first open question about a slot
            slots = [q for q in self.runner.questions if q.where == "slot"]
            if not slots:
                raise ValueError("no slot question is open")
            name, args = "answer", (slots[0].part_id, args[0])
        self._events.append((name, args, source))

    def perform_queued(self) -> None:
        events, self._events = self._events, []
        if events:
            try:
                self.runner.trace.flush()  # the trace takes writes: else the events wait, none is half-done
            except TraceWriteFailed as exc:
                self._events = events + self._events
                self.runner.alarm_book.trace_fault(exc)
                return
        for kind, args, source in events:
            try:
                self._perform(kind, args, source)
            except ValueError as exc:
                self._log.warning("cell.operator_refused", action=kind, source=source, reason=str(exc))
                print(f"refused: {exc}")
        if events and self.runner.on_progress:
            self.runner.on_progress(self.runner)  # the pallet, bin or an answer changed what the screens show

    def _perform(self, kind: str, args: tuple, source: str) -> None:
        """Perform one queued action (its row of the table says what it changes), or the line's speed."""
        if kind == "speed":
            self._speed_set(*args, source=source)
        else:
            perform(kind, args, cell=self.cell, trace=self.runner.trace, source=source, log=self._log)

    def queue_speed(self, speed_pct: int, source: str) -> None:
        """The line's MachSpeed as a robot speed, performed at the next safe point (not an operator action)."""
        self._events.append(("speed", (speed_pct,), source))

    def _speed_set(self, speed_pct: int, *, source: str) -> None:
        r = self.runner
        r.settings = replace(r.settings, speed_pct=speed_pct)
        r.speed_pending = True
        r.trace.operator_action("speed_set", {"speed_pct": speed_pct}, source=source, lot_id=self.cell.lot)
        self._log.info("cell.speed_set", speed_pct=speed_pct, source=source)

    def ask(self, q: Question) -> None:
        if self.runner.operator is not None:
            there = self.runner.operator.answer(q)
            if there is not None:
                self.action("answer", q.part_id, there, source="sim-operator")

    def clear_blocked(self) -> None:
        """The simulated operator, where the config has one, clears what blocks the cell."""
        code = self.runner.alarm_book.active_alarm
        if code == "PALLET_FULL":
            if self.runner.operator is not None and self.runner.operator.exchange_pallet():
                self.action("pallet", source="sim-operator")
        elif (
            code == "REJECT_BIN_FULL"
            and self.runner.operator is not None
            and self.runner.operator.empty_bin()
        ):
            self.action("bin", source="sim-operator")
