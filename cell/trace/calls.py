"""The trace's calls as the writer thread takes them, one class a job as :class:`cell.trace.db.TraceDB`'s, mixed in
beside the thread (:class:`~cell.trace.writer.TraceCommitter`) by :class:`cell.trace.writer.TraceWriter`.

The writes in :data:`~cell.trace.writer.TraceCommitter.DEFERRED` are queued and return at once; the rest wait
until the queue before them is committed and return TraceDB's answer. Named here one by one (no forwarding by
name), so a reader and a type checker follow a call from the runner through the writer to its row.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from collections.abc import Awaitable, Callable, Sequence

    from cell.trace.db import Alarm, IntentRow, Lot, Part, PhysicalState


class QueuedCalls:
    """What a call uses of the writer thread it is mixed in beside (:class:`~cell.trace.writer.TraceCommitter`
    has both): the call handed over by name, queued or waited for, and the same awaited. Declared, not defined,
    so the thread's own methods are the ones found."""

    _call: Callable[[str, tuple, dict], Any]
    _call_async: Callable[[str, tuple, dict], Awaitable[Any]]


class LotCalls(QueuedCalls):
    """The lots (:class:`~cell.trace.lots.LotRecords`)."""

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
    ) -> None:
        """:meth:`TraceDB.start_lot`, queued."""
        return self._call(
            "start_lot",
            (lot_id,),
            {
                "recipe_name": recipe_name,
                "recipe_digest": recipe_digest,
                "model_version": model_version,
                "target_parts": target_parts,
                "ideal_cycle_s": ideal_cycle_s,
                "t": t,
            },
        )

    def end_lot(self, lot_id: str, end_state: str, *, t: float | None = None) -> None:
        """:meth:`TraceDB.end_lot`, queued."""
        return self._call("end_lot", (lot_id, end_state), {"t": t})

    def lots(self) -> list[Lot]:
        """:meth:`TraceDB.lots`, waits for the queue."""
        return self._call("lots", (), {})


class PartCalls(QueuedCalls):
    """The parts and their steps (:class:`~cell.trace.parts.PartRecords`)."""

    def new_part(
        self, lot_id: str, *, part_id: str | None = None, t: float | None = None, **fields: Any
    ) -> None:
        """:meth:`TraceDB.new_part`, queued."""
        return self._call("new_part", (lot_id,), {"part_id": part_id, "t": t, **fields})

    def update_part(self, part_id: str, *, t: float | None = None, **fields: Any) -> None:
        """:meth:`TraceDB.update_part`, queued."""
        return self._call("update_part", (part_id,), {"t": t, **fields})

    def step(
        self, part_id: str, step: str, t_start: float, t_end: float, ok: bool = True, detail: Any = None
    ) -> None:
        """:meth:`TraceDB.step`, queued."""
        return self._call("step", (part_id, step, t_start, t_end, ok, detail), {})

    def part(self, part_id: str) -> Part:
        """:meth:`TraceDB.part`, waits for the queue."""
        return self._call("part", (part_id,), {})

    def parts(self, lot_id: str | None = None) -> list[Part]:
        """:meth:`TraceDB.parts`, waits for the queue."""
        return self._call("parts", (lot_id,), {})

    def part_counts(self, *, exclude_lot: str | None = None) -> dict[str, int]:
        """:meth:`TraceDB.part_counts`, waits for the queue."""
        return self._call("part_counts", (), {"exclude_lot": exclude_lot})

    def max_part_number(self, lot_id: str) -> int:
        """:meth:`TraceDB.max_part_number`, waits for the queue."""
        return self._call("max_part_number", (lot_id,), {})


