"""The shift view of a served cell's Lot page: the running order's progress, the yield and OEE of each order's lot
and the current shift's totals, read from the trace with :func:`cell.report.production.group_report` (the one
definition of yield and OEE; the shifts are those of ``cell report --shifts``). The trace is read at most every
:data:`REFRESH_S` while nothing changes in the order book, whatever the pushes to the browsers."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from cell.report.production import DEFAULT_SHIFTS_H, GroupRow, Selection, current_shift, group_report

#: The longest a shown total is older than the trace while the order book stays the same.
REFRESH_S = 2.0


@dataclass(frozen=True)
class ShiftView:
    label: str  # the shift, as `cell report --group-by shift` names it ("2026-12-23 S2 14:00")
    start_s: float  # when it began (epoch s)
    totals: GroupRow | None  # the shift's parts, good, reject, lost, yield, OEE (None: no records yet)
    lots: dict[str, GroupRow]  # by lot id: the report row of each listed order's lot that has records


def read_shift_view(
    db_path: Path, cell_id: str, lot_ids: Sequence[str], since_s: float | None, now_s: float, shifts_h
) -> ShiftView:
    """The shift's totals and the rows of lots ``lot_ids`` (their records since ``since_s``) from the trace."""
    start_s, label = current_shift(now_s, shifts_h)
    if not Path(db_path).is_file():
        return ShiftView(label, start_s, None, {})
    shift_rows = group_report(db_path, "shift", Selection(cell=cell_id, since=start_s), shifts_h=shifts_h)
    lots: dict[str, GroupRow] = {}
    if lot_ids and since_s is not None:
        wanted = set(lot_ids)
        for row in group_report(db_path, "lot", Selection(cell=cell_id, since=since_s)):
            if row.key in wanted:
                lots[row.key] = row
    return ShiftView(label, start_s, shift_rows[0] if shift_rows else None, lots)


class ShiftViews:
    """The shift view of one cell, read again when the order book changed or :data:`REFRESH_S` passed (any
    thread: the HMI renders pages and pushes in worker threads)."""

    def __init__(
        self,
        db_path: Path,
        cell_id: str,
        *,
        shifts_h: Sequence[int] = DEFAULT_SHIFTS_H,
        clock: Callable[[], float] = time.time,
    ) -> None:
        self.db_path, self.cell_id, self.shifts_h = Path(db_path), cell_id, tuple(shifts_h)
        self._clock = clock
        self._lock = threading.Lock()
        self._cached: tuple[tuple, float, ShiftView] | None = None  # (book signature, read at, view)

    def view(self, listing: dict) -> ShiftView:
        """The view for the order book's ``listing`` (:meth:`cell.service.OrderDesk.listing`)."""
        shown = ([listing["running"]] if listing["running"] else []) + listing["recent"]
        signature = tuple((o["order_id"], o["state"]) for o in shown + listing["queue"])
        now = self._clock()
        with self._lock:
            cached = self._cached
            if cached is not None and cached[0] == signature and now - cached[1] < REFRESH_S:
                return cached[2]
            started = [o["t_started"] for o in shown if o["t_started"] is not None]
            view = read_shift_view(
                self.db_path,
                self.cell_id,
                [o["lot_id"] for o in shown],
                min(started) if started else None,
                now,
                self.shifts_h,
            )
            self._cached = (signature, now, view)
            return view
