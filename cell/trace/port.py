"""The trace port: the calls the runner makes on the trace, as a typed protocol (the writer thread is behind it).

:class:`cell.trace.writer.TraceWriter` implements it (each call named, queued or waited for); the runner
(``cell.runner``), the image ring and the PackTags hub hold a ``TracePort`` and nothing wider, so a reader
and a type checker follow a washer from ``WasherMotions.pick`` through ``TracePort.new_part`` to
``TraceDB.new_part`` and its row. Writes return None: they are queued, and a failed one is raised on the next
call. Reads wait for the writes queued before them.
"""

from __future__ import annotations

import contextlib
from collections.abc import Sequence
from typing import Any, Protocol

from cell.trace.db import Part, PhysicalState


class TracePort(Protocol):
    """What the runner asks of the trace (the signatures are ``TraceDB``'s)."""

    def transaction(self) -> contextlib.AbstractContextManager[None]:
        """The writes of the block are committed together."""
        ...

    def flush(self) -> None:
        """Wait until every queued write is committed; raise a failed one."""
        ...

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
        """The write-ahead intent of a motion, awaited until it is durable."""
        ...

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
    ) -> None: ...

    def end_lot(self, lot_id: str, end_state: str, *, t: float | None = None) -> None: ...

    def new_part(
        self, lot_id: str, *, part_id: str | None = None, t: float | None = None, **fields: Any
    ) -> None: ...

    def update_part(self, part_id: str, *, t: float | None = None, **fields: Any) -> None: ...

    def step(
        self, part_id: str, step: str, t_start: float, t_end: float, ok: bool = True, detail: Any = None
    ) -> None: ...

    def state_change(
        self,
        lot_id: str | None,
        state: int,
        t_enter: float,
        duration_s: float,
        *,
        step: str | None = None,
        state_name: str | None = None,
    ) -> None: ...

    def settle_intent(self, outcome: str, *, t: float | None = None) -> None: ...

    def set_gripper(self, part_id: str | None) -> None: ...

    def load_pallet(
        self, rows: int, cols: int, *, pallet_id: int | None = None, t: float | None = None
    ) -> int: ...

    def empty_reject_bin(self, *, source: str, t: float | None = None) -> None: ...

    def answer_uncertain(self, part_id: str, there: bool, *, source: str, t: float | None = None) -> str: ...

    def operator_action(
        self,
        action: str,
        detail: Any = None,
        *,
        source: str,
        lot_id: str | None = None,
        t: float | None = None,
    ) -> None: ...

    def raise_alarm(
        self,
        lot_id: str | None,
        code: str,
        category: str,
        message: str,
        *,
        part_id: str | None = None,
        t: float | None = None,
    ) -> int: ...

    def clear_alarm(self, alarm_id: int, *, t: float | None = None) -> None: ...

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
    ) -> None: ...

    def evict_images(self, paths: Sequence[str], *, t: float | None = None) -> None: ...

    def physical_state(self) -> PhysicalState: ...

    def part(self, part_id: str) -> Part: ...

    def parts(self, lot_id: str | None = None) -> list[Part]: ...

    def max_part_number(self, lot_id: str) -> int: ...

    def part_counts(self, *, exclude_lot: str | None = None) -> dict[str, int]: ...
