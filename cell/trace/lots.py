"""The trace's lots: started, ended, read, reopened for a resume."""

from __future__ import annotations

import time

from cell.trace import schema as ts
from cell.trace.records import Lot, TraceError
from cell.trace.store import TraceStore


class LotRecords(TraceStore):
    """The lots of the cell (table ``lots``)."""

    def start_lot(
        self,
        lot_id: str | None = None,
        *,
        recipe_name: str,
        recipe_digest: str,
        model_version: str | None = None,
        target_parts: int | None = None,
        ideal_cycle_s: float | None = None,
        t: float | None = None,
    ) -> str:
        """Record a new lot and return its id (``L<yyyymmdd-hhmmss>`` plus a suffix if taken)."""
        t = self._clock() if t is None else t
        lots = ts.lots
        with self.transaction():
            if lot_id is None:
                stem = "L" + time.strftime("%Y%m%d-%H%M%S", time.localtime(t))
                lot_id, k = stem, 1
                while self._first(lots, lots.c.lot_id == lot_id) is not None:
                    k += 1
                    lot_id = f"{stem}-{k}"
            elif self._first(lots, lots.c.lot_id == lot_id) is not None:
                raise TraceError(f"lot {lot_id!r} already exists")
            self._insert(
                lots,
                lot_id=lot_id,
                recipe_name=recipe_name,
                recipe_digest=recipe_digest,
                model_version=model_version,
                target_parts=target_parts,
                ideal_cycle_s=ideal_cycle_s,
                t_started=t,
            )
        self._log.info("trace.lot_started", lot=lot_id, recipe=recipe_name)
        return lot_id

    def end_lot(self, lot_id: str, end_state: str, *, t: float | None = None) -> None:
        t = self._clock() if t is None else t
        with self.transaction():
            if self._update(ts.lots, {"lot_id": lot_id}, t_ended=t, end_state=end_state) != 1:
                raise TraceError(f"no lot {lot_id!r}")
        self._log.info("trace.lot_ended", lot=lot_id, end_state=end_state)

    def lot(self, lot_id: str) -> Lot:
        row = self._first(ts.lots, ts.lots.c.lot_id == lot_id)
        if row is None:
            raise TraceError(f"no lot {lot_id!r}")
        return Lot(**row)

    def lots(self) -> list[Lot]:
        return [Lot(**r) for r in self._select(ts.lots, order_by=(ts.lots.c.t_started, ts.lots.c.lot_id))]

    def open_lots(self) -> list[Lot]:
        lots = ts.lots
        return [
            Lot(**r) for r in self._select(lots, lots.c.end_state.is_(None), order_by=(lots.c.t_started,))
        ]

    def reopen_lot(self, lot_id: str) -> None:
        """Resume a lot that ended without completing (its end state is cleared while it runs again)."""
        with self.transaction():
            row = self._first(ts.lots, ts.lots.c.lot_id == lot_id)
            if row is None:
                raise TraceError(f"no lot {lot_id!r}")
            if row["end_state"] == "complete":
                raise TraceError(f"lot {lot_id!r} is complete: nothing to resume")
            self._update(ts.lots, {"lot_id": lot_id}, end_state=None, t_ended=None)
