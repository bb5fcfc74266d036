"""The reports' read-only connection to a trace DB through its bare DB-API driver (sqlite3 or psycopg).

A report is a handful of aggregate queries; loading SQLAlchemy and building its engine took longer than running
them, so the reports send their SQL text (:mod:`cell.report.production`) straight to the driver, and only the
driver of the DB's kind is imported. The schema check is one read of the ``meta`` table's version (the full check
and the migration of an older file are the writers' job, :class:`cell.trace.store.TraceStore`); the refusals and
their messages are the same as there.

Rows come back as tuples (:meth:`TraceReader.rows`) or as dicts by column name (:meth:`TraceReader.dicts`). Every
statement sent, with its parameters, is also appended to ``record`` when one is given (``cell bench trace`` sends
the same statements through the bare driver).
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

from cell.errors import InputError
from cell.trace_target import (
    APPLICATION_NAME,
    CONNECT_TIMEOUT_S,
    SCHEMA_VERSION,
    TraceTarget,
    newer_message,
    older_message,
    parse_target,
)

#: The cheap schema check: the version the writing program left in ``meta``.
VERSION_SQL = "SELECT value FROM meta WHERE key='schema_version'"
#: SQLite's read settings: a writer's forwarder may hold the file's lock briefly (as in
#: :func:`cell.trace.engine.make_engine`).
SQLITE_BUSY_TIMEOUT_MS = 30000


def _reason(exc: Exception) -> str:
    """The driver's reason in one line (libpq's messages run over several)."""
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


class TraceReader:
    """An open, checked, read-only trace. ``dialect`` is ``"sqlite"`` or ``"postgresql"``; ``ph`` the driver's
    placeholder for one parameter (``?`` or ``%s``)."""

    def __init__(self, db: str | Path, *, record: list[tuple[str, tuple]] | None = None) -> None:
        self.target: TraceTarget = parse_target(db)
        self.where = str(self.target)  # for messages: never the password
        self.given = str(db)  # as the command line named it
        self.record = record
        self.dialect = "postgresql" if self.target.is_server else "sqlite"
        self.ph = "%s" if self.target.is_server else "?"
        self._depth = 0
        self._conn = self._connect()
        try:
            self._check_schema()
        except BaseException:
            self._conn.close()
            raise

    def _connect(self) -> Any:
        if self.target.is_server:
            import psycopg

            try:
                return psycopg.connect(
                    self.target.libpq_url,
                    connect_timeout=CONNECT_TIMEOUT_S,
                    application_name=APPLICATION_NAME,
                )
            except psycopg.OperationalError as exc:
                raise InputError(self.where, f"trace DB not reachable ({_reason(exc)})") from None
        import sqlite3

        path = self.target.path
        if not path.is_file():
            raise InputError(self.where, "no such trace DB")
        try:
            conn = sqlite3.connect(f"file:{path}?mode=ro", uri=True, isolation_level=None)
            conn.execute(f"PRAGMA busy_timeout={SQLITE_BUSY_TIMEOUT_MS}")
        except sqlite3.OperationalError as exc:
            raise InputError(self.where, f"trace DB not reachable ({exc})") from None
        return conn

    def _driver_errors(self) -> tuple[type[Exception], type[Exception], type[Exception]]:
        """(no such table, the server or file not usable now, any other database error) of this driver; SQLite
        names a missing table only in the message of its OperationalError."""
        if self.target.is_server:
            import psycopg

            return psycopg.errors.UndefinedTable, psycopg.OperationalError, psycopg.DatabaseError
        import sqlite3

        return sqlite3.OperationalError, sqlite3.OperationalError, sqlite3.DatabaseError

    def _check_schema(self) -> None:
        no_table, unreachable, db_error = self._driver_errors()
        try:
            with self.reading():
                row = self.rows(VERSION_SQL)
        except (no_table, unreachable) as exc:
            if isinstance(exc, no_table) and (self.dialect != "sqlite" or "no such table" in str(exc)):
                raise InputError(self.where, "not a trace DB (no meta table)") from None
            raise InputError(self.where, f"trace DB not reachable ({_reason(exc)})") from None
        except db_error as exc:
            raise InputError(self.where, f"not a usable trace DB ({exc})") from None
        if not row:
            raise InputError(self.where, "not a trace DB (no meta table)")
        version = int(row[0][0])
        if version > SCHEMA_VERSION:
            raise InputError(self.where, newer_message(version, None))
        if version < SCHEMA_VERSION:
            raise InputError(self.where, older_message(version, self.target))

    @contextlib.contextmanager
    def reading(self) -> Iterator[TraceReader]:
        """One read transaction (a consistent snapshot on SQLite); nested blocks join the outer one."""
        if self._depth:
            self._depth += 1
            try:
                yield self
            finally:
                self._depth -= 1
            return
        if self.dialect == "sqlite":
            self._conn.execute("BEGIN")
        self._depth = 1
        try:
            yield self
        finally:
            self._depth = 0
            # a read changed nothing: ending it either way releases the snapshot
            if self.dialect == "sqlite":
                self._conn.execute("ROLLBACK")
            else:
                self._conn.rollback()

    def _execute(self, sql: str, params: Sequence[Any]) -> Any:
        params = tuple(params)
        if self.record is not None:
            self.record.append((sql, params))
        cur = self._conn.cursor()
        if params:
            cur.execute(sql, params)
        else:  # psycopg then sends the text as it is (no placeholders to parse), as the bench's bare query does
            cur.execute(sql)
        return cur

    def rows(self, sql: str, params: Sequence[Any] = ()) -> list[tuple]:
        """Every row of ``sql`` (``ph`` placeholders) as a tuple."""
        cur = self._execute(sql, params)
        try:
            return [tuple(r) for r in cur.fetchall()]
        finally:
            cur.close()

    def dicts(self, sql: str, params: Sequence[Any] = ()) -> list[dict[str, Any]]:
        """Every row of ``sql`` as a dict by column name."""
        cur = self._execute(sql, params)
        try:
            names = [d[0] for d in cur.description]
            return [dict(zip(names, r, strict=True)) for r in cur.fetchall()]
        finally:
            cur.close()

    def close(self) -> None:
        self._conn.close()

    def __enter__(self) -> TraceReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@contextlib.contextmanager
def reading(db: str | Path | TraceReader) -> Iterator[TraceReader]:
    """A read transaction on ``db``: an open :class:`TraceReader` (kept open), or a path or URL (opened here and
    closed afterwards)."""
    if isinstance(db, TraceReader):
        with db.reading():
            yield db
        return
    with TraceReader(db) as reader, reader.reading():
        yield reader
