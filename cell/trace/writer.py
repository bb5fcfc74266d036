"""Trace writes off the control loop: a writer thread that owns its own ``TraceDB`` connection.

:class:`TraceWriter` is that thread, its queue and its commits (:class:`TraceCommitter`) with the trace's calls
mixed in, named one by one, one class a job as ``TraceDB``'s (:mod:`cell.trace.calls`).

The controller hands every write to the writer and goes on; the writer applies them in order, grouping what
has queued up into one transaction. A write that fails (a bug, a full disk) is raised on the controller's next
trace call, so it is never silent. Reads and calls that return a value (``raise_alarm``) wait for the queue to
drain first.

Durability is unchanged in substance: a crash can lose the writes still queued (milliseconds of work), and what
they described is physical state the cell re-reads on restart (a washer found in the gripper is traced again,
alarm PART_FOUND).

A ``postgresql://`` target (a plant server) is written through the cell's local spool (``spool``, a SQLite file
next to the cell): the writer commits there, as on a cell of its own, and a :class:`cell.trace.sync.Forwarder`
replays the changes on the server in order. Calls that wait for their commit (the write-ahead ``intend``) are
therefore durable on the cell's disk whether the server answers or not; reads come from the spool, which
:meth:`~cell.trace.sync.Forwarder.sync_at_start` made the freshest of the two. While the forwarder is behind the
writer keeps an alarm ``TRACE_BEHIND`` open in the trace (it reaches the server with the rest).

Durable intents: a batch that holds an intent, its settle or a pallet exchange (:data:`TraceCommitter.DURABLE`)
is committed with ``synchronous=FULL`` (the WAL is synced, with every earlier commit in it), the rest stays
NORMAL; then the intent mark beside the DB is written (:mod:`cell.trace.mark`). A storage fault (disk full,
read-only, an I/O error) is a :class:`TraceWriteFailed`: the calls that wait for their commit (``intend``,
reads) raise it, the deferred writes are kept in order and tried again with the next call, so once the fault
clears nothing of what happened is missing.
"""

from __future__ import annotations

import asyncio
import contextlib
import queue
import sqlite3
import threading
import time
from pathlib import Path
from typing import Any

import sqlalchemy as sa

from cell.trace.calls import EventCalls, LotCalls, PartCalls, PhysicalCalls
from cell.trace.db import DEFAULT_CELL_ID, TraceDB
from cell.trace.engine import parse_target
from cell.trace.mark import MarkFile, TraceLost, behind, known_mark, mark_path, read_mark

_STOP = object()
#: A queue entry that writes nothing: its reply comes once what was queued before it is committed.
_FLUSH = "_flush"
#: Alarm code of a cell whose trace server has not had its changes for a while.
BEHIND_ALARM = "TRACE_BEHIND"


class TraceWriteFailed(Exception):
    """The trace's storage refused a write (disk full, read-only, an I/O error): alarm ``TRACE_WRITE_FAILED``.
    ``path`` the file, ``reason`` the OS's (or SQLite's) error."""

    def __init__(self, path: str | Path, reason: str) -> None:
        self.path = str(path)
        self.reason = reason
        super().__init__(f"trace write failed: {path}: {reason}")


#: SQLite result codes of a storage fault (a full, read-only, failing or vanished file; another's lock)
STORAGE_CODES = (
    "SQLITE_FULL",
    "SQLITE_IOERR",
    "SQLITE_READONLY",
    "SQLITE_CANTOPEN",
    "SQLITE_CORRUPT",
    "SQLITE_NOTADB",
    "SQLITE_BUSY",
    "SQLITE_LOCKED",
    "SQLITE_PERM",
    "SQLITE_PROTOCOL",
    "SQLITE_NOLFS",
)


