"""One controller per cell: the OS lock, the lease row and (on a plant server) the advisory lock a process holds
while it drives a cell or changes its physical state offline.

* **The OS lock**: ``flock`` on ``<local trace file>.<cell>.lock`` beside the cell's SQLite trace (or its spool of
  a server's). The kernel releases it when the process dies, however it dies, so a lock is never stale. The file
  names its holder (JSON: pid, host, since, what) for the refusal of the next one.
* **The lease**: a row of ``leases`` (schema 5) in the local trace, with a heartbeat renewed every
  :data:`HEARTBEAT_S` while a controller runs, for readers that take no lock (``cell lot status``). A lease found
  when the OS lock was free belongs to a process that is gone: the new controller takes it over and the restart
  reconcile of ``cell run`` (the open lot, the washer in flight, the operator's Reset) runs as after any crash.
* **The advisory lock**: on a PostgreSQL trace, ``pg_try_advisory_lock`` per cell on a connection kept for the
  hold, so two cell PCs configured as the same cell cannot both drive it; the lease is written there too.
  A server that does not answer at start does not stop the cell (its trace goes to the spool): the lock is
  taken at the first heartbeat that reaches the server.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import os
import socket
import threading
import time
import zlib
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from pathlib import Path

import sqlalchemy as sa
import structlog

from cell.errors import CellBusy, InputError
from cell.trace.schema import leases

log = structlog.get_logger("cell.cell_lock")

#: The ``what`` of a controller's hold.
CONTROLLER = "cell run"
#: How often a running controller renews its lease.
HEARTBEAT_S = 2.0
#: A lease whose heartbeat is older than this many periods is reported as not renewed.
STALE_PERIODS = 3
#: The first key of the two-key advisory locks of this program (the second is the cell's): "WC".
_PG_LOCK_CLASS = 0x5743


@dataclass(frozen=True)
class Holder:
    """Who holds a cell: the process, the machine, since when, and which command."""

    pid: int
    host: str
    since: float
    what: str

    def describe(self) -> str:
        since = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(self.since))
        return f"pid {self.pid} on {self.host} since {since} ({self.what})"


def lock_path(local_trace: Path, cell_id: str) -> Path:
    """The OS lock file of ``cell_id`` beside its local trace file (one per cell: cells may share a file)."""
    safe = "".join(ch if ch.isalnum() or ch in "-_." else "_" for ch in cell_id)
    return local_trace.with_name(f"{local_trace.name}.{safe}.lock")


def _me(what: str) -> Holder:
    return Holder(os.getpid(), socket.gethostname(), time.time(), what)


def _read_holder(fd: int) -> Holder | None:
    try:
        data = json.loads(os.pread(fd, 4096, 0) or b"null")
        return Holder(int(data["pid"]), str(data["host"]), float(data["since"]), str(data["what"]))
    except (ValueError, TypeError, KeyError, OSError):
        return None  # not yet written by a holder that has just taken the lock


def _busy(cell_id: str, holder: Holder | None, where: object) -> CellBusy:
    name = holder.describe() if holder is not None else "another process"
    return CellBusy(cell_id, name, str(where), controller=holder is not None and holder.what == CONTROLLER)


def _pg_key(cell_id: str) -> int:
    return zlib.crc32(cell_id.encode()) - 2**31  # the int4 second key of pg_try_advisory_lock(int, int)


def read_lease(conn: sa.Connection, cell_id: str) -> Holder | None:
    row = conn.execute(sa.select(leases).where(leases.c.cell_id == cell_id)).mappings().first()
    return None if row is None else Holder(row["pid"], row["host"], row["t_since"], row["what"])


def lease_age_s(conn: sa.Connection, cell_id: str, now: float | None = None) -> float | None:
    """Seconds since the lease of ``cell_id`` was renewed (None: no lease)."""
    t = conn.execute(sa.select(leases.c.t_heartbeat).where(leases.c.cell_id == cell_id)).scalar()
    return None if t is None else (time.time() if now is None else now) - t


def _write_lease(conn: sa.Connection, cell_id: str, me: Holder) -> Holder | None:
    """Replace the lease of ``cell_id`` by ``me``; returns the lease it replaced (a stale one) if any."""
    with conn.begin():
        old = read_lease(conn, cell_id)
        conn.execute(sa.delete(leases).where(leases.c.cell_id == cell_id))
        conn.execute(
            sa.insert(leases).values(
                cell_id=cell_id,
                pid=me.pid,
                host=me.host,
                what=me.what,
                t_since=me.since,
                t_heartbeat=me.since,
            )
        )
    return old


def _beat(conn: sa.Connection, cell_id: str, me: Holder) -> None:
    with conn.begin():
        conn.execute(
            sa.update(leases)
            .where(leases.c.cell_id == cell_id, leases.c.pid == me.pid, leases.c.host == me.host)
            .values(t_heartbeat=time.time())
        )


def _drop(conn: sa.Connection, cell_id: str, me: Holder) -> None:
    with conn.begin():
        conn.execute(
            sa.delete(leases).where(
                leases.c.cell_id == cell_id, leases.c.pid == me.pid, leases.c.host == me.host
            )
        )


class CellHold:
    """A cell held by this process; :meth:`release` (or leaving the ``with`` block) frees it. A controller also
    :meth:`take_lease` once its restart checks let it run; ``stale``: the lease of a process that is gone, which
    that replaced."""

    def __init__(self, where, what: str, *, heartbeat_s: float = HEARTBEAT_S) -> None:
        self.cell_id = where.cell_id
        self.me = _me(what)
        self.stale: Holder | None = None
        self._where = where
        self._heartbeat_s = heartbeat_s
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._engine = self._pg_engine = None
        self._conn = self._pg = None
        self._away_logged = False
        local = Path(where.local_path)
        local.parent.mkdir(parents=True, exist_ok=True)
        self.path = lock_path(local, self.cell_id)
        self._fd = self._lock_file()
        try:
            self._take_server_lock()
        except BaseException:
            self.release()
            raise
        log.info("cell_lock.held", cell=self.cell_id, lock=str(self.path), what=what)

    def take_lease(self) -> Holder | None:
        """Record this hold as the cell's controller (the lease, renewed every :data:`HEARTBEAT_S`); returns the
        stale lease it replaced, if any. Called after the checks that may still refuse the run, so a refused run
        writes nothing into the trace."""
        try:
            self._open_lease()
            if self._pg is not None:
                _write_lease(self._pg, self.cell_id, self.me)
        except BaseException:
            self.release()
            raise
        self._thread = threading.Thread(target=self._heartbeat, name="cell-lease", daemon=True)
        self._thread.start()
        return self.stale

    def _open_lease(self) -> None:
        """Write the lease into the local trace once that file exists (a first run creates it after the lock)."""
        from cell.trace import TraceDB
        from cell.trace.engine import make_engine, parse_target

        local = Path(self._where.local_path)
        if self._conn is not None or not local.is_file():
            return
        # the file gets the current schema (a spool its outbox) as the run would open it
        TraceDB(local, cell_id=self.cell_id, spool=self._where.target.is_server).close()
        engine = make_engine(parse_target(local))
        try:
            conn = engine.connect()
            conn.info["immediate"] = True  # take the write lock up front: never a busy snapshot half-way
            self.stale = _write_lease(conn, self.cell_id, self.me)
        except BaseException:
            engine.dispose()
            raise
        self._engine, self._conn = engine, conn

    # --- the OS lock ------------------------------------------------------------------------------------------
    def _lock_file(self) -> int:
        try:  # never through a symlink planted in its place
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_CLOEXEC, 0o644)
        except OSError as exc:
            raise InputError(str(self.path), f"cannot open the cell's lock file ({exc.strerror})") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            holder = _read_holder(fd)
            os.close(fd)
            if exc.errno not in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                raise
            raise _busy(self.cell_id, holder, self.path) from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps(asdict(self.me)).encode(), 0)
        os.fsync(fd)
        return fd

    # --- the server's advisory lock -----------------------------------------------------------------------------
    def _take_server_lock(self) -> None:
        if not self._where.target.is_server or self._pg is not None:
            return
        from cell.trace.engine import make_engine

        if self._pg_engine is None:
            self._pg_engine = make_engine(self._where.target)
        try:
            conn = self._pg_engine.connect()
        except sa.exc.OperationalError as exc:
            if not self._away_logged:  # once per outage, not at every heartbeat
                error = str(exc.orig).strip().splitlines()[0]
                log.warning("cell_lock.server_away", cell=self.cell_id, error=error)
                self._away_logged = True
            return
        self._away_logged = False
        with conn.begin():
            got = conn.execute(
                sa.select(sa.func.pg_try_advisory_lock(_PG_LOCK_CLASS, _pg_key(self.cell_id)))
            ).scalar()
        if not got:
            with conn.begin():
                holder = read_lease(conn, self.cell_id)
            conn.close()
            raise _busy(self.cell_id, holder, self._where.target)
        self._pg = conn

    # --- the heartbeat --------------------------------------------------------------------------------------
    def _heartbeat(self) -> None:
        while not self._stop.wait(self._heartbeat_s):
            try:
                if self._conn is None:
                    self._open_lease()
                else:
                    _beat(self._conn, self.cell_id, self.me)
            # a busy or failing disk: the OS lock still holds the cell, only the readers' view is late
            except (sa.exc.SQLAlchemyError, InputError) as exc:
                log.warning("cell_lock.heartbeat_failed", cell=self.cell_id, error=str(exc).splitlines()[0])
            if not self._where.target.is_server:
                continue
            try:
                if self._pg is None:
                    self._take_server_lock()
                    if self._pg is not None:
                        _write_lease(self._pg, self.cell_id, self.me)
                else:
                    _beat(self._pg, self.cell_id, self.me)
            except CellBusy as exc:
                log.error("cell_lock.server_held", cell=self.cell_id, error=str(exc))
            except sa.exc.SQLAlchemyError as exc:  # the server went away: its session's lock is gone with it
                log.warning("cell_lock.server_lost", cell=self.cell_id, error=str(exc).splitlines()[0])
                with contextlib.suppress(Exception):
                    self._pg.close()
                self._pg = None

    def release(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
            self._thread = None
        for conn in (self._conn, self._pg):
            if conn is None:
                continue
            with contextlib.suppress(Exception):  # a server that is away forgets the session's lock itself
                _drop(conn, self.cell_id, self.me)
                if conn is self._pg:
                    with conn.begin():
                        conn.execute(
                            sa.select(sa.func.pg_advisory_unlock(_PG_LOCK_CLASS, _pg_key(self.cell_id)))
                        )
            with contextlib.suppress(Exception):
                conn.close()
        self._conn = self._pg = None
        for engine in (self._engine, self._pg_engine):
            if engine is not None:
                engine.dispose()
        self._engine = self._pg_engine = None
        if self._fd is not None:
            os.close(self._fd)  # the kernel drops the flock with the last descriptor
            self._fd = None

    def __enter__(self) -> CellHold:
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()


def hold_cell(where, what: str, *, lease: bool = False) -> CellHold:
    """Hold the cell of ``where`` (a :class:`cell.trace.where.CellTrace`) for ``what`` (``cell run``, ``cell lot
    pallet``), or raise :class:`CellBusy` naming the holder. ``lease``: take the controller's lease at once."""
    hold = CellHold(where, what)
    if lease:
        hold.take_lease()
    return hold


@contextlib.contextmanager
def offline_action(where, what: str) -> Iterator[None]:
    """An operator's action written into the trace while no controller runs the cell; refused while one does
    (the running controller takes the action at its console, HMI or PLC, never a write behind its back)."""
    try:
        hold = hold_cell(where, what)
    except CellBusy as exc:
        if exc.controller:
            exc.message += ": its controller is running; give the action there (console, HMI), not offline"
        raise
    with hold:
        yield


def controller_lease(where) -> tuple[Holder, float] | None:
    """(holder, seconds since its heartbeat) of the lease in the cell's local trace, for readers (None: none)."""
    from cell.trace.engine import make_engine, parse_target

    local = Path(where.local_path)
    if not local.is_file():
        return None
    engine = make_engine(parse_target(local), readonly=True)
    try:
        with engine.connect() as conn, conn.begin():
            if not sa.inspect(conn).has_table("leases"):
                return None
            holder = read_lease(conn, where.cell_id)
            return None if holder is None else (holder, lease_age_s(conn, where.cell_id) or 0.0)
    finally:
        engine.dispose()
