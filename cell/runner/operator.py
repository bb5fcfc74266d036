"""The operator's actions on the physical state, checked against the table (cell.core.operator_actions) and performed at a safe point."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace
from typing import TYPE_CHECKING, Any, Protocol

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


class OperatorDesk:
    """The operator's actions (pallet exchanged, bin emptied, hopper refilled, answers, acknowledgements):
    checked against the table when asked, performed at the runner's next safe point; the simulated operator's too."""

    def __init__(self, runner: DeskRunner, log: FilteringBoundLogger) -> None:
        self.runner = runner  # this part uses only what its Protocol above lists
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
        """Perform one queued action of the table (its row says what it changes)."""
        perform = {
            "pallet": self._pallet_exchanged,
            "bin": self._bin_emptied,
            "hopper": self._hopper_refilled,
            "ack": self._acknowledged,
            "answer": self._answered,
            "speed": self._speed_set,
        }[kind]
        perform(*args, source=source, lot=self.runner.settings.lot_id if self.runner.lot_started else None)

    def queue_speed(self, speed_pct: int, source: str) -> None:
        """The line's MachSpeed as a robot speed, performed at the next safe point (not an operator action)."""
        self._events.append(("speed", (speed_pct,), source))

    def _speed_set(self, speed_pct: int, *, source: str, lot: str | None) -> None:
        r = self.runner
        r.settings = replace(r.settings, speed_pct=speed_pct)
        r.speed_pending = True
        r.trace.operator_action("speed_set", {"speed_pct": speed_pct}, source=source, lot_id=lot)
        self._log.info("cell.speed_set", speed_pct=speed_pct, source=source)

    def _pallet_exchanged(self, *, source: str, lot: str | None) -> None:
        old = self.runner.core.memory.pallet.pallet_id
        self.runner.core.pallet_exchanged(old + 1)  # refuses while slots are unconfirmed
        new = self.runner.trace.load_pallet(
            self.runner.settings.pallet_rows, self.runner.settings.pallet_cols
        )
        self.runner.core.memory.pallet.pallet_id = new
        record = operator_actions.BY_NAME["pallet"].record
        self.runner.trace.operator_action(record, {"removed": old, "loaded": new}, source=source, lot_id=lot)
        self._log.info("cell.pallet_exchanged", removed=old, loaded=new, source=source)

    def _bin_emptied(self, *, source: str, lot: str | None) -> None:
        self.runner.core.bin_emptied()
        self.runner.trace.empty_reject_bin(source=source)
        self._log.info("cell.bin_emptied", source=source)

    def _hopper_refilled(self, *, source: str, lot: str | None) -> None:
        self.runner.core.refilled()
        self.runner.trace.operator_action(
            operator_actions.BY_NAME["hopper"].record, None, source=source, lot_id=lot
        )

    def _acknowledged(self, alarm_id: int, *, source: str, lot: str | None) -> None:
        self.runner.alarm_book.acknowledged[alarm_id] = source
        record = operator_actions.BY_NAME["ack"].record
        self.runner.trace.operator_action(record, {"alarm_id": alarm_id}, source=source, lot_id=lot)

    def _answered(self, part_id: str, there: bool, *, source: str, lot: str | None) -> None:
        q = next((q for q in self.runner.core.questions if q.part_id == part_id), None)
        if q is None:
            raise ValueError(f"no open question about part {part_id}")
        finding = self.runner.core.answer(q, there)
        self.runner.trace.answer_uncertain(part_id, there, source=source)
        if not there:
            self.runner.alarm_book.alarm("PART_LOST", "fault", finding.message)
        self._log.info("cell.answered", part=part_id, there=there, source=source)
        if self.runner.alarm_book.active_alarm_id and self.runner.alarm_book.active_alarm_id[0] in (
            "PLACE_UNCONFIRMED",
            "REJECT_UNCONFIRMED",
        ):
            self.runner.alarm_book.clear()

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
