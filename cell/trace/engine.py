"""How a trace is opened through SQLAlchemy: the engine for a SQLite file or a PostgreSQL URL, the schema check.

Where a trace lives (``--db``, the cell config's ``trace.url``) is parsed by :mod:`cell.trace_target`. The schema
version is Alembic's revision; a DB from an older program is upgraded by :func:`upgrade` (``cell db upgrade``),
a DB from a newer one is refused.
"""

from __future__ import annotations

from pathlib import Path

import sqlalchemy as sa
import structlog

from cell.errors import InputError
from cell.trace.schema import HEAD, REVISIONS, SCHEMA_VERSION
from cell.trace_target import (  # noqa: F401 - where a trace lives is part of this module's interface
    APPLICATION_NAME,
    CONNECT_TIMEOUT_S,
    TraceTarget,
    newer_message,
    older_message,
    parse_target,
)

log = structlog.get_logger("cell.trace")

MIGRATIONS_DIR = Path(__file__).parent / "migrations"
#: Alembic's own version table, created as Alembic creates it (a new DB is stamped without loading the scripts).
_alembic = sa.MetaData()
alembic_version = sa.Table(
    "alembic_version",
    _alembic,
    sa.Column("version_num", sa.String(32), nullable=False),
    sa.PrimaryKeyConstraint("version_num", name="alembic_version_pkc"),
)


def make_engine(
    target: TraceTarget, *, readonly: bool = False, synchronous: str = "FULL", one_connection: bool = True
) -> sa.Engine:
    """The engine of ``target``. A SQLite file gets one kept connection (``one_connection``, the owner's thread
    only) or a pool of them (each used by one thread at a time)."""
    if target.is_server:
        return sa.create_engine(
            target.url,
            pool_pre_ping=True,
            connect_args={"connect_timeout": CONNECT_TIMEOUT_S, "application_name": APPLICATION_NAME},
        )
    if synchronous not in ("FULL", "NORMAL"):
        raise ValueError(f"synchronous = {synchronous!r}: must be FULL or NORMAL")
    url = f"sqlite:///file:{target.path}?mode=ro&uri=true" if readonly else target.url
    # the cell's own file: one connection, kept; pysqlite's implicit transactions are off, BEGIN is ours
    pool = {"poolclass": sa.pool.StaticPool} if one_connection else {}
    engine = sa.create_engine(url, **pool, connect_args={"check_same_thread": False})

    @sa.event.listens_for(engine, "connect")
    def _pragmas(dbapi_conn, _record) -> None:
        dbapi_conn.isolation_level = None
        cur = dbapi_conn.cursor()
        cur.execute("PRAGMA foreign_keys=ON")
        cur.execute("PRAGMA busy_timeout=30000")  # the forwarder of a spool deletes sent changes alongside
        if not readonly:
            cur.execute("PRAGMA journal_mode=WAL")
            # FULL: every commit survives a power cut. NORMAL (WAL): never corrupt, but a power cut may undo the
            # last commits; the cell's step-grouped transactions make that the last part step.
            cur.execute(f"PRAGMA synchronous={synchronous}")
        cur.close()

    @sa.event.listens_for(engine, "begin")
    def _begin(conn) -> None:
        # a writer takes the write lock up front, so a transaction never fails half-way on a busy file
        # on the driver's connection: a BEGIN needs none of SQLAlchemy's statement handling (a third of a
        # small transaction's cost through exec_driver_sql)
        dbapi_conn = conn.connection.dbapi_connection
        if dbapi_conn.in_transaction:  # begun on the driver by the trace's store: the statement joins it
            return
        dbapi_conn.execute("BEGIN IMMEDIATE" if conn.info.get("immediate") else "BEGIN")

    return engine


def db_version(conn: sa.Connection) -> tuple[int | None, str | None, set[str]]:
    """(meta schema version, Alembic revision, table names) of an open DB."""
    tables = set(sa.inspect(conn).get_table_names())
    version = revision = None
    if "meta" in tables:
        row = conn.execute(sa.text("SELECT value FROM meta WHERE key='schema_version'")).first()
        version = int(row[0]) if row else None
    if "alembic_version" in tables:
        row = conn.execute(sa.select(alembic_version.c.version_num)).first()
        revision = row[0] if row else None
    return version, revision, tables


def schema_state(conn: sa.Connection) -> tuple[str, int | None]:
    """``("empty"|"current"|"older"|"newer"|"foreign", version)`` of an open DB."""
    version, revision, tables = db_version(conn)
    if not tables:
        return "empty", None
    if "meta" not in tables:
        return "foreign", None
    if revision is not None and revision not in REVISIONS.values():
        return "newer", version
    if version is None:
        return "foreign", None
    if version > SCHEMA_VERSION:
        return "newer", version
    return ("current" if version == SCHEMA_VERSION else "older"), version


def create_current(conn: sa.Connection, t_created: float) -> None:
    """A new, empty DB at the head revision (the model's tables, stamped, without running the history)."""
    from cell.trace.schema import meta, metadata

    metadata.create_all(conn)
    _alembic.create_all(conn)
    conn.execute(alembic_version.insert().values(version_num=HEAD))
    conn.execute(
        meta.insert(),
        [
            {"key": "schema_version", "value": str(SCHEMA_VERSION)},
            {"key": "created", "value": repr(t_created)},
        ],
    )


def upgrade(conn: sa.Connection, *, cell_id: str, target: str = "head") -> tuple[int | None, int]:
    """Migrate the DB on ``conn`` in place to ``target``; rows that have no cell id get ``cell_id``. A DB from
    before the migrations (schema 1 or 2 without Alembic's table) is stamped with its revision first. Returns
    (version before, version after). The caller commits."""
    from alembic import command
    from alembic.config import Config

    state, version = schema_state(conn)
    if state == "newer":
        raise InputError("trace DB", newer_message(version, None))
    if state == "foreign":
        raise InputError("trace DB", "not a trace DB (no meta table)")
    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS_DIR))
    cfg.attributes["connection"] = conn
    cfg.attributes["cell_id"] = cell_id
    _, revision, _ = db_version(conn)
    if state != "empty" and revision is None:
        command.stamp(cfg, REVISIONS[version])
    command.upgrade(cfg, target)
    after, _, _ = db_version(conn)
    log.info("trace.migrated", from_version=version, to_version=after, cell=cell_id)
    return version, after or 0
