"""One cell's connection to the trace DB: the schema check (and the migration of an older file), transactions,
the statements compiled once, and the row primitives every job of :class:`cell.trace.db.TraceDB` writes through
(each scoped to this cell; each change also goes to the outbox of a spool)."""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, Self

import sqlalchemy as sa
import structlog

from cell.errors import InputError
from cell.trace import schema as ts
from cell.trace.engine import (
    create_current,
    make_engine,
    newer_message,
    older_message,
    parse_target,
    schema_state,
    upgrade,
)
from cell.trace.outbox import Outbox
from cell.trace.prepared import StatementCache, typed
from cell.trace.records import DEFAULT_CELL_ID, Mark, TraceError

log = structlog.get_logger("cell.trace")


class TraceStore:
    """The trace of cell ``cell_id`` at ``path`` (a SQLite file, created with the current schema if absent, or a
    ``postgresql://`` URL of a database made by ``cell db upgrade``). Without ``cell_id``: the one cell the DB
    holds (``cell`` for an empty one); a DB of several cells must be given one.

    ``readonly=True`` opens an existing DB for reports without taking write locks. An older SQLite file is
    migrated in place when opened for writing (it is the cell's own); a shared server is migrated only by
    ``cell db upgrade``.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        readonly: bool = False,
        clock: Callable[[], float] = time.time,
        synchronous: str = "FULL",
        cell_id: str | None = None,
        spool: bool = False,
    ) -> None:
        self.target = parse_target(path)
        self.path = self.target.path if self.target.path is not None else str(self.target)
        self.cell_id = cell_id or DEFAULT_CELL_ID
        self._clock = clock
        self._depth = 0
        self.readonly = readonly
        self._spool = spool
        self.outbox = Outbox(self._execute, self._scalar, on=spool)  # a spool's changes, for its forwarder
        if readonly and not self.target.is_server and not self.target.path.is_file():
            raise InputError(str(self.path), "no such trace DB")
        self._engine = make_engine(self.target, readonly=readonly, synchronous=synchronous)
        self._stmts = StatementCache(self._engine.dialect)
        # (recipe name, digest, model version) of each lot a part was recorded for: a lot's recipe never changes,
        # so a part's record reads its lot once per lot, not once per part (forgotten on a rollback)
        self._lot_defaults: dict[str, tuple[str, str, str | None]] = {}
        self._synchronous = synchronous
        self._scopes = {True: _Scope(self, True), False: _Scope(self, False)}  # kept: a part opens thirty
        self._raw = None  # SQLite's driver connection (set once connected): transactions go straight to it
        # the intent mark of what this connection holds (:func:`cell.trace.mark.known_mark`), kept by its own
        # writes; valid while SQLite's data_version is ``_known_version`` (no other connection committed since)
        self._known: Mark | None = None
        self._known_version: int | None = None
        self._tx: sa.RootTransaction | None = None
        self._seq_at_begin = 0
        try:
            self._conn = self._engine.connect()
            if self.target.path is not None:
                self._raw = self._conn.connection.dbapi_connection
                self._raw_error = self._engine.dialect.loaded_dbapi.Error
            self._check_schema()
        except sa.exc.OperationalError as exc:
            self._engine.dispose()
            reason = str(exc.orig).strip().splitlines()[0] if exc.orig else str(exc)
            raise InputError(str(self.path), f"trace DB not reachable ({reason})") from None
        except sa.exc.DatabaseError as exc:
            self._engine.dispose()
            raise InputError(str(self.path), f"not a usable trace DB ({exc.orig})") from None
        except BaseException:
            self._engine.dispose()
            raise
        if cell_id is None:
            self.cell_id = self._only_cell()
        self.outbox.resume()
        self._log = log.bind(db=str(self.path), cell=self.cell_id)

    def _only_cell(self) -> str:
        """The cell of a DB opened without a cell id: the one cell whose trace it holds (a cell's own file)."""
        # the recipe versions too: a DB of `cell recipe qualify --db` holds no lot yet
        tables = (ts.lots, ts.pallets, ts.cell_state, ts.recipe_versions)
        q = sa.union(*(sa.select(t.c.cell_id).distinct() for t in tables))
        with self._read():
            cells = sorted(r[0] for r in self._conn.execute(q))
        if len(cells) > 1:
            self.close()
            raise InputError(str(self.path), f"holds the traces of cells {', '.join(cells)}: name the cell")
        return cells[0] if cells else DEFAULT_CELL_ID

    def _check_schema(self) -> None:
        with self._read():
            state, version = schema_state(self._conn)
        if state == "current":
            return
        if state == "empty" and not self.readonly:
            with self.transaction():
                create_current(self._conn, self._clock())
        elif state in ("empty", "foreign"):
            raise InputError(str(self.path), "not a trace DB (no meta table)")
        elif state == "newer":
            raise InputError(str(self.path), newer_message(version, None))
        elif self.readonly or self.target.is_server:
            raise InputError(str(self.path), older_message(version, self.target))
        else:
            with self.transaction():
                upgrade(self._conn, cell_id=self.cell_id)
        if self._spool and not self.readonly:
            with self.transaction():
                ts.spool_metadata.create_all(self._conn)

    def set_synchronous(self, level: str) -> None:
        """The durability of this connection's next commits (SQLite's ``PRAGMA synchronous``; ``FULL`` syncs the
        WAL at each commit). A server keeps its own; inside a transaction SQLite ignores it, so it is refused."""
        if level == self._synchronous or self._raw is None or self.readonly:  # no driver connection: a server
            return
        if self._depth:
            raise TraceError("synchronous can change only between transactions")
        if level not in ("FULL", "NORMAL"):
            raise ValueError(f"synchronous = {level!r}: must be FULL or NORMAL")
        self._raw.execute(f"PRAGMA synchronous={level}")  # SQLite only (above): its driver connection
        self._synchronous = level

    def data_version(self) -> int | None:
        """SQLite's ``data_version`` of this connection: it changes with another connection's commit, never with
        its own. None on a server."""
        if self._raw is None:
            return None
        return self._raw.execute("PRAGMA data_version").fetchone()[0]

    def known_mark(self, data_version: int | None) -> Mark | None:
        """The intent mark of what this connection holds, as its own writes since the last read of it left it
        (:meth:`know_mark`); None when it is not known (never read, forgotten by a write of another kind or a
        rollback, or another connection committed: ``data_version`` differs)."""
        if data_version is None or data_version != self._known_version:
            return None
        return self._known

    def know_mark(self, mark: Mark | None, data_version: int | None = None) -> None:
        """What the mark is now (None: not known), read with ``data_version``, or kept by a write here (the
        version stays)."""
        self._known = mark
        if data_version is not None:
            self._known_version = data_version

    def transaction(self) -> contextlib.AbstractContextManager[sa.Connection]:
        """Group writes into one commit; nested blocks join the outer one."""
        return self._scopes[True]

    def _read(self) -> contextlib.AbstractContextManager[sa.Connection]:
        return self._scopes[False]

    def close(self) -> None:
        self._conn.close()
        self._engine.dispose()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def schema_version(self) -> int:
        with self._read():
            return int(self._scalar(sa.select(ts.meta.c.value).where(ts.meta.c.key == "schema_version")))

    @property
    def dialect(self) -> str:
        return self._engine.dialect.name

    def reading(self) -> contextlib.AbstractContextManager[sa.Connection]:
        """One read transaction over the whole DB (every cell's rows), for reports and exports."""
        return self._read()

    def writing(self) -> contextlib.AbstractContextManager[sa.Connection]:
        """One write transaction on the connection, for tables another module keeps in this DB (the recipe
        releases of :mod:`cell.recipe_release`); not spooled."""
        return self.transaction()

    def _where(self, table: sa.Table, key: Mapping[str, Any]) -> sa.ColumnElement[bool]:
        return sa.and_(table.c.cell_id == self.cell_id, *(table.c[k] == v for k, v in key.items()))

    def _select(self, table: sa.Table, *conds: Any, order_by: Sequence[Any] = ()) -> list[sa.RowMapping]:
        stmt = sa.select(table).where(table.c.cell_id == self.cell_id, *conds).order_by(*order_by)
        with self._read():
            return list(self._conn.execute(stmt).mappings())

    def _first(self, table: sa.Table, *conds: Any, order_by: Sequence[Any] = ()) -> sa.RowMapping | None:
        stmt = sa.select(table).where(table.c.cell_id == self.cell_id, *conds).order_by(*order_by).limit(1)
        with self._read():
            return self._conn.execute(stmt).mappings().first()

    def _scalar(self, stmt: sa.Executable) -> Any:
        with self._read():
            return self._conn.execute(stmt).scalar()

    def _next_id(self, table: sa.Table, column: str = "id", *conds: Any) -> int:
        col = table.c[column]
        stmt = sa.select(sa.func.coalesce(sa.func.max(col), 0) + 1).where(
            table.c.cell_id == self.cell_id, *conds
        )
        return int(self._scalar(stmt))

    def _cursor(self, key: Any, build: Callable[[], sa.Executable] | None, values: Mapping[str, Any]):
        if not self._depth:
            raise TraceError(
                "a trace statement outside a transaction"
            )  # a program error: every call opens one
        return self._stmts.get(key, build).run(self._conn, values, self._raw)

    def _execute(self, key: Any, build: Callable[[], sa.Executable] | None, /, **values: Any) -> int:
        """Run a compiled statement; its row count."""
        return self._count(key, build, values)

    def _count(self, key: Any, build: Callable[[], sa.Executable] | None, values: Mapping[str, Any]) -> int:
        """:meth:`_execute` of values the caller has in a mapping already (no second copy of them)."""
        cur = self._cursor(key, build, values)
        n = cur.rowcount
        cur.close()
        return n

    def prepared_rows(
        self, key: Any, build: Callable[[], sa.Executable] | None = None, /, **values: Any
    ) -> list:
        """The rows (tuples) of a read compiled once for this DB (``build()`` makes it the first time; without
        it ``key`` is the statement), inside a read transaction."""
        with self._read():
            cur = self._cursor(key, build, values)
            rows = cur.fetchall()
            cur.close()
        return rows

    def _insert(self, table: sa.Table, **row: Any) -> None:
        row["cell_id"] = self.cell_id
        cols = tuple(row)
        if table in _MARKED:
            self._known = None
        self._count(("insert", table.name, cols), lambda: _insert_stmt(table, cols), row)
        self.outbox.record("insert", table, row=row)

    def _insert_new(self, table: sa.Table, **row: Any) -> bool:
        """Insert ``row`` unless its key (or another unique constraint) is taken: False then, and nothing
        written. The database says so in the one statement: no SELECT before."""
        row["cell_id"] = self.cell_id
        cols = tuple(row)
        key = ("insert_new", table.name, cols)
        if table in _MARKED:
            self._known = None
        if not self._count(key, lambda: _insert_stmt(table, cols, self.dialect), row):
            return False
        self.outbox.record("insert", table, row=row)
        return True

    def _insert_id(self, table: sa.Table, id_col: str = "id", **row: Any) -> int:
        """Insert ``row`` with the next id of this cell in ``id_col``, given out by the database within the
        statement (``max + 1`` of the cell's ids: a cell's spool and the server agree on them). Returns it."""
        row["cell_id"] = self.cell_id
        cols = tuple(row)
        if table in _MARKED:
            self._known = None
        cur = self._cursor(
            ("insert_id", table.name, id_col, cols), lambda: _insert_id_stmt(table, id_col, cols), row
        )
        new_id = int(cur.fetchone()[0])
        cur.close()
        row[id_col] = new_id
        self.outbox.record("insert", table, row=row)
        return new_id

    def _insert_next(self, table: sa.Table, id_col: str = "id", **row: Any) -> None:
        """:meth:`_insert_id` where the caller needs no id: RETURNING only where a spool's outbox records the
        row with it (SQLite returns rows through a table of its own)."""
        if self.outbox.on:
            self._insert_id(table, id_col, **row)
            return
        row["cell_id"] = self.cell_id
        cols = tuple(row)
        key = ("insert_next", table.name, id_col, cols)
        self._count(key, lambda: _insert_id_stmt(table, id_col, cols, returning=False), row)

    def _update(self, table: sa.Table, key: Mapping[str, Any], **values: Any) -> int:
        names, cols = tuple(key), tuple(values)
        params = {"k_cell_id": self.cell_id}
        for k, v in key.items():
            params["k_" + k] = v
        for c, v in values.items():
            params["v_" + c] = v
        if table in _MARKED:
            self._known = None
        n = self._count(("update", table.name, names, cols), lambda: _update_stmt(table, names, cols), params)
        if n:
            self.outbox.record("update", table, key={"cell_id": self.cell_id, **key}, values=values)
        return n

    def _delete(self, table: sa.Table, key: Mapping[str, Any]) -> None:
        if table in _MARKED:
            self._known = None
        if self._conn.execute(table.delete().where(self._where(table, key))).rowcount:
            self.outbox.record("delete", table, key={"cell_id": self.cell_id, **key})

    def _state(self, key: str) -> str | None:
        with self._read():
            cur = self._cursor(_STATE, None, {"cell_id": self.cell_id, "key": key})
            row = cur.fetchone()
            cur.close()
        return row[0] if row else None

    def _set_state(self, key: str, value: str | None) -> None:
        if not self._update(ts.cell_state, {"key": key}, value=value):
            self._insert(ts.cell_state, key=key, value=value)


def _insert_stmt(table: sa.Table, cols: Sequence[str], skip_taken_on: str | None = None) -> sa.Insert:
    """``INSERT`` of ``cols``; with a dialect name, one that skips a row whose key is taken (ON CONFLICT DO
    NOTHING, the same words in SQLite and PostgreSQL)."""
    values = {c: typed(table.c[c]) for c in cols}
    if skip_taken_on is None:
        return table.insert().values(values)
    if skip_taken_on == "postgresql":
        from sqlalchemy.dialects.postgresql import insert
    else:
        from sqlalchemy.dialects.sqlite import insert
    return insert(table).values(values).on_conflict_do_nothing()


def _next_of_cell(table: sa.Table, id_col: str) -> sa.ScalarSelect:
    col = table.c[id_col]
    return (
        sa.select(sa.func.coalesce(sa.func.max(col), 0) + 1)
        .where(table.c.cell_id == typed(table.c.cell_id))
        .scalar_subquery()
    )


def _insert_id_stmt(
    table: sa.Table, id_col: str, cols: Sequence[str], *, returning: bool = True
) -> sa.Insert:
    values = {c: typed(table.c[c]) for c in cols}
    values[id_col] = _next_of_cell(table, id_col)
    stmt = table.insert().values(values)
    # inline: else SQLAlchemy adds RETURNING of a key given by an expression by itself, and SQLite then returns
    # the row through a table of its own
    return stmt.returning(table.c[id_col]) if returning else stmt.inline()


def _update_stmt(table: sa.Table, key: Sequence[str], cols: Sequence[str]) -> sa.Update:
    where = [table.c.cell_id == sa.bindparam("k_cell_id", type_=table.c.cell_id.type)]
    where += [table.c[k] == sa.bindparam("k_" + k, type_=table.c[k].type) for k in key]
    return (
        table.update().where(*where).values({c: sa.bindparam("v_" + c, type_=table.c[c].type) for c in cols})
    )


class _Scope:
    """A ``with`` block of a store's transaction (its connection is what it gives): the outermost begins and
    commits (or rolls back), the nested ones join it. A class, not a generator, and one of each kind per store,
    kept (the state is the store's depth): a part's writes open some thirty of them."""

    __slots__ = ("_store", "_write")

    def __init__(self, store: TraceStore, write: bool) -> None:
        self._store = store
        self._write = write

    def __enter__(self) -> sa.Connection:
        store = self._store
        if store._depth:
            store._depth += 1
        else:
            self._open()
        return store._conn

    def __exit__(self, exc_type, exc, tb) -> bool:
        store = self._store
        if store._depth > 1:
            store._depth -= 1
        elif exc_type is None:
            self._commit()
        else:
            self._rollback()
        return False

    def _open(self) -> None:
        """Begin the outermost transaction. On SQLite on the driver's connection (SQLAlchemy's begin and commit
        cost more than the small transactions of a part themselves); a Core statement run inside it joins it
        (the engine's ``begin`` listener sees the driver already in a transaction and sends no BEGIN)."""
        store = self._store
        immediate = self._write and not store.readonly
        store._seq_at_begin = store.outbox.seq
        if store._raw is not None:
            try:
                store._raw.execute("BEGIN IMMEDIATE" if immediate else "BEGIN")
            except store._raw_error as exc:
                raise sa.exc.DBAPIError.instance("BEGIN", None, exc, store._raw_error) from exc
            store._depth = 1
            return
        store._conn.info["immediate"] = immediate
        store._tx = store._conn.begin()
        store._depth = 1

    def _commit(self) -> None:
        store = self._store
        try:
            store.outbox.committing(store._seq_at_begin)
        except BaseException:
            self._rollback()
            raise
        store._depth = 0
        if store._raw is None:
            tx, store._tx = store._tx, None
            tx.commit()
        elif store._conn.in_transaction():  # a Core statement joined the transaction: SQLAlchemy ends it
            store._conn.commit()
        else:
            try:
                store._raw.commit()
            except store._raw_error as exc:
                store._known = None
                with contextlib.suppress(store._raw_error):
                    store._raw.rollback()
                raise sa.exc.DBAPIError.instance("COMMIT", None, exc, store._raw_error) from exc

    def _rollback(self) -> None:
        store = self._store
        store._depth = 0
        store._known = None  # what the transaction's writes made of it is undone
        store.outbox.seq = store._seq_at_begin
        store._lot_defaults.clear()
        if store._raw is None:
            tx, store._tx = store._tx, None
            tx.rollback()
        elif store._conn.in_transaction():
            store._conn.rollback()
        else:
            store._raw.rollback()


#: The tables the intent mark describes: a write to one through the row primitives forgets the known mark (the
#: intents and slots a part's intents and settles write keep it themselves, :mod:`cell.trace.physical`)
_MARKED = frozenset({ts.intents, ts.pallets, ts.pallet_slots})

_STATE = sa.select(ts.cell_state.c.value).where(
    ts.cell_state.c.cell_id == typed(ts.cell_state.c.cell_id),
    ts.cell_state.c.key == typed(ts.cell_state.c.key),
)
