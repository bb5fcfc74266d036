"""Where the washers are, in the trace: the pallet in place and its slots, the reject bin, the gripper, and the write-ahead intents that move a washer between them."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import sqlalchemy as sa

from cell.trace import schema as ts
from cell.trace.events import EventRecords
from cell.trace.parts import PartRecords
from cell.trace.prepared import typed
from cell.trace.records import IntentRow, PhysicalState, TraceError, _dumps, _intent
from cell.trace.store import _next_of_cell


class PhysicalRecords(PartRecords, EventRecords):
    """The physical state (tables ``pallets``, ``pallet_slots``, ``cell_state``, ``intents``); an answer or a recovery also updates parts and records an operator action."""

    def physical_state(self) -> PhysicalState:
        """Where the washers are according to the trace: the pallet in place with its slots, the reject bin,
        the part in the gripper and the open intent (at most one)."""
        with self._read():
            cur = self._first(
                ts.pallets, ts.pallets.c.t_removed.is_(None), order_by=(ts.pallets.c.pallet_id.desc(),)
            )
            slots: dict[tuple[int, int], tuple[str, str]] = {}
            if cur is not None:
                for r in self._select(ts.pallet_slots, ts.pallet_slots.c.pallet_id == cur["pallet_id"]):
                    slots[(r["slot_row"], r["slot_col"])] = (r["part_id"], r["state"])
            state = {r["key"]: r["value"] for r in self._select(ts.cell_state)}
            intent = self._open_intent()
        return PhysicalState(
            pallet_id=cur["pallet_id"] if cur else None,
            pallet_rows=cur["rows"] if cur else None,
            pallet_cols=cur["cols"] if cur else None,
            slots=slots,
            reject_bin_count=int(state.get("reject_bin_count") or 0),
            reject_bin_uncertain=state.get("reject_bin_uncertain") or None,
            gripper_part=state.get("gripper") or None,
            open_intent=_intent(intent) if intent else None,
        )

    def _open_intent(self) -> dict[str, Any] | None:
        with self._read():
            cur = self._cursor(_OPEN_INTENT, None, {"cell_id": self.cell_id})
            row = cur.fetchone()
            names = [d[0] for d in cur.description] if row is not None else ()
            cur.close()
        return dict(zip(names, row, strict=True)) if row is not None else None

    def pallet_map(self, pallet_id: int | None = None) -> dict[tuple[int, int, int], str]:
        """``(pallet, row, col) -> part id`` of the occupied slots (every pallet, or one)."""
        s = ts.pallet_slots
        conds = [s.c.state == "occupied"] + ([s.c.pallet_id == pallet_id] if pallet_id else [])
        return {(r["pallet_id"], r["slot_row"], r["slot_col"]): r["part_id"] for r in self._select(s, *conds)}

    def load_pallet(
        self, rows: int, cols: int, *, pallet_id: int | None = None, t: float | None = None
    ) -> int:
        """Put a new empty pallet in place (the one in place, if any, is removed) and return its id."""
        t = self._clock() if t is None else t
        p, s = ts.pallets, ts.pallet_slots
        with self.transaction():
            in_place = [r["pallet_id"] for r in self._select(p, p.c.t_removed.is_(None))]
            if in_place and self._select(s, s.c.pallet_id.in_(in_place), s.c.state == "uncertain"):
                raise TraceError(
                    "the pallet in place has unconfirmed slots: answer them before exchanging it"
                )
            for old in in_place:
                self._update(p, {"pallet_id": old}, t_removed=t)
            if pallet_id is None:
                pallet_id = self._insert_id(p, "pallet_id", rows=rows, cols=cols, t_loaded=t)
            else:
                self._insert(p, pallet_id=pallet_id, rows=rows, cols=cols, t_loaded=t)
        return int(pallet_id)

    def intend(
        self,
        lot_id: str,
        part_id: str,
        kind: str,
        *,
        pallet_id: int | None = None,
        slot: tuple[int, int] | None = None,
        detail: Any = None,
        t: float | None = None,
    ) -> int:
        """Write-ahead: record a motion that changes where a washer is, before it is sent. Returns its id."""
        t = self._clock() if t is None else t
        if kind not in ("pick", "place", "reject"):
            raise TraceError(f"intent kind {kind!r}: must be pick, place or reject")
        row = dict(
            cell_id=self.cell_id,
            lot_id=lot_id,
            part_id=part_id,
            kind=kind,
            pallet_id=pallet_id,
            slot_row=slot[0] if slot else None,
            slot_col=slot[1] if slot else None,
            detail=None if detail is None else _dumps(detail),
            t_intent=t,
        )
        with self.transaction():
            # one statement: the database gives the id and refuses a second open intent
            cur = self._cursor(_INTEND, None, row)
            got = cur.fetchone()
            cur.close()
            if got is None:
                raise TraceError(f"an intent is still open: {kind} {part_id} must wait for its confirmation")
            row["id"] = intent_id = int(got[0])
            if self._known is not None:  # the mark's intent is this one now: no read of it after the write
                self._known = self._known.intended(intent_id, kind, part_id)
            self.outbox.record("insert", ts.intents, row=row)
        return intent_id

    def settle_intent(self, outcome: str, *, t: float | None = None) -> None:
        """Close the open intent with its outcome; a confirmed place or reject moves the washer in the books
        in the same transaction (slot occupied / bin count + 1, gripper empty). Outcomes: ``picked``,
        ``missed``, ``placed``, ``rejected``, ``not_done`` (the washer is still in the gripper), ``asked``
        (the operator must tell), ``lost``."""
        t = self._clock() if t is None else t
        with self.transaction():
            # one statement closes the open intent and says where its washer goes (no SELECT before; a wrong
            # outcome below rolls it back)
            cur = self._cursor(_SETTLE, None, {"cell_id": self.cell_id, "t_done": t, "outcome": outcome})
            got = cur.fetchone()
            cur.close()
            if got is None:
                raise TraceError(f"no open intent to settle as {outcome!r}")
            intent_id, kind, part_id, pallet_id, slot_row, slot_col = got
            slot = None if slot_row is None else (slot_row, slot_col)
            known = self._known  # the mark, kept below where the intent closed is its last intent
            if known is not None and known.intent_id != intent_id:
                known = None
            if outcome == "picked":
                self._set_state("gripper", part_id)
            elif outcome == "placed":
                self._occupy(pallet_id, slot, part_id, "occupied", t)
                self._set_state("gripper", None)
            elif outcome == "rejected":
                self._bin_add(1)
                self._set_state("gripper", None)
            elif outcome == "asked":
                if kind == "place":
                    self._occupy(pallet_id, slot, part_id, "uncertain", t)
                else:
                    self._set_state("reject_bin_uncertain", part_id)
                self._set_state("gripper", None)
            elif outcome == "lost":
                self._set_state("gripper", None)
            elif outcome not in ("missed", "not_done"):
                raise TraceError(
                    f"intent outcome {outcome!r} is not one of picked, missed, placed, rejected, "
                    "not_done, asked, lost"
                )
            # a place that went in (the INSERT took the slot: it was free) is one more occupied slot
            more = int(outcome == "placed" and known is not None and pallet_id == known.pallet_id)
            self._known = None if known is None else known.settled(outcome, occupied=more)
            if self.outbox.on:  # the spool's change after the washer's, as the books were written before
                key = {"cell_id": self.cell_id, "id": intent_id}
                self.outbox.record("update", ts.intents, key=key, values={"t_done": t, "outcome": outcome})

    def answer_uncertain(self, part_id: str, there: bool, *, source: str, t: float | None = None) -> str:
        """The operator's answer for an unconfirmed placement or drop of ``part_id``: the part's record and
        the slot (or bin) follow it; ``there=False`` traces the part lost. Returns ``"slot"`` or ``"bin"``."""
        t = self._clock() if t is None else t
        s = ts.pallet_slots
        with self.transaction():
            slot = self._first(s, s.c.part_id == part_id, s.c.state == "uncertain")
            if slot is not None:
                where = "slot"
                key = {k: slot[k] for k in ("pallet_id", "slot_row", "slot_col")}
                if there:
                    self._update(s, key, state="occupied", t=t)
                    self.update_part(
                        part_id,
                        status="done",
                        t_done=t,
                        pallet_id=str(key["pallet_id"]),
                        slot_row=key["slot_row"],
                        slot_col=key["slot_col"],
                        t=t,
                    )
                else:
                    self._delete(s, key)
            elif self._state("reject_bin_uncertain") == part_id:
                where = "bin"
                self._set_state("reject_bin_uncertain", None)
                if there:
                    self._bin_add(1)
                    self.update_part(part_id, status="done", t_done=t, reject_bin="reject", t=t)
            else:
                raise TraceError(f"part {part_id!r} has no unconfirmed placement")
            if not there:
                self.update_part(part_id, status="lost", verdict="lost", t_done=t, t=t)
            self.operator_action("confirm_part", {"part_id": part_id, "there": there}, source=source, t=t)
        return where

    def confirm_physical_state(
        self,
        *,
        occupied: Sequence[tuple[int, int]] | None,
        bin_count: int,
        source: str,
        size: tuple[int, int] | None = None,
        t: float | None = None,
    ) -> int:
        """After the trace lost commits (:mod:`cell.trace.mark`): the operator's word on the physical state.
        ``occupied=None``: an empty pallet was put in place; else exactly these slots of the pallet in place
        hold a washer (a slot the trace knew keeps its part id, another one gets ``?<pallet>-<row>-<col>``, a
        washer no record names; a part the trace had on a slot now said empty is traced lost). The reject bin
        holds ``bin_count``. ``size``: (rows, cols) of the pallet when the trace has none in place. An open
        intent is closed (the Reset's sensor check finds a washer in the gripper)
        and parts in flight become unknown. Returns the pallet in place."""
        t = self._clock() if t is None else t
        p, s = ts.pallets, ts.pallet_slots
        with self.transaction():
            row = self._open_intent()
            if row is not None:
                self._update(ts.intents, {"id": row["id"]}, t_done=t, outcome="lost")
            for key, value in (
                ("gripper", None),
                ("reject_bin_uncertain", None),
                ("reject_bin_count", str(int(bin_count))),
            ):
                self._set_state(key, value)
            cur = self._first(p, p.c.t_removed.is_(None), order_by=(p.c.pallet_id.desc(),))
            known = {}
            if cur is not None:
                for r in self._select(s, s.c.pallet_id == cur["pallet_id"]):
                    known[(r["slot_row"], r["slot_col"])] = r["part_id"]
                    self._delete(
                        s,
                        {"pallet_id": cur["pallet_id"], "slot_row": r["slot_row"], "slot_col": r["slot_col"]},
                    )
            if occupied is None or cur is None:
                if cur is None and size is None:
                    raise TraceError("the trace has no pallet in place: give its size")
                rows, cols = (cur["rows"], cur["cols"]) if cur is not None else size
                pallet_id = self.load_pallet(rows, cols, t=t)
                occupied = () if occupied is None else occupied
                kept = {}
            else:
                pallet_id, rows, cols = cur["pallet_id"], cur["rows"], cur["cols"]
                kept = known
            for r, c in occupied:
                if not (0 <= r < rows and 0 <= c < cols):
                    raise TraceError(f"slot {r},{c} is not on pallet {pallet_id} ({rows} x {cols})")
                pid = kept.get((r, c)) or f"?{pallet_id}-{r}-{c}"
                self._insert(
                    s, pallet_id=pallet_id, slot_row=r, slot_col=c, part_id=pid, state="occupied", t=t
                )
            said_empty = {pid for slot, pid in kept.items() if slot not in set(occupied)}
            for pid in sorted(said_empty):
                if self._first(ts.parts, ts.parts.c.part_id == pid) is not None:
                    self.update_part(pid, status="lost", verdict="lost", t_done=t, t=t)
            self.reconcile(t=t)
            for a in self.alarms(active_only=True):
                if a.code == "TRACE_LOST":
                    self.clear_alarm(a.alarm_id, t=t)
            self.operator_action(
                "trace_recovered",
                {"pallet": pallet_id, "occupied": [list(x) for x in occupied], "reject_bin": int(bin_count)},
                source=source,
                t=t,
            )
        return int(pallet_id)

    def set_gripper(self, part_id: str | None) -> None:
        with self.transaction():
            self._set_state("gripper", part_id)

    def empty_reject_bin(self, *, source: str, t: float | None = None) -> None:
        with self.transaction():
            if self._state("reject_bin_uncertain"):
                raise TraceError("the reject bin has an unconfirmed drop: answer it before emptying the bin")
            self._set_state("reject_bin_count", "0")
            self.operator_action("bin_emptied", None, source=source, t=t)

    def intents(self, lot_id: str | None = None) -> list[IntentRow]:
        i = ts.intents
        conds = [i.c.lot_id == lot_id] if lot_id else []
        return [_intent(r) for r in self._select(i, *conds, order_by=(i.c.id,))]

    def _bin_add(self, n: int) -> None:
        self._set_state("reject_bin_count", str(int(self._state("reject_bin_count") or 0) + n))

    def _occupy(self, pallet_id: int, slot: tuple[int, int], part_id: str, state: str, t: float) -> None:
        s = ts.pallet_slots
        key = {"pallet_id": pallet_id, "slot_row": slot[0], "slot_col": slot[1]}
        if not self._insert_new(s, **key, part_id=part_id, state=state, t=t):  # never onto an occupied slot
            holder = self._first(s, *(s.c[k] == v for k, v in key.items()))
            raise TraceError(
                f"pallet {pallet_id} slot {slot[0]},{slot[1]} already holds {holder['part_id'] if holder else '?'}"
            )


def _intend_stmt() -> sa.Insert:
    """A new intent, its id the cell's next, written only while the cell has no open intent (one statement)."""
    i = ts.intents
    cols = ("cell_id", "lot_id", "part_id", "kind", "pallet_id", "slot_row", "slot_col", "detail", "t_intent")
    is_open = sa.select(i.c.id).where(i.c.cell_id == typed(i.c.cell_id), i.c.t_done.is_(None))
    row = sa.select(*(typed(i.c[c]) for c in cols), _next_of_cell(i, "id")).where(~is_open.exists())
    return i.insert().from_select([*cols, "id"], row).returning(i.c.id)


_INTEND = _intend_stmt()


_OPEN_INTENT = (
    sa.select(ts.intents)
    .where(ts.intents.c.cell_id == typed(ts.intents.c.cell_id), ts.intents.c.t_done.is_(None))
    .order_by(ts.intents.c.id.desc())
    .limit(1)
)


def _settle_stmt() -> sa.Update:
    """The open intent (the cell's newest) closed with its outcome; returns where its washer goes."""
    i = ts.intents
    open_ = i.alias("open_intent")
    newest_open = (
        sa.select(sa.func.max(open_.c.id))
        .where(open_.c.cell_id == typed(i.c.cell_id), open_.c.t_done.is_(None))
        .scalar_subquery()
    )
    return (
        i.update()
        .where(i.c.cell_id == typed(i.c.cell_id), i.c.id == newest_open)
        .values(t_done=typed(i.c.t_done), outcome=typed(i.c.outcome))
        .returning(*(i.c[c] for c in ("id", "kind", "part_id", "pallet_id", "slot_row", "slot_col")))
    )


_SETTLE = _settle_stmt()
