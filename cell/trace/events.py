"""What happens around the parts, in the trace: alarms, PackML state visits, kept images, operator actions."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

from cell.trace import schema as ts
from cell.trace.records import Alarm, ImageRow, StateChange, TraceError, _dumps, _loads
from cell.trace.store import TraceStore


class EventRecords(TraceStore):
    """Alarms, state visits, images and operator actions (tables ``alarms``, ``state_changes``, ``images``, ``operator_actions``)."""

    def raise_alarm(
        self,
        lot_id: str | None,
        code: str,
        category: str,
        message: str,
        *,
        part_id: str | None = None,
        t: float | None = None,
    ) -> int:
        """Record an alarm and return its id. ``category`` e.g. ``fault``, ``starved``, ``quality``."""
        t = self._clock() if t is None else t
        with self.transaction():
            alarm_id = self._insert_id(
                ts.alarms,
                lot_id=lot_id,
                part_id=part_id,
                code=code,
                category=category,
                message=message,
                t_raised=t,
            )
        self._log.warning(
            "trace.alarm", code=code, category=category, lot=lot_id, part=part_id, message=message
        )
        return alarm_id

    def clear_alarm(self, alarm_id: int, *, t: float | None = None) -> None:
        """Mark an alarm cleared; clearing twice keeps the first clear time."""
        t = self._clock() if t is None else t
        with self.transaction():
            row = self._first(ts.alarms, ts.alarms.c.id == alarm_id)
            if row is None:
                raise TraceError(f"no alarm {alarm_id}")
            if row["t_cleared"] is None:
                self._update(ts.alarms, {"id": alarm_id}, t_cleared=t)

    def alarms(self, lot_id: str | None = None, *, active_only: bool = False) -> list[Alarm]:
        a = ts.alarms
        conds = ([a.c.lot_id == lot_id] if lot_id is not None else []) + (
            [a.c.t_cleared.is_(None)] if active_only else []
        )
        return [
            Alarm(
                r["id"],
                r["lot_id"],
                r["part_id"],
                r["code"],
                r["category"],
                r["message"],
                r["t_raised"],
                r["t_cleared"],
                r["cell_id"],
            )
            for r in self._select(a, *conds, order_by=(a.c.id,))
        ]

    def state_change(
        self,
        lot_id: str | None,
        state: int,
        t_enter: float,
        duration_s: float,
        *,
        step: str | None = None,
        state_name: str | None = None,
    ) -> None:
        """Record one visit of PackML ``state`` (number; a ``State`` enum gives its name too)."""
        name = state_name or getattr(state, "label", None) or getattr(state, "name", None) or str(int(state))
        with self.transaction():
            self._insert_next(
                ts.state_changes,
                lot_id=lot_id,
                state=int(state),
                state_name=name,
                step=step,
                t_enter=t_enter,
                duration_s=duration_s,
            )

    def state_listener(
        self, lot_id: str | None, machine: Any = None
    ) -> Callable[[Any, Any, float, float], None]:
        """A :meth:`cell.core.packml.PackMLMachine.add_listener` callback that records each state visit when it
        ends; for Execute the step it was left from (``machine.last_step``) is stored too."""

        def on_change(old: Any, new: Any, t: float, duration_s: float) -> None:
            step = machine.last_step if machine is not None and int(old) == 6 else None
            self.state_change(lot_id, old, t - duration_s, duration_s, step=step)

        return on_change

    def state_changes(self, lot_id: str | None = None) -> list[StateChange]:
        sc = ts.state_changes
        conds = [sc.c.lot_id == lot_id] if lot_id is not None else []
        return [
            StateChange(r["lot_id"], r["state"], r["state_name"], r["step"], r["t_enter"], r["duration_s"])
            for r in self._select(sc, *conds, order_by=(sc.c.id,))
        ]

    def add_image(
        self,
        lot_id: str | None,
        kind: str,
        path: str,
        *,
        nbytes: int,
        overlay_path: str | None = None,
        part_id: str | None = None,
        frame_ref: str | None = None,
        t: float | None = None,
    ) -> None:
        """Record a kept image; a reject close-up also becomes its part's ``inspection_image_ref``."""
        t = self._clock() if t is None else t
        with self.transaction():
            self._insert_next(
                ts.images,
                lot_id=lot_id,
                part_id=part_id,
                kind=kind,
                frame_ref=frame_ref,
                path=path,
                overlay_path=overlay_path,
                bytes=int(nbytes),
                t=t,
            )
            if part_id is not None and kind == "reject_closeup":
                self._update(ts.parts, {"part_id": part_id}, inspection_image_ref=path, t_updated=t)

    def evict_images(self, paths: Sequence[str], *, t: float | None = None) -> None:
        """Mark images whose files the ring deleted (their rows stay: the part's history says it was kept)."""
        t = self._clock() if t is None else t
        with self.transaction():
            for p in paths:
                self._update(ts.images, {"path": p}, t_evicted=t)

    def images(self, lot_id: str | None = None) -> list[ImageRow]:
        im = ts.images
        conds = [im.c.lot_id == lot_id] if lot_id is not None else []
        return [
            ImageRow(
                r["id"],
                r["lot_id"],
                r["part_id"],
                r["kind"],
                r["frame_ref"],
                r["path"],
                r["overlay_path"],
                r["bytes"],
                r["t"],
                r["t_evicted"],
            )
            for r in self._select(im, *conds, order_by=(im.c.id,))
        ]

    def operator_action(
        self,
        action: str,
        detail: Any = None,
        *,
        source: str,
        lot_id: str | None = None,
        t: float | None = None,
    ) -> None:
        """Record an operator action on the physical cell (pallet exchanged, bin emptied, hopper refilled, part
        confirmed) with its source (console, cli, hmi, plc, sim-operator)."""
        t = self._clock() if t is None else t
        with self.transaction():
            self._insert_next(
                ts.operator_actions,
                action=action,
                detail=None if detail is None else _dumps(detail),
                source=source,
                lot_id=lot_id,
                t=t,
            )

    def operator_actions(self) -> list[dict[str, Any]]:
        rows = self._select(ts.operator_actions, order_by=(ts.operator_actions.c.id,))
        return [
            {**{k: v for k, v in r.items() if k != "cell_id"}, "detail": _loads(r["detail"])} for r in rows
        ]
