"""Trace writes off the control loop: a writer thread that owns its own ``TraceDB`` connection.

The controller hands every write to the writer and goes on; the writer applies them in order, grouping what
has queued up into one transaction. A write that fails (a bug, a full disk) is raised on the controller's next
trace call, so it is never silent. Reads and calls that return a value (``raise_alarm``) wait for the queue to
drain first.

Durability is unchanged in substance: a crash can lose the writes still queued (milliseconds of work), and what
they described is physical state the cell re-reads on restart (a washer found in the gripper is traced again,
alarm PART_FOUND).

A ``postgresql://`` target (a plant server) is written through the cell's local spool (``spool``, a SQLite file
next to the cell): the writer commits there, as on a cell of its own, and a :class:`cell.trace_sync.Forwarder`
replays the changes on the server in order. Calls that wait for their commit (the write-ahead ``intend``) are
therefore durable on the cell's disk whether the server answers or not; reads come from the spool, which
:meth:`~cell.trace_sync.Forwarder.sync_at_start` made the freshest of the two. While the forwarder is behind the
writer keeps an alarm ``TRACE_BEHIND`` open in the trace (it reaches the server with the rest).
"""

from __future__ import annotations

import contextlib
import queue
import threading
from pathlib import Path
from typing import Any

from cell.trace import DEFAULT_CELL_ID, TraceDB
from cell.trace_engine import parse_target

_STOP = object()
#: Alarm code of a cell whose trace server has not had its changes for a while.
BEHIND_ALARM = "TRACE_BEHIND"


def default_spool(cell_id: str, near: str | Path = "out") -> Path:
    """Where a cell spools its trace for a server unless its config says: ``out/<cell>-spool.db``."""
    return Path(near) / f"{cell_id}-spool.db"


