"""A cell's trace on a plant server: the local spool and the forwarder that replays it on PostgreSQL in order.

The cell writes its trace into a local SQLite spool (a full :class:`cell.trace.db.TraceDB` of its own cell, opened
with ``spool=True``), so every write, the write-ahead intents included, is committed on the cell's disk before
the runner goes on, whether the server answers or not. Each row change is appended in the same transaction to
the spool's ``outbox`` with a sequence number. The :class:`Forwarder` thread sends the outbox to the server in
sequence order, many changes per server transaction, and in that transaction moves the cell's ``sync_marks``
row to the last sequence number applied: a change is applied once even if the cell dies between the server's
commit and the local delete (the idempotent key is (cell id, sequence number); rows are upserted by their
primary keys besides). While the server is unreachable the outbox grows; after ``behind_alarm_s`` the
forwarder reports the cell behind (an alarm in the trace, see :mod:`cell.trace.writer`) until it has caught up.

At start, :meth:`Forwarder.sync_at_start` makes the spool the freshest of the two: unsent changes are sent
first; a server that knows more of this cell than the spool (a new or restored cell PC) is copied into the spool.
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import sqlalchemy as sa
import structlog
from sqlalchemy.dialects.postgresql import insert as pg_insert

from cell.trace import schema as ts
from cell.trace.db import TraceError
from cell.trace.engine import make_engine, parse_target

log = structlog.get_logger("cell.trace_sync")

#: Changes per server transaction.
BATCH = 2000
#: Waits between tries while the server does not answer (s): doubled up to the last value.
RETRY_S = (0.2, 0.5, 1.0, 2.0)


@dataclass(frozen=True)
class SyncStatus:
    pending: int
    connected: bool
    sent: int
    last_error: str | None
    behind: bool


def _key_cols(table: sa.Table) -> list[str]:
    return [c.name for c in table.primary_key.columns]


def apply_changes(conn: sa.Connection, changes: list[dict[str, Any]]) -> None:
    """Apply spooled row changes on the server connection, in order; consecutive inserts into one table with the
    same columns go as one statement (an upsert: applying a change twice leaves the same row)."""
    i = 0
    while i < len(changes):
        ch = changes[i]
        table = ts.metadata.tables[ch["table"]]
        if ch["op"] == "insert":
            cols = tuple(ch["row"])
            j = i + 1
            while (
                j < len(changes)
                and changes[j]["op"] == "insert"
                and changes[j]["table"] == ch["table"]
                and tuple(changes[j]["row"]) == cols
            ):
                j += 1
            stmt = pg_insert(table)
            keys = _key_cols(table)
            rest = [c for c in cols if c not in keys]
            stmt = (
                stmt.on_conflict_do_update(index_elements=keys, set_={c: stmt.excluded[c] for c in rest})
                if rest
                else stmt.on_conflict_do_nothing(index_elements=keys)
            )
            conn.execute(stmt, [changes[k]["row"] for k in range(i, j)])
            i = j
            continue
        where = sa.and_(*(table.c[k] == v for k, v in ch["key"].items()))
        if ch["op"] == "update":
            conn.execute(table.update().where(where).values(**ch["values"]))
        elif ch["op"] == "delete":
            conn.execute(table.delete().where(where))
        else:
            raise TraceError(f"spooled change {ch['op']!r} of {ch['table']}: unknown operation")
        i += 1


def server_mark(conn: sa.Connection, cell_id: str, *, lock: bool = False) -> int | None:
    stmt = sa.select(ts.sync_marks.c.last_seq).where(ts.sync_marks.c.cell_id == cell_id)
    return conn.execute(stmt.with_for_update() if lock else stmt).scalar()


class Forwarder:
    """Sends the outbox of the spool at ``spool_path`` to the server at ``url`` on its own thread."""

    def __init__(
        self,
        spool_path: str | Path,
        url: str,
        cell_id: str,
        *,
        behind_alarm_s: float = 5.0,
        on_behind: Callable[[bool, str], None] | None = None,
    ) -> None:
        self.spool_path = Path(spool_path)
        self.server = parse_target(url)
        self.cell_id = cell_id
        self.behind_alarm_s = behind_alarm_s
        self.on_behind = on_behind
        self._local = make_engine(parse_target(self.spool_path), one_connection=False)
        self._remote = make_engine(self.server)
        self._kick = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._connected = False
        self._sent = 0
        self._last_error: str | None = None
        self._failing_since: float | None = None
        self._behind = False
        self._log = log.bind(cell=cell_id, server=str(self.server))

    # --- local spool ----------------------------------------------------------------------------------------

    def _pending(self, limit: int = BATCH) -> list[tuple[int, dict[str, Any]]]:
        with self._local.connect() as conn, conn.begin():
            rows = conn.execute(sa.select(ts.outbox).order_by(ts.outbox.c.seq).limit(limit)).all()
        return [(seq, json.loads(change)) for seq, change in rows]

    def pending_count(self) -> int:
        with self._local.connect() as conn, conn.begin():
            return int(conn.execute(sa.select(sa.func.count()).select_from(ts.outbox)).scalar())

    def _forget(self, upto_seq: int) -> None:
        with self._local.connect() as conn:
            conn.info["immediate"] = True
            with conn.begin():
                conn.execute(ts.outbox.delete().where(ts.outbox.c.seq <= upto_seq))

    def _local_seq(self, conn: sa.Connection) -> int:
        value = conn.execute(
            sa.select(ts.spool_state.c.value).where(ts.spool_state.c.key == "last_seq")
        ).scalar()
        return int(value or 0)

    # --- server ---------------------------------------------------------------------------------------------

    def send_once(self) -> int:
        """Send one batch of the outbox; returns the number of changes the server applied now."""
        batch = self._pending()
        if not batch:
            return 0
        with self._remote.connect() as conn, conn.begin():
            mark = server_mark(conn, self.cell_id, lock=True)
            fresh = [(seq, ch) for seq, ch in batch if mark is None or seq > mark]
            apply_changes(conn, [ch for _, ch in fresh])
            last = batch[-1][0]
            if mark is None:
                conn.execute(
                    ts.sync_marks.insert().values(cell_id=self.cell_id, last_seq=last, t=time.time())
                )
            elif last > mark:
                conn.execute(
                    ts.sync_marks.update()
                    .where(ts.sync_marks.c.cell_id == self.cell_id)
                    .values(last_seq=last, t=time.time())
                )
        self._forget(last)
        return len(fresh)

    def sync_at_start(self) -> str:
        """Make the spool the freshest of the two before the cell reads its physical state: send what is
        unsent, or take the server's rows of this cell when it knows more. Returns ``"local"``, ``"server"``
        (the spool was refreshed from the server) or ``"unreachable"`` (the spool is used as it is)."""
        try:
            with self._local.connect() as lconn, lconn.begin():
                local_seq = self._local_seq(lconn)
                local_rows = lconn.execute(
                    sa.select(sa.func.count()).select_from(ts.lots).where(ts.lots.c.cell_id == self.cell_id)
                ).scalar()
            with self._remote.connect() as rconn, rconn.begin():
                mark = server_mark(rconn, self.cell_id) or 0
                server_rows = rconn.execute(
                    sa.select(sa.func.count()).select_from(ts.lots).where(ts.lots.c.cell_id == self.cell_id)
                ).scalar()
            pending = self.pending_count()
            if mark > local_seq and pending:
                raise TraceError(
                    f"cell {self.cell_id}: the server has its changes up to {mark}, this spool only up to {local_seq} "
                    f"with {pending} unsent: two cell PCs write as one cell id"
                )
            if pending:
                while self.send_once():
                    continue  # one batch of the outbox per call, until it is empty
                self._connected = True
                return "local"
            if mark > local_seq or (server_rows and not local_rows):
                self._copy_from_server(mark)
                self._connected = True
                return "server"
            self._connected = True
            return "local"
        except sa.exc.OperationalError as exc:
            self._failed(exc)
            return "unreachable"

    def _copy_from_server(self, mark: int) -> None:
        with self._remote.connect() as rconn, rconn.begin(), self._local.connect() as lconn:
            lconn.info["immediate"] = True
            with lconn.begin():
                for table in reversed(ts.CELL_TABLES):
                    lconn.execute(table.delete().where(table.c.cell_id == self.cell_id))
                for table in ts.CELL_TABLES:
                    rows = [
                        dict(r)
                        for r in rconn.execute(
                            sa.select(table).where(table.c.cell_id == self.cell_id)
                        ).mappings()
                    ]
                    if rows:
                        lconn.execute(table.insert(), rows)
                upsert = sa.dialects.sqlite.insert(ts.spool_state).values(key="last_seq", value=str(mark))
                lconn.execute(upsert.on_conflict_do_update(index_elements=["key"], set_={"value": str(mark)}))
        self._log.warning("trace.spool_refreshed_from_server", last_seq=mark)

    # --- thread ---------------------------------------------------------------------------------------------

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name=f"trace-forwarder-{self.cell_id}", daemon=True)
        self._thread.start()

    def kick(self) -> None:
        self._kick.set()

    def _failed(self, exc: BaseException) -> None:
        reason = (
            str(getattr(exc, "orig", None) or exc).strip().splitlines()[0] if str(exc) else type(exc).__name__
        )
        if self._connected or self._last_error != reason:
            self._log.warning("trace.server_unreachable", error=reason)
        self._connected = False
        self._last_error = reason
        self._remote.dispose()
        if self._failing_since is None:
            self._failing_since = time.monotonic()

    def _run(self) -> None:
        tries = 0
        while True:
            try:
                sent = self.send_once()
                if not self._connected:
                    self._log.info("trace.server_back", error=self._last_error)
                self._connected, self._failing_since, tries = True, None, 0
                self._sent += sent
                if sent:
                    continue
                if self._behind:
                    self._behind = False
                    self._log.info("trace.caught_up", sent=self._sent)
                    if self.on_behind:
                        self.on_behind(False, "the trace server has every change of this cell again")
            except sa.exc.DBAPIError as exc:
                self._failed(exc)
                tries += 1
                pending = self.pending_count()
                if (
                    not self._behind
                    and pending
                    and time.monotonic() - (self._failing_since or time.monotonic()) >= self.behind_alarm_s
                ):
                    self._behind = True
                    message = (
                        f"trace server {self.server} unreachable for {self.behind_alarm_s:g} s: {pending} changes "
                        f"kept in the local spool {self.spool_path} ({self._last_error})"
                    )
                    self._log.warning("trace.behind", pending=pending)
                    if self.on_behind:
                        self.on_behind(True, message)
                if self._stop.is_set():
                    return
                self._kick.wait(RETRY_S[min(tries, len(RETRY_S)) - 1])
                self._kick.clear()
                continue
            if self._stop.is_set():
                return
            self._kick.wait(0.5)
            self._kick.clear()

    def drain(self, timeout_s: float) -> bool:
        """Wait until the server has every change spooled so far (True) or ``timeout_s`` passes (False)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.pending_count() == 0:
                return True
            self._kick.set()
            time.sleep(0.05)
        return self.pending_count() == 0

    def status(self) -> SyncStatus:
        return SyncStatus(self.pending_count(), self._connected, self._sent, self._last_error, self._behind)

    def stop(self, drain_timeout_s: float = 5.0) -> bool:
        """Send what can be sent within ``drain_timeout_s``, then stop; the rest stays in the spool for the next
        start. Returns whether everything was sent."""
        done = self.drain(drain_timeout_s) if self._thread is not None else self.pending_count() == 0
        self._stop.set()
        self._kick.set()
        if self._thread is not None:
            self._thread.join(timeout=10)
        self._local.dispose()
        self._remote.dispose()
        if not done:
            self._log.warning("trace.spool_left", pending=self.pending_count(), spool=str(self.spool_path))
        return done