def storage_reason(exc: BaseException) -> str | None:
    """The OS's (or SQLite's) error of a storage fault, or None when ``exc`` is not one (a program error)."""
    if isinstance(exc, OSError):
        return f"{exc.strerror or exc} (errno {exc.errno})"
    orig = getattr(exc, "orig", None) if isinstance(exc, sa.exc.DBAPIError) else exc
    if type(orig) not in (sqlite3.OperationalError, sqlite3.DatabaseError):
        return None
    name = getattr(orig, "sqlite_errorname", None)
    if name is not None and not name.startswith(STORAGE_CODES):
        return None  # SQLITE_ERROR and the like: a wrong statement, not the disk
    return str(orig).strip() + (f" ({name})" if name else "")


class _Reply:
    """A reply slot the writer thread fills once for a caller that waits: a lock held until then (every waiting
    call makes one; a ``queue.Queue`` would cost ten times as much to make)."""

    __slots__ = ("_lock", "_result")

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._lock.acquire()
        self._result: Any = None

    def put(self, result: Any) -> None:
        self._result = result
        self._lock.release()

    def get(self) -> Any:
        self._lock.acquire()
        return self._result


class _FutureReply:
    """A reply slot the writer thread fills for a caller awaiting on an event loop."""

    def __init__(self, loop: asyncio.AbstractEventLoop) -> None:
        self._loop = loop
        self.future: asyncio.Future = loop.create_future()

    def put(self, result: Any) -> None:
        self._loop.call_soon_threadsafe(self._set, result)

    def _set(self, result: Any) -> None:
        if not self.future.done():
            self.future.set_result(result)


def default_spool(cell_id: str, near: str | Path = "out") -> Path:
    """Where a cell spools its trace for a server unless its config says: ``out/<cell>-spool.db``."""
    return Path(near) / f"{cell_id}-spool.db"