class TraceWriter:
    #: calls handed to the writer without waiting
    DEFERRED = frozenset(
        {
            "start_lot",
            "end_lot",
            "new_part",
            "update_part",
            "step",
            "state_change",
            "clear_alarm",
            "settle_intent",
            "set_gripper",
            "operator_action",
            "add_image",
            "evict_images",
        }
    )

    def __init__(
        self,
        path: str | Path,
        *,
        cell_id: str | None = None,
        spool: str | Path | None = None,
        behind_alarm_s: float = 5.0,
        drain_timeout_s: float = 5.0,
        **db_kwargs: Any,
    ) -> None:
        self.target = parse_target(path)
        self.cell_id = cell_id
        self.forwarder = None
        if self.target.is_server:
            from cell.trace_sync import Forwarder

            cell_id = cell_id or DEFAULT_CELL_ID
            self.path = Path(spool) if spool is not None else default_spool(cell_id)
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self.forwarder = Forwarder(
                self.path, self.target.url, cell_id, behind_alarm_s=behind_alarm_s, on_behind=self._on_behind
            )
            db_kwargs["spool"] = True
        else:
            self.path = self.target.path
        self.start_source: str | None = None  # where the physical state came from at start (a server's spool)
        self._drain_timeout_s = drain_timeout_s
        self._behind_alarm: int | None = None
        db_kwargs["cell_id"] = cell_id
        self._queue: queue.Queue = queue.Queue()
        self._error: BaseException | None = None
        self._ready = threading.Event()
        self._db_kwargs = db_kwargs
        self._group: list | None = None
        self._thread = threading.Thread(target=self._run, name="trace-writer", daemon=True)
        self._thread.start()
        self._ready.wait()
        self._raise_pending()

    def _run(self) -> None:
        try:
            db = TraceDB(self.path, **self._db_kwargs)
            if self.forwarder is not None:
                self.start_source = self.forwarder.sync_at_start()
                self.forwarder.start()
        except BaseException as exc:  # noqa: BLE001 - handed to the caller
            self._error = exc
            self._ready.set()
            return
        self._ready.set()
        try:
            while True:
                batch = [self._queue.get()]
                while batch[-1] is not _STOP and not self._queue.empty():
                    batch.append(self._queue.get_nowait())
                calls = []
                for entry in batch:
                    if entry is _STOP:
                        continue
                    if entry[0] == "_behind":
                        calls.append(("_behind", entry[1], {}, None))
                    elif entry[0] == "_group":  # one transaction() block: never split across commits
                        calls.extend(entry[1])
                    else:
                        calls.append(entry)
                replies: list[tuple[queue.Queue, Any]] = []
                try:
                    with db.transaction():
                        for name, args, kwargs, reply in calls:
                            result = self._apply(db, name, args, kwargs)
                            if reply is not None:
                                replies.append((reply, result))
                except BaseException:  # noqa: BLE001 - one bad write must not take its batch-mates along
                    replies = self._one_by_one(db, calls)
                if self.forwarder is not None:
                    self.forwarder.kick()
                for reply, result in replies:  # only after the commit: a reader then sees the writes
                    reply.put(result)
                if batch[-1] is _STOP:
                    return
        finally:
            db.close()

    def _one_by_one(self, db: TraceDB, calls: list) -> list:
        """Apply ``calls`` each in its own transaction; the first failure is raised on the next call."""
        replies = []
        for name, args, kwargs, reply in calls:
            try:
                with db.transaction():
                    result = self._apply(db, name, args, kwargs)
            except BaseException as exc:  # noqa: BLE001 - raised on the controller's next call
                self._error = self._error or exc
                result = exc
            if reply is not None:
                replies.append((reply, result))
        return replies

    def _apply(self, db: TraceDB, name: str, args: tuple, kwargs: dict) -> Any:
        if name != "_behind":
            return getattr(db, name)(*args, **kwargs)
        behind, message = args
        if behind and self._behind_alarm is None:
            lots = db.open_lots()
            self._behind_alarm = db.raise_alarm(
                lots[-1].lot_id if lots else None, BEHIND_ALARM, "warning", message
            )
        elif not behind and self._behind_alarm is not None:
            db.clear_alarm(self._behind_alarm)
            self._behind_alarm = None
        return None

    def _on_behind(self, behind: bool, message: str) -> None:
        """From the forwarder's thread: the alarm is written by the writer thread, in order with the rest."""
        self._queue.put(("_behind", (behind, message), {}, None))

    def sync_status(self):
        """The forwarder's :class:`cell.trace_sync.SyncStatus` (None for a trace that is not on a server)."""
        return self.forwarder.status() if self.forwarder is not None else None

    def sync(self, timeout_s: float = 10.0) -> bool:
        """Commit the queued writes, then wait until the server has them (True; always True without a server)."""
        self.flush()
        return self.forwarder.drain(timeout_s) if self.forwarder is not None else True

    def _raise_pending(self) -> None:
        if self._error is not None:
            exc, self._error = self._error, None
            raise exc

    def _call(self, name: str, args: tuple, kwargs: dict) -> Any:
        self._raise_pending()
        if self._group is not None:
            if name not in self.DEFERRED:
                raise RuntimeError(f"trace.{name} returns a value: call it outside a transaction() block")
            self._group.append((name, args, kwargs, None))
            return None
        if name in self.DEFERRED:
            self._queue.put((name, args, kwargs, None))
            return None
        reply: queue.Queue = queue.Queue(maxsize=1)
        self._queue.put((name, args, kwargs, reply))
        result = reply.get()
        if isinstance(result, BaseException):
            if self._error is result:
                self._error = None
            raise result
        self._raise_pending()  # a write queued before this call failed
        return result

    def __getattr__(self, name: str):
        if name.startswith("_") or not callable(getattr(TraceDB, name, None)):
            raise AttributeError(name)
        return lambda *args, **kwargs: self._call(name, args, kwargs)

    @contextlib.contextmanager
    def transaction(self):
        """The writes of the block are committed together (one queue entry: the writer cannot split them)."""
        if self._group is not None:
            yield  # nested: joins the outer block
            return
        self._group = []
        try:
            yield
        except BaseException:
            self._group = None
            raise
        group, self._group = self._group, None
        if group:
            self._queue.put(("_group", group, None, None))

    def flush(self) -> None:
        """Wait until every queued write is committed; raise a failed one."""
        self._call("lots", (), {})

    def close(self) -> None:
        """Commit every queued write; with a server, send the spool for up to ``drain_timeout_s`` (what is left
        is sent at the next start)."""
        if self._thread.is_alive():
            self._queue.put(_STOP)
            self._thread.join()
        if self.forwarder is not None:
            self.forwarder.stop(self._drain_timeout_s)
        self._raise_pending()
