"""The trace's parts and their steps: each washer recorded once, updated, read, counted; the reconcile after a restart."""

from __future__ import annotations

from typing import Any

import sqlalchemy as sa

from cell.trace import schema as ts
from cell.trace.records import FINAL_STATUSES, Part, PartStep, TraceError, _columns, _dumps, _loads, _part
from cell.trace.store import TraceStore


class PartRecords(TraceStore):
    """The parts of the cell and their workflow steps (tables ``parts``, ``part_steps``)."""

    def new_part(
        self, lot_id: str, *, part_id: str | None = None, t: float | None = None, **fields: Any
    ) -> str:
        """Create a part of ``lot_id`` and return its id ``"<lot>-<n>"`` (the next n, or the caller's
        ``part_id`` of that form, e.g. zero-padded). Recipe name and digest and the model version default
        to the lot's. Field names: :data:`PART_FIELDS`. A part id can be recorded only once."""
        t = self._clock() if t is None else t
        cols = _columns(fields)
        parts = ts.parts
        with self.transaction():
            lot = self._lot_defaults.get(lot_id)
            if lot is None:
                row = self._first(ts.lots, ts.lots.c.lot_id == lot_id)
                if row is None:
                    raise TraceError(f"no lot {lot_id!r}")
                lot = self._lot_defaults[lot_id] = (
                    row["recipe_name"],
                    row["recipe_digest"],
                    row["model_version"],
                )
            if part_id is None:  # the controller reserves its ids (pick intents): this is for tools and tests
                n = self._next_id(parts, "n", parts.c.lot_id == lot_id)
                part_id = f"{lot_id}-{n}"
            else:
                suffix = part_id.removeprefix(f"{lot_id}-")
                if suffix == part_id or not suffix.isdigit():
                    raise TraceError(f"part id {part_id!r} must be '{lot_id}-<n>'")
                n = int(suffix)
            for key, value in zip(("recipe_name", "recipe_digest", "model_version"), lot, strict=True):
                cols.setdefault(key, value)
            cols.setdefault("flips", 0)
            cols.setdefault("feeder_moves", 0)
            cols.setdefault("pick_attempts", 0)
            cols.setdefault("status", "new")
            try:
                new = self._insert_new(
                    parts, part_id=part_id, lot_id=lot_id, n=n, t_created=t, t_updated=t, **cols
                )
            except sa.exc.IntegrityError:  # the lot was read in a transaction that did not commit
                self._lot_defaults.pop(lot_id, None)
                raise TraceError(f"no lot {lot_id!r}") from None
            if not new:  # its id, or its number in the lot, is taken: the database said so
                raise TraceError(f"part {part_id!r} is already recorded")
        return part_id

    def update_part(self, part_id: str, *, t: float | None = None, **fields: Any) -> None:
        """Set fields of an existing part (names: :data:`PART_FIELDS`)."""
        if not fields:
            return
        t = self._clock() if t is None else t
        cols = _columns(fields)
        cols["t_updated"] = t
        with self.transaction():
            if self._update(ts.parts, {"part_id": part_id}, **cols) != 1:
                raise TraceError(f"no part {part_id!r}")

    def part(self, part_id: str) -> Part:
        row = self._first(ts.parts, ts.parts.c.part_id == part_id)
        if row is None:
            raise TraceError(f"no part {part_id!r}")
        return _part(row)

    def parts(self, lot_id: str | None = None) -> list[Part]:
        """Parts of ``lot_id`` (all lots if None) in lot and creation order."""
        p = ts.parts
        if lot_id is None:
            rows = self._select(p, order_by=(p.c.lot_id, p.c.n))
        else:
            rows = self._select(p, p.c.lot_id == lot_id, order_by=(p.c.n,))
        return [_part(r) for r in rows]

    def part_counts(self, *, exclude_lot: str | None = None) -> dict[str, int]:
        """This cell's finished parts over every lot (but ``exclude_lot``): ``done`` (reached the pallet or
        the bin), ``reject`` (of them, to the bin) and ``lost``; the non-resetting counts (PackTags AccCount)."""
        p = ts.parts
        conds = [p.c.cell_id == self.cell_id] + ([p.c.lot_id != exclude_lot] if exclude_lot else [])
        stmt = sa.select(
            *(
                sa.func.coalesce(sa.func.sum(sa.case((cond, 1), else_=0)), 0)
                for cond in (
                    p.c.status == "done",
                    sa.and_(p.c.status == "done", p.c.verdict == "reject"),
                    p.c.status == "lost",
                )
            )
        ).where(*conds)
        with self._read():
            done, reject, lost = self._conn.execute(stmt).one()
        return {"done": int(done), "reject": int(reject), "lost": int(lost)}

    def reconcile(self, lot_id: str | None = None, *, t: float | None = None) -> list[str]:
        """After a restart: parts still in flight (status not final) become verdict/status ``unknown``,
        to be confirmed by the operator. Returns their ids."""
        t = self._clock() if t is None else t
        p = ts.parts
        conds = [p.c.status.not_in(sorted(FINAL_STATUSES))] + ([p.c.lot_id == lot_id] if lot_id else [])
        with self.transaction():
            ids = [r["part_id"] for r in self._select(p, *conds, order_by=(p.c.lot_id, p.c.n))]
            for pid in ids:
                self._update(p, {"part_id": pid}, status="unknown", verdict="unknown", t_updated=t)
        if ids:
            self._log.warning("trace.reconciled", parts=ids)
        return ids

    def step(
        self, part_id: str, step: str, t_start: float, t_end: float, ok: bool = True, detail: Any = None
    ) -> None:
        """Record one workflow step of a part (times in s, ``detail`` any JSON-able value)."""
        if t_end < t_start:
            raise TraceError(f"step {step!r} of {part_id}: t_end {t_end} < t_start {t_start}")
        with self.transaction():
            try:
                self._insert_next(
                    ts.part_steps,
                    part_id=part_id,
                    step=step,
                    t_start=t_start,
                    t_end=t_end,
                    ok=int(bool(ok)),
                    detail=None if detail is None else _dumps(detail),
                )
            except sa.exc.IntegrityError:  # the foreign key to its part: no SELECT before
                raise TraceError(f"no part {part_id!r}") from None

    def part_steps(self, lot_id: str | None = None, part_id: str | None = None) -> list[PartStep]:
        s, p = ts.part_steps, ts.parts
        stmt = sa.select(s).where(s.c.cell_id == self.cell_id)
        if lot_id is not None:
            stmt = stmt.join(p, sa.and_(p.c.cell_id == s.c.cell_id, p.c.part_id == s.c.part_id)).where(
                p.c.lot_id == lot_id
            )
        if part_id is not None:
            stmt = stmt.where(s.c.part_id == part_id)
        with self._read():
            rows = list(self._conn.execute(stmt.order_by(s.c.id)).mappings())
        return [
            PartStep(r["part_id"], r["step"], r["t_start"], r["t_end"], bool(r["ok"]), _loads(r["detail"]))
            for r in rows
        ]

    def max_part_number(self, lot_id: str) -> int:
        """The highest part number of ``lot_id`` given out, by a part record or a pick intent."""
        best = self._next_id(ts.parts, "n", ts.parts.c.lot_id == lot_id) - 1
        for r in self._select(ts.intents, ts.intents.c.lot_id == lot_id, ts.intents.c.kind == "pick"):
            suffix = r["part_id"].rsplit("-", 1)[-1]
            if suffix.isdigit():
                best = max(best, int(suffix))
        return best
