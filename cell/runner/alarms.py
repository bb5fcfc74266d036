"""The alarm book: the runner's alarms raised, cleared and traced, interlock and plant-link alarms, trace faults."""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, Protocol

from adapters.errors import DeviceError
from cell.core.alarm_actions import device_alarm_code
from cell.interlock_monitor import InterlockOpen
from cell.trace import TraceWriteFailed

if TYPE_CHECKING:
    from structlog.typing import FilteringBoundLogger

    from cell.core.packml import PackMLMachine
    from cell.core.workflow import InFlight, Workflow
    from cell.runner.settings import RunSettings
    from cell.trace import TracePort


class BookRunner(Protocol):
    """What the alarm book uses of the runner."""

    machine: PackMLMachine
    core: Workflow
    trace: TracePort
    settings: RunSettings
    on_progress: Callable[[Any], None] | None  # told the runner itself
    reconcile_pending: bool  # set when a storage fault left an intent open

    @property
    def in_flight(self) -> InFlight | None: ...

    @property
    def lot_started(self) -> bool: ...


class AlarmBook:
    """The runner's alarms: the active one, every one raised (for the screens), acknowledgements, the plant
    links' warnings and a trace storage fault not yet traced."""

    def __init__(self, runner: BookRunner, log: FilteringBoundLogger) -> None:
        self.runner = runner  # this part uses only what its Protocol above lists
        self._log = log
        self._active_alarm: tuple[str, int] | None = None
        self._trace_failed: tuple[TraceWriteFailed, float] | None = None  # a storage fault not yet traced
        self._trace_retry_at = -1.0  # monotonic time of the last try to trace it (retry_trace_fault)
        self.alarms: list[tuple[str, str]] = []
        self.acknowledged: dict[int, str] = {}  # alarm id -> who acknowledged it
        # open warnings of the plant links (MQTT_BEHIND): code -> alarm id
        self.link_alarms: dict[str, int] = {}

    @property
    def trace_failed(self) -> tuple[TraceWriteFailed, float] | None:
        """A storage fault not yet traced (its error, when it began)."""
        return self._trace_failed

    @property
    def active_alarm(self) -> str | None:
        return self._active_alarm[0] if self._active_alarm else None

    @property
    def active_alarm_id(self) -> tuple[str, int] | None:
        """(code, trace alarm id) of the runner's own active alarm (interlock alarms: ``interlocks``)."""
        return self._active_alarm

    def trace_fault(self, exc: TraceWriteFailed) -> None:
        """The trace's storage refused a write: no motion without its intent on disk, so the unit holds. The
        alarm is shown now and traced once the trace takes writes again (:meth:`trace_recovered`)."""
        first = self._trace_failed is None
        self._trace_failed = (exc, self._trace_failed[1] if self._trace_failed else time.time())
        if first:
            self.alarms.append(("TRACE_WRITE_FAILED", str(exc)))
            self._active_alarm = ("TRACE_WRITE_FAILED", 0)  # 0: not in the trace yet
            self._log.warning("cell.alarm", code="TRACE_WRITE_FAILED", category="fault", message=str(exc))
            print(f"alarm TRACE_WRITE_FAILED: {exc}", file=sys.stderr, flush=True)
        if self.runner.machine.accepts("hold"):
            self.runner.machine.event("hold")
        if self.runner.on_progress:
            self.runner.on_progress(self.runner)

    def retry_trace_fault(self, *, now: bool = False) -> bool:
        """A storage fault not traced yet is traced if the trace takes writes again (True: none left). Tried
        at most once a second (``now``: at once, as the lot's end does)."""
        if self._trace_failed is None:
            return True
        t = time.monotonic()
        if not now and t - self._trace_retry_at < 1.0:
            return False
        self._trace_retry_at = t
        try:
            self.trace_recovered()
        except TraceWriteFailed as exc:
            self.trace_fault(exc)  # still refused: kept for the next try (the alarm is not printed again)
            return False
        return True

    def trace_recovered(self) -> None:
        """After Unhold: the kept writes are committed (else TraceWriteFailed again, and the unit holds again),
        the alarm is traced, and an intent a fault left open is reconciled before anything moves."""
        exc, t_fault = self._trace_failed
        ps = self.runner.trace.physical_state()  # waits until the kept writes are committed
        lot = self.runner.settings.lot_id if self.runner.lot_started else None
        alarm_id = self.runner.trace.raise_alarm(lot, "TRACE_WRITE_FAILED", "fault", str(exc), t=t_fault)
        self.runner.trace.clear_alarm(alarm_id)
        self._trace_failed = None
        if self._active_alarm is not None and self._active_alarm[0] == "TRACE_WRITE_FAILED":
            self._active_alarm = None
        if ps.open_intent is not None:
            self.runner.reconcile_pending = True
        self._log.info("cell.trace_recovered", open_intent=ps.open_intent is not None)

    def alarm(self, code: str, category: str, message: str) -> None:
        self.alarms.append((code, message))
        part = (
            self.runner.core.in_flight.part_id
            if self.runner.core.in_flight and self.runner.core.in_flight.held
            else None
        )
        lot = (
            self.runner.settings.lot_id if self.runner.lot_started else None
        )  # a fault before Start belongs to no lot
        alarm_id = self.runner.trace.raise_alarm(
            lot, code=code, category=category, message=message, part_id=part
        )
        self._active_alarm = (code, alarm_id)
        self._log.warning("cell.alarm", code=code, category=category, message=message)
        if self.runner.on_progress:
            self.runner.on_progress(self.runner)

    def recovered(self, exc: DeviceError) -> None:
        """A device error the step got past by trying again: traced as a warning alarm (raised and cleared),
        so a device that fails now and then is seen, not hidden by the retry. A motion an open interlock
        refused is not a device error: the interlock raised its own alarm."""
        if isinstance(exc, InterlockOpen):
            return
        self.alarm(device_alarm_code(exc.kind, exc.code), "warning", f"{exc} (recovered by a retry)")
        self.clear()

    def interlock_alarm(self, code: str, category: str, message: str, t_wall_s: float) -> int:
        self.alarms.append((code, message))
        part = self.runner.in_flight.part_id if self.runner.in_flight else None
        lot = self.runner.settings.lot_id if self.runner.lot_started else None
        self._log.warning("cell.alarm", code=code, category=category, message=message)
        alarm_id = self.runner.trace.raise_alarm(
            lot, code=code, category=category, message=message, part_id=part, t=t_wall_s
        )
        if self.runner.on_progress:
            self.runner.on_progress(self.runner)
        return alarm_id

    def link_alarm(self, code: str, message: str | None) -> None:
        """A plant link behind (``message`` says how) or caught up (None): a warning alarm, traced and shown,
        that stops nothing. Called in the runner's loop."""
        if message is not None and code not in self.link_alarms:
            self.link_alarms[code] = self.interlock_alarm(code, "warning", message, time.time())
        elif message is None and code in self.link_alarms:
            self.runner.trace.clear_alarm(self.link_alarms.pop(code))
            if self.runner.on_progress:
                self.runner.on_progress(self.runner)

    def clear_id(self, alarm_id: int) -> None:
        self.runner.trace.clear_alarm(alarm_id)

    def clear(self) -> None:
        if self._active_alarm is not None:
            if self._active_alarm[1]:  # 0: an alarm the trace could not take (TRACE_WRITE_FAILED)
                self.runner.trace.clear_alarm(self._active_alarm[1])
            self._active_alarm = None
