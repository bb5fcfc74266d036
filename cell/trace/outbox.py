"""The outbox of a cell's spool: every change to the cell's rows, numbered in commit order, for the forwarder that
replays them on the plant's server (:mod:`cell.trace.sync`). A trace that is not a spool keeps none."""

from __future__ import annotations

import json
from collections.abc import Callable
from typing import Any

import sqlalchemy as sa

from cell.trace import schema as ts
from cell.trace.prepared import typed

_INSERT = ts.outbox.insert().values(seq=typed(ts.outbox.c.seq), change=typed(ts.outbox.c.change))
_LAST_SEQ = sa.select(ts.spool_state.c.value).where(ts.spool_state.c.key == "last_seq")


def _state_upsert() -> sa.Insert:
    from sqlalchemy.dialects.sqlite import insert  # a spool is always a SQLite file

    return (
        insert(ts.spool_state)
        .values(key=typed(ts.spool_state.c.key), value=typed(ts.spool_state.c.value))
        .on_conflict_do_update(index_elements=["key"], set_={"value": sa.literal_column("excluded.value")})
    )


_STATE_UPSERT = _state_upsert()


class Outbox:
    """The changes a spool's store (:class:`cell.trace.store.TraceStore`) makes, each a numbered JSON row
    written in the same transaction as the change; ``execute`` runs a compiled statement in it, ``scalar`` reads
    one value. ``seq`` is the last change's number: kept in the spool's state at each commit that recorded one,
    put back when its transaction is rolled back."""

    def __init__(
        self, execute: Callable[..., int], scalar: Callable[[sa.Executable], Any], *, on: bool
    ) -> None:
        self.on = on
        self.seq = 0
        self._execute = execute
        self._scalar = scalar

    def resume(self) -> None:
        """Continue the numbering where the spool left it (its tables exist by now)."""
        self.seq = int(self._scalar(_LAST_SEQ) or 0) if self.on else 0

    def record(self, op: str, table: sa.Table, **change: Any) -> None:
        if self.on:
            self.seq += 1
            payload = json.dumps({"op": op, "table": table.name, **change}, separators=(",", ":"))
            self._execute(_INSERT, None, seq=self.seq, change=payload)

    def committing(self, seq_at_begin: int) -> None:
        """Before the commit of a transaction begun at ``seq_at_begin``: the last number, if it recorded any."""
        if self.on and self.seq != seq_at_begin:
            self._execute(_STATE_UPSERT, None, key="last_seq", value=str(self.seq))
