"""Trace statements built and compiled once, run with bound parameters on the driver's own cursor.

The trace's hot path (a part's intents, record, steps and settlements: about twenty statements) would spend
most of its time in SQLAlchemy building, compiling and wrapping each statement anew. Here a statement is a
SQLAlchemy Core construct written once with :func:`sqlalchemy.bindparam` placeholders, compiled once per
dialect (SQLite's ``?``, psycopg's ``%(name)s`` with the casts it needs), and executed on the DB-API
connection under the SQLAlchemy one, so it runs inside the same transaction. sqlite3 and psycopg keep each
one prepared on their side too (sqlite3's statement cache, psycopg's prepared statements).

A driver error is raised as SQLAlchemy would raise it (:class:`sqlalchemy.exc.IntegrityError` and so on), so
callers see the same exceptions as from ``Connection.execute``; the engine's ``before_cursor_execute``
listeners (logging, a test's injected storage fault) still see every statement (they cannot rewrite it).
"""

from __future__ import annotations

import operator
from collections.abc import Callable, Mapping
from typing import Any

import sqlalchemy as sa


class Prepared:
    """One statement compiled for one dialect: its SQL text and how to order its parameters."""

    __slots__ = ("sql", "_names", "_order", "_defaults", "_dbapi_error")

    def __init__(self, stmt: sa.Executable, dialect: sa.Dialect) -> None:
        compiled = stmt.compile(dialect=dialect)
        self.sql = str(compiled)
        # positional paramstyles (SQLite's qmark) list each use of a name; pyformat takes a mapping
        self._names: tuple[str, ...] | None = (
            tuple(compiled.positiontup) if compiled.positiontup is not None else None
        )
        # the positional values picked from a mapping in C (a statement of a part takes ten of them)
        self._order = _tuple_getter(self._names) if self._names is not None else None
        # values SQLAlchemy bound itself (a LIMIT's number): the caller gives the rest
        self._defaults = {k: v for k, v in compiled.params.items() if v is not None}
        self._dbapi_error = dialect.loaded_dbapi.Error

    def params(self, values: Mapping[str, Any]) -> tuple | dict:
        if self._defaults:
            values = {**self._defaults, **values}
        if self._order is None:
            return dict(values)
        return self._order(values)

    def run(self, conn: sa.Connection, values: Mapping[str, Any], dbapi_conn: Any = None):
        """Execute on the DB-API connection of ``conn`` (in its transaction; ``dbapi_conn`` when the caller
        holds it already) and return the cursor (rows, ``rowcount``)."""
        # a part's statements run this some twenty times: the positional values straight from the getter
        params = (
            self._order(values) if self._order is not None and not self._defaults else self.params(values)
        )
        if dbapi_conn is None:
            dbapi_conn = conn.connection.dbapi_connection
        cur = dbapi_conn.cursor()
        try:
            listeners = conn.engine.dispatch.before_cursor_execute
            if listeners:
                for fn in listeners:
                    fn(conn, cur, self.sql, params, None, False)
            cur.execute(self.sql, params)
        except self._dbapi_error as exc:
            cur.close()
            raise sa.exc.DBAPIError.instance(self.sql, params, exc, self._dbapi_error) from exc
        return cur


def _tuple_getter(names: tuple[str, ...]) -> Callable[[Mapping[str, Any]], tuple]:
    """``values -> tuple(values[n] for n in names)``, an ``itemgetter`` where it returns a tuple (two names or
    more)."""
    if len(names) > 1:
        return operator.itemgetter(*names)
    if names:
        name = names[0]
        return lambda values: (values[name],)
    return lambda values: ()


class StatementCache:
    """The compiled statements of one connection's dialect, keyed by whatever names a statement: the statement
    object itself for a module-level constant, or a tuple (operation, table, columns) for one built on demand."""

    def __init__(self, dialect: sa.Dialect) -> None:
        self.dialect = dialect
        self._compiled: dict[Any, Prepared] = {}

    def get(self, key: Any, build=None) -> Prepared:
        """The compiled statement of ``key``; ``build()`` makes the statement the first time (else ``key`` is
        the statement)."""
        p = self._compiled.get(key)
        if p is None:
            p = self._compiled[key] = Prepared(build() if build is not None else key, self.dialect)
        return p


def typed(column: sa.Column, name: str | None = None) -> sa.BindParameter:
    """A placeholder for ``column``'s value, typed like the column (PostgreSQL then knows the type of a value in
    a SELECT list: an untyped one would be text)."""
    return sa.bindparam(name or column.name, type_=column.type)