class TraceCommitter:
    """The writer thread and its queue: one ``TraceDB`` connection of its own, the calls applied in order, what has
    queued up committed in one transaction. The named calls (:mod:`cell.trace.calls`) go through :meth:`_call`
    and :meth:`_call_async`."""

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
    #: calls whose commit is synced (FULL) and marked: where a washer is, and the intents that move it
    DURABLE = frozenset(
        {"intend", "settle_intent", "load_pallet", "answer_uncertain", "empty_reject_bin", "set_gripper"}
    )

    def __init__(
        self,
        path: str | Path,
        *,
        cell_id: str | None = None,
        spool: str | Path | None = None,
        behind_alarm_s: float = 5.0,
        drain_timeout_s: float = 5.0,
        durable: bool = True,
        intent_sync: str = "FULL",
        mark_sync: bool | None = None,
        **db_kwargs: Any,
    ) -> None:
        """The mark is synced only where the commit before it was not (``mark_sync=None``): after a FULL
        commit a power cut can leave the mark behind its DB, never ahead, which the start check accepts.
        ``durable=False`` commits intents like the rest and writes no mark; ``intent_sync="NORMAL"`` keeps the
        intents' commits NORMAL (then only the synced mark is durable: a journal beside the DB); these and
        ``mark_sync`` are the benchmark's comparisons."""
        self.target = parse_target(path)
        self.cell_id = cell_id
        self.forwarder = None
        if self.target.is_server:
            from cell.trace.sync import Forwarder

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
        self._queue: queue.SimpleQueue = queue.SimpleQueue()  # its C put and get: the writer's hot path
        self._error: BaseException | None = None
        self._ready = threading.Event()
        self._db_kwargs = db_kwargs
        self._group: list | None = None
        self._durable = durable
        self._intent_sync = intent_sync
        self._mark_sync = intent_sync != "FULL" if mark_sync is None else mark_sync
        self.mark: MarkFile | None = None
        self._kept: list = []  # deferred writes a storage fault kept, tried again with the next call
        self.commits = {"FULL": 0, "NORMAL": 0}  # the writer's commits so far, durable (FULL) and not
        self.fault: TraceWriteFailed | None = (
            None  # the storage fault in force (None: the last commit worked)
        )
        self._thread = threading.Thread(target=self._run, name="trace-writer", daemon=True)
        self._thread.start()
        self._ready.wait()
        self._raise_pending()

    def _open(self) -> TraceDB:
        db = TraceDB(self.path, **self._db_kwargs)
        if self._durable and db.dialect == "sqlite" and self.mark is None:
            mark = read_mark(mark_path(self.path))
            why = behind(db, mark) if mark is not None else None
            if why is not None:
                db.close()
                raise TraceLost(str(self.path), f"the trace is behind its mark: {why}")
            self.mark = MarkFile(mark_path(self.path), sync=self._mark_sync)
        return db

    def _run(self) -> None:
        db: TraceDB | None = None
        try:
            db = self._open()
            if self.forwarder is not None:
                self.start_source = self.forwarder.sync_at_start()
                self.forwarder.start()
        except BaseException as exc:  # noqa: BLE001 - handed to the caller
            if db is not None:
                db.close()
            self._error = exc
            self._ready.set()
            return
        self._ready.set()
        try:
            while True:
                batch = [self._queue.get()]
                while batch[-1] is not _STOP and not self._queue.empty():
                    batch.append(self._queue.get_nowait())
                calls, self._kept = self._kept, []
                for entry in batch:
                    if entry is _STOP:
                        continue
                    if entry[0] == "_behind":
                        calls.append(("_behind", entry[1], {}, None))
                    elif entry[0] == "_group":  # one transaction() block: never split across commits
                        calls.extend(entry[1])
                    else:
                        calls.append(entry)
                if all(c[0] == _FLUSH for c in calls):  # nothing to write: the flush's wait is over
                    replies = [(c[3], None) for c in calls]
                else:
                    db, replies = self._commit(db, calls)
                if self.forwarder is not None:
                    self.forwarder.kick()
                for reply, result in replies:  # only after the commit: a reader then sees the writes
                    reply.put(result)
                if batch[-1] is _STOP:
                    if self.fault is not None and self._kept:
                        self._error = self._error or self.fault
                    return
        finally:
            if db is not None:
                db.close()
            if self.mark is not None:
                self.mark.close()

    def _commit(self, db: TraceDB | None, calls: list, *, split: bool = True) -> tuple[TraceDB | None, list]:
        """Apply ``calls`` in one transaction (synced and marked when one of them is durable). Returns the DB
        (None after a storage fault: it is opened anew for the next try) and the replies. A program error
        (a bad write) splits the batch (``split``): each call is then committed alone."""
        durable = self._durable and any(c[0] in self.DURABLE for c in calls)
        replies: list[tuple[Any, Any]] = []
        committed = False
        try:
            if db is None:
                db = self._open()
            # the level of this commit; it stays for the next one (a part's commits are mostly durable: two
            # switches per part, not two per commit)
            db.set_synchronous(self._intent_sync if durable else self._db_kwargs.get("synchronous", "FULL"))
            mark = None
            with db.transaction():
                for name, args, kwargs, reply in calls:
                    result = self._apply(db, name, args, kwargs)
                    if reply is not None:
                        replies.append((reply, result))
                if durable and self.mark is not None:
                    # of the transaction it describes (kept by its writes, or read in it), framed before the
                    # commit, written after it
                    mark = self.mark.frame(known_mark(db))
            committed = True
            self.commits["FULL" if durable else "NORMAL"] += 1
            if mark is not None:
                self.mark.put(mark)
            self.fault = None
            return db, replies
        except BaseException as exc:  # noqa: BLE001 - sorted below: a storage fault, or one bad write
            reason = storage_reason(exc)
            if reason is None and not committed and db is not None and split:
                return self._one_by_one(db, calls)  # one bad write must not take its batch-mates along
            if reason is None:  # raised on the controller's next call
                self._error = self._error or exc
                return db, [(c[3], exc) for c in calls if c[3] is not None]
            self.fault = TraceWriteFailed(self.path, reason)
            if db is not None:
                with contextlib.suppress(Exception):
                    db.close()
            if not committed:
                self._kept = [c for c in calls if c[3] is None]  # what happened stays to be written
            return None, [(c[3], self.fault) for c in calls if c[3] is not None]

    def _one_by_one(self, db: TraceDB | None, calls: list) -> tuple[TraceDB | None, list]:
        """Apply ``calls`` each in its own transaction; the first failure is raised on the next call. After a
        storage fault the rest is kept for the next try."""
        replies: list = []
        for k, call in enumerate(calls):
            db, r = self._commit(db, [call], split=False)
            replies += r
            if self.fault is not None:
                self._kept += [c for c in calls[k + 1 :] if c[3] is None]
                replies += [(c[3], self.fault) for c in calls[k + 1 :] if c[3] is not None]
                break
        return db, replies

    def _apply(self, db: TraceDB, name: str, args: tuple, kwargs: dict) -> Any:
        if name == _FLUSH:
            return None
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
        """The forwarder's :class:`cell.trace.sync.SyncStatus` (None for a trace that is not on a server)."""
        return self.forwarder.status() if self.forwarder is not None else None

    def sync(self, timeout_s: float = 10.0) -> bool:
        """Commit the queued writes, then wait until the server has them (True; always True without a server)."""
        self.flush()
        return self.forwarder.drain(timeout_s) if self.forwarder is not None else True

    def _send_before_stop(self) -> None:
        """Send the spool while the writer still runs: a forwarder that catches up only now clears
        TRACE_BEHIND through the writer (:meth:`_on_behind`), and that clear must reach the server as well."""
        deadline = time.monotonic() + self._drain_timeout_s
        self._committed()
        if not self.forwarder.drain(self._drain_timeout_s):
            return  # the server is still away: the alarm stays open, the spool is sent at the next start
        while self.forwarder.status().behind and time.monotonic() < deadline:
            self.forwarder.kick()  # its next round finds nothing to send and reports the catch-up
            time.sleep(0.02)
        self._committed()
        self.forwarder.drain(max(0.0, deadline - time.monotonic()))

    def _committed(self) -> None:
        """Wait until the writer thread has committed what is queued; a failure stays for the caller's next
        call (as every write's does)."""
        reply = _Reply()
        self._queue.put((_FLUSH, (), {}, reply))
        reply.get()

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
        reply = _Reply()
        self._queue.put((name, args, kwargs, reply))
        return self._result(reply.get())

    def _result(self, result: Any) -> Any:
        if isinstance(result, BaseException):
            if self._error is result:
                self._error = None
            raise result
        self._raise_pending()  # a write queued before this call failed
        return result

    async def _call_async(self, name: str, args: tuple, kwargs: dict) -> Any:
        """:meth:`_call` of a call that waits, awaited: the event loop runs on while the writer commits (and
        syncs) it."""
        self._raise_pending()
        if self._group is not None:
            raise RuntimeError(f"trace.{name} returns a value: call it outside a transaction() block")
        reply = _FutureReply(asyncio.get_running_loop())
        self._queue.put((name, args, kwargs, reply))
        return self._result(await reply.future)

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
        self._raise_pending()
        if self._group is not None:
            raise RuntimeError("trace.flush waits for its commit: call it outside a transaction() block")
        reply = _Reply()
        self._queue.put((_FLUSH, (), {}, reply))
        self._result(reply.get())

    def close(self) -> None:
        """Commit every queued write; with a server, send the spool for up to ``drain_timeout_s`` (what is left
        is sent at the next start)."""
        if self.forwarder is not None and self._thread.is_alive() and self.fault is None:
            self._send_before_stop()
        if self._thread.is_alive():
            self._queue.put(_STOP)
            self._thread.join()
        if self.forwarder is not None:
            self.forwarder.stop(self._drain_timeout_s)
        self._raise_pending()


class TraceWriter(LotCalls, PartCalls, EventCalls, PhysicalCalls, TraceCommitter):
    """The trace behind the :class:`~cell.trace.port.TracePort`: the writer thread (:class:`TraceCommitter`) with
    the calls of the lots (:class:`~cell.trace.calls.LotCalls`), the parts and their steps
    (:class:`~cell.trace.calls.PartCalls`), the alarms, state visits, images and operator actions
    (:class:`~cell.trace.calls.EventCalls`) and the physical state with its intents
    (:class:`~cell.trace.calls.PhysicalCalls`). Opening it: :class:`TraceCommitter`."""