class EventCalls(QueuedCalls):
    """The alarms, state visits, images and operator actions (:class:`~cell.trace.events.EventRecords`)."""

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
        """:meth:`TraceDB.raise_alarm`, waits for the queue."""
        return self._call("raise_alarm", (lot_id, code, category, message), {"part_id": part_id, "t": t})

    def clear_alarm(self, alarm_id: int, *, t: float | None = None) -> None:
        """:meth:`TraceDB.clear_alarm`, queued."""
        return self._call("clear_alarm", (alarm_id,), {"t": t})

    def alarms(self, lot_id: str | None = None, *, active_only: bool = False) -> list[Alarm]:
        """:meth:`TraceDB.alarms`, waits for the queue."""
        return self._call("alarms", (lot_id,), {"active_only": active_only})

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
        """:meth:`TraceDB.state_change`, queued."""
        return self._call(
            "state_change", (lot_id, state, t_enter, duration_s), {"step": step, "state_name": state_name}
        )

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
        """:meth:`TraceDB.add_image`, queued."""
        return self._call(
            "add_image",
            (lot_id, kind, path),
            {
                "nbytes": nbytes,
                "overlay_path": overlay_path,
                "part_id": part_id,
                "frame_ref": frame_ref,
                "t": t,
            },
        )

    def evict_images(self, paths: Sequence[str], *, t: float | None = None) -> None:
        """:meth:`TraceDB.evict_images`, queued."""
        return self._call("evict_images", (paths,), {"t": t})

    def operator_action(
        self,
        action: str,
        detail: Any = None,
        *,
        source: str,
        lot_id: str | None = None,
        t: float | None = None,
    ) -> None:
        """:meth:`TraceDB.operator_action`, queued."""
        return self._call("operator_action", (action, detail), {"source": source, "lot_id": lot_id, "t": t})

    def operator_actions(self) -> list[dict[str, Any]]:
        """:meth:`TraceDB.operator_actions`, waits for the queue."""
        return self._call("operator_actions", (), {})


class PhysicalCalls(QueuedCalls):
    """Where the washers are and the intents that move them (:class:`~cell.trace.physical.PhysicalRecords`)."""

    def physical_state(self) -> PhysicalState:
        """:meth:`TraceDB.physical_state`, waits for the queue."""
        return self._call("physical_state", (), {})

    def pallet_map(self, pallet_id: int | None = None) -> dict[tuple[int, int, int], str]:
        """:meth:`TraceDB.pallet_map`, waits for the queue."""
        return self._call("pallet_map", (pallet_id,), {})

    def load_pallet(
        self, rows: int, cols: int, *, pallet_id: int | None = None, t: float | None = None
    ) -> int:
        """:meth:`TraceDB.load_pallet`, waits for the queue."""
        return self._call("load_pallet", (rows, cols), {"pallet_id": pallet_id, "t": t})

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
        """:meth:`TraceDB.intend`, waits for the queue."""
        return self._call(
            "intend",
            (lot_id, part_id, kind),
            {"pallet_id": pallet_id, "slot": slot, "detail": detail, "t": t},
        )

    async def intend_async(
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
        """:meth:`cell.trace.db.TraceDB.intend` awaited: the event loop runs on while the writer commits and
        syncs it (a few ms on a disk). Raises :class:`~cell.trace.writer.TraceWriteFailed` when it could not be
        made durable."""
        return await self._call_async(
            "intend",
            (lot_id, part_id, kind),
            {"pallet_id": pallet_id, "slot": slot, "detail": detail, "t": t},
        )

    def settle_intent(self, outcome: str, *, t: float | None = None) -> None:
        """:meth:`TraceDB.settle_intent`, queued."""
        return self._call("settle_intent", (outcome,), {"t": t})

    def answer_uncertain(self, part_id: str, there: bool, *, source: str, t: float | None = None) -> str:
        """:meth:`TraceDB.answer_uncertain`, waits for the queue."""
        return self._call("answer_uncertain", (part_id, there), {"source": source, "t": t})

    def set_gripper(self, part_id: str | None) -> None:
        """:meth:`TraceDB.set_gripper`, queued."""
        return self._call("set_gripper", (part_id,), {})

    def empty_reject_bin(self, *, source: str, t: float | None = None) -> None:
        """:meth:`TraceDB.empty_reject_bin`, waits for the queue."""
        return self._call("empty_reject_bin", (), {"source": source, "t": t})

    def intents(self, lot_id: str | None = None) -> list[IntentRow]:
        """:meth:`TraceDB.intents`, waits for the queue."""
        return self._call("intents", (lot_id,), {})
