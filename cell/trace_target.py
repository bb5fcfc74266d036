"""Where a trace lives (a SQLite file or a PostgreSQL URL) and which schema version this program reads.

These are the facts every opener of a trace shares: SQLAlchemy's engine (:mod:`cell.trace.engine`) and the reports'
reader through the bare DB-API driver (:mod:`cell.report.reader`). The module imports neither SQLAlchemy nor the
trace wing (whose package loads SQLAlchemy), so a report starts in a fraction of the time.

``--db`` and the cell config's ``trace.url`` take either a path (SQLite, the cell's embedded default) or a
``postgresql://user@host/db`` URL (psycopg 3 is the driver; ``postgresql+psycopg://`` and ``postgres://`` work too).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from urllib.parse import urlsplit, urlunsplit

from cell.errors import InputError

#: The schema version this program reads and writes (kept in the ``meta`` table); the model is
#: :mod:`cell.trace.schema`, the history ``cell/trace/migrations``.
SCHEMA_VERSION = 8
#: Alembic revision of each schema version (the migrations' revision ids).
REVISIONS = {1: "0001", 2: "0002", 3: "0003", 4: "0004", 5: "0005", 6: "0006", 7: "0007", 8: "0008"}
#: What a server URL may start with; SQLAlchemy is given ``postgresql+psycopg://``, libpq ``postgresql://``.
SERVER_SCHEMES = ("postgresql", "postgresql+psycopg", "postgres")
#: A PostgreSQL server that does not answer gives up after this long (the cell then spools locally).
CONNECT_TIMEOUT_S = 2
#: How the cell's connections name themselves to a server (``pg_stat_activity``).
APPLICATION_NAME = "washer-cell"


@dataclass(frozen=True)
class TraceTarget:
    """A parsed ``--db`` value: ``url`` for SQLAlchemy, ``path`` for a SQLite file (None for a server)."""

    url: str
    path: Path | None

    @property
    def is_server(self) -> bool:
        return self.path is None

    @property
    def libpq_url(self) -> str:
        """The server's URL as libpq (psycopg) takes it."""
        return "postgresql://" + self.url.split("://", 1)[1]

    def __str__(self) -> str:  # for messages: never the password
        if self.path is not None:
            return str(self.path)
        parts = urlsplit(self.url)
        if parts.password is None:
            return self.url
        host = parts.netloc.rpartition("@")[2]
        return urlunsplit(parts._replace(netloc=f"{parts.username or ''}:***@{host}"))


def parse_target(db: str | Path) -> TraceTarget:
    text = str(db)
    scheme, sep, rest = text.partition("://")
    if sep and scheme in SERVER_SCHEMES:
        return TraceTarget(f"postgresql+psycopg://{rest}", None)
    if sep:
        raise InputError(scheme + "://...", "trace DB must be a file path or a postgresql:// URL")
    path = Path(db)
    return TraceTarget(f"sqlite:///{path}", path)


def newer_message(version: int | None, revision: str | None) -> str:
    return (
        f"trace DB schema version {version if version is not None else revision}, this cell reads "
        f"{SCHEMA_VERSION}: a newer program made it; upgrade the cell software"
    )


def older_message(version: int, target: TraceTarget) -> str:
    return (
        f"trace DB schema version {version}, this cell reads {SCHEMA_VERSION}: "
        f"run `cell db upgrade --db {target}` first"
    )
