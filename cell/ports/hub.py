"""The one place the operator's screens and the line PLC meet the runner.

:class:`Hub` is told by the runner whenever something it shows changes (it chains the controller's
``on_progress`` callback, which the runner calls on every state change, alarm, finished part and operator
action) and wakes whoever waits in :meth:`Hub.wait`: the HMI's server-sent events, the OPC UA and the Modbus
servers. Nothing polls the trace DB.

Every command from any of them goes through :meth:`Hub.command`, i.e. the runner's own safe-point queue
(``CellController.send``) with the source named, so the PackML state table and the interlocks decide alike
for the console, the HMI and the PLC. A PLC's production order (fields staged by :meth:`Hub.stage_order`, then
its Start, :meth:`Hub.start_order`) goes to a served cell's order desk (``cell.packtags.plc_orders``).
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections.abc import Awaitable, Callable, Mapping
from typing import TYPE_CHECKING, Protocol

import structlog

from cell.core.packml import Command, CommandRefused, UnitMode
from cell.ports.alarm_history import AlarmHistory
from cell.ports.snapshot import PackTags, active_alarms, snapshot

if TYPE_CHECKING:
    from cell.orders import OrderOutcome
    from cell.recipe_offer import Offer

log = structlog.get_logger("cell.packtags")


async def cancel_tasks(follower: asyncio.Task | None, pending: set[asyncio.Task]) -> None:
    """Stop a server's snapshot follower and the command tasks it still has in flight (every PackTags server
    stops the same way)."""
    if follower is not None:
        follower.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await follower
    for t in list(pending):
        t.cancel()


class PlcOrderDesk(Protocol):
    """What the hub and the PLC's servers ask of a served cell's way from the PLC to its order desk
    (:class:`cell.packtags.plc_orders.PlcOrders`: the hub is below the PLC's servers, so it names no more)."""

    def stage(self, source: str, values: Mapping[str, float]) -> None: ...

    def has_staged(self, source: str) -> bool: ...

    def current_offer(self) -> Offer: ...

    def start(self, source: str, offer: Offer | None = None) -> OrderOutcome: ...

    def product_id(self, recipe: str) -> int: ...


class Hub:
    def __init__(self, controller, *, ideal_cycle_s: float | None = None) -> None:
        self.controller = controller
        self.ideal_cycle_s = ideal_cycle_s
        self.version = 0
        self.mach_speed_ppm = 0.0  # the PLC's speed setpoint, echoed in Status.MachSpeed
        # a served cell's MachSpeed rule (cell.service): ppm, source -> None (applied) or why it is refused
        self.apply_speed: Callable[[float, str], str | None] | None = None
        self.mach_speed_refusal: str | None = None
        # a served cell's way from the PLC to its order desk (cell.service); None: Start is only Start
        self.plc_orders: PlcOrderDesk | None = None
        self._changed = asyncio.Event()
        # callables told of every change (in the runner's loop), e.g. the HMI's bridge
        self.listeners: list[Callable[[], None]] = []
        self.alarm_history = AlarmHistory()
        # the other lots' parts, read once: this lot's counts come from the runner's memory
        self.acc_base = controller.trace.part_counts(exclude_lot=controller.settings.lot_id)
        previous = controller.on_progress

        def on_progress(c) -> None:
            if previous is not None:
                previous(c)
            # dated now: an alarm raised and cleared at once (a recovered retry) is seen before it goes
            self.alarm_history.observe(active_alarms(c), time.time())
            self.changed()

        controller.on_progress = on_progress

    def changed(self) -> None:
        """Something shown has changed: wake the waiters."""
        self.version += 1
        self._changed.set()
        for listener in self.listeners:
            listener()

    async def wait(self, version: int, timeout_s: float | None = None) -> int:
        """Wait until the version differs from ``version`` (or ``timeout_s`` passed); returns the current one."""
        if self.version == version:
            self._changed.clear()
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._changed.wait(), timeout_s)
        return self.version

    def snapshot(self) -> PackTags:
        return snapshot(
            self.controller,
            mach_speed_ppm=self.mach_speed_ppm,
            ideal_cycle_s=self.ideal_cycle_s,
            history=self.alarm_history,
            acc_base=self.acc_base,
        )

    # ------------------------------------------------------------------ from the HMI and the PLC
    async def command(self, cmd: Command | UnitMode, source: str) -> str | None:
        """Queue ``cmd`` on the runner and wait until it is performed; returns None, or why it was refused."""
        try:
            await self.controller.send(cmd, source=source)
        except CommandRefused as exc:
            return exc.reason
        finally:
            self.changed()
        return None

    def set_mach_speed(self, ppm: float, source: str) -> None:
        self.mach_speed_ppm = max(0.0, float(ppm))
        if self.apply_speed is not None:
            self.mach_speed_refusal = self.apply_speed(self.mach_speed_ppm, source)
        log.info(
            "packtags.mach_speed", ppm=self.mach_speed_ppm, source=source, refused=self.mach_speed_refusal
        )
        self.changed()

    def stage_order(self, values: dict[str, float], source: str) -> None:
        """Order fields a PLC sent (SetProduct, SetParameter: order field -> its number) for its next Start; a
        running lot keeps its own. Without an order desk (``cell run``) they are only logged."""
        if self.plc_orders is not None:
            self.plc_orders.stage(source, values)
        else:
            log.info("packtags.parameter", source=source, **values)
        self.changed()

    async def start_order(self, source: str) -> OrderOutcome | None:
        """``source``'s Start when it has staged an order: the order queued or refused (None: nothing staged,
        the Start is the plain PackML command)."""
        if self.plc_orders is None or not self.plc_orders.has_staged(source):
            return None
        # What may be ordered is recomputed after a recipe file or a release changed (every recipe compiled:
        # a fraction of a second): read in a worker thread, so the runner's loop goes on meanwhile. If that
        # read fails, the desk reads it again and refuses the order naming the failure.
        try:
            offer = await asyncio.to_thread(self.plc_orders.current_offer)
        except Exception:  # noqa: BLE001 - the desk's own read reports it (OrderRefused "order")
            offer = None
        outcome = self.plc_orders.start(source, offer)
        self.changed()
        return outcome

    async def follow(
        self, update: Callable[[PackTags], Awaitable[None]], *, refresh_s: float, log, event: str
    ) -> None:
        """Await ``update(snapshot)`` at every change (and at least every ``refresh_s``) until cancelled: the
        PackTags servers' loop. A failed update is logged (``log``, ``event``) and must not stop the next one."""
        version = -1
        while True:
            version = await self.wait(version, timeout_s=refresh_s)
            try:
                await update(self.snapshot())
            except Exception as exc:  # noqa: BLE001 - a failed update must not stop the next one
                log.warning(event, error=str(exc))

    def physical(self, action: str, source: str, *args) -> None:
        """An operator's action of :mod:`cell.core.operator_actions` (pallet, bin, hopper, answer, ack)."""
        self.controller.actions.action(action, *args, source=source)  # the table checks it
        # the runner performs it at its next safe point (it passes one at least every 0.1 s), then notifies
