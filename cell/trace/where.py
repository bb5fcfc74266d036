"""Where one cell's trace lives, from its config and the command line, and how a command opens it.

``--db`` (a path or a ``postgresql://`` URL) wins over the config's ``trace.url``; without either the trace is
``out/cell.db``. On a server the cell reads and writes its local spool (``trace.spool``, default
``out/<cell>-spool.db``), made the freshest of spool and server when it is opened (:mod:`cell.trace.sync`).

Which cell a command reads is named, never guessed from what the DB holds: ``--cell``, else the ``name`` of the
config it runs with (``--config``, default :data:`DEFAULT_CONFIG`, the cell of ``cell run --sim``), so a DB that
holds other cells' rows too is read the same way (:func:`for_command`).
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import structlog

from cell.trace.db import TraceDB
from cell.trace.engine import TraceTarget, parse_target
from cell.trace.writer import TraceWriter, default_spool

DEFAULT_DB = "out/cell.db"
#: The config of a command given none: the in-process simulated cell (``cell run --sim``).
DEFAULT_CONFIG = "sim"


log = structlog.get_logger("cell.cell_trace")


@dataclass(frozen=True)
class CellTrace:
    target: TraceTarget
    cell_id: str | None
    spool: Path | None
    behind_alarm_s: float = 5.0

    @property
    def local_path(self) -> Path:
        """The file the cell itself reads: its SQLite trace, or its spool of the server's."""
        return self.spool if self.target.is_server else self.target.path

    @property
    def db(self) -> str:
        return self.target.url if self.target.is_server else str(self.target.path)

    def writer(self, **db_kwargs) -> TraceWriter:
        if not self.target.is_server:
            self.target.path.parent.mkdir(parents=True, exist_ok=True)
        return TraceWriter(
            self.db, cell_id=self.cell_id, spool=self.spool, behind_alarm_s=self.behind_alarm_s, **db_kwargs
        )

    def exists(self) -> bool:
        return self.target.is_server or self.target.path.exists()

    @contextlib.contextmanager
    def open(self) -> Iterator[TraceDB]:
        """The cell's trace for a command that runs no lot (restart checks, ``cell lot``): on a server, the
        spool after syncing it, and what the command wrote is sent before it returns (or at the next start)."""
        if not self.target.is_server:
            with TraceDB(self.target.path, cell_id=self.cell_id) as db:
                yield db
            return
        from cell.trace.sync import Forwarder

        self.spool.parent.mkdir(parents=True, exist_ok=True)
        db = TraceDB(self.spool, cell_id=self.cell_id, spool=True)
        fwd = Forwarder(self.spool, self.target.url, db.cell_id)
        try:
            fwd.sync_at_start()
            yield db
        finally:
            db.close()
            try:
                while fwd.send_once():
                    continue  # one batch of the outbox per call, until it is empty
            except Exception as exc:  # noqa: BLE001 - the server is away: the spool keeps it for the next start
                log.warning("cell_trace.forward_deferred", error=str(exc))
            fwd.stop(0)


def resolve(db: str | Path | None, *, cell_id: str | None, trace_cfg=None) -> CellTrace:
    """``db`` from the command line (None: the config's, else :data:`DEFAULT_DB`); ``trace_cfg`` the cell config's
    ``trace`` section (None: defaults)."""
    url = db if db is not None else (getattr(trace_cfg, "url", None) or DEFAULT_DB)
    target = parse_target(url)
    spool = None
    if target.is_server:
        configured = getattr(trace_cfg, "spool", None)
        spool = Path(configured) if configured else default_spool(cell_id or "cell")
    return CellTrace(target, cell_id, spool, getattr(trace_cfg, "behind_alarm_s", 5.0))


def cell_name(config: str | Path | None, cell: str | None = None):
    """(cell id, config) of a command: ``cell`` (``--cell``) if given, else the name of ``config`` (``--config``;
    None: :data:`DEFAULT_CONFIG`). The one place a command decides which cell's rows it reads and writes."""
    from cell.config import load_config

    cfg, _ = load_config(config or DEFAULT_CONFIG)
    return cell or cfg.name, cfg


def for_command(
    *, config: str | Path | None, db: str | Path | None, cell: str | None = None, spool: str | None = None
) -> CellTrace:
    """The trace of the cell a command names (:func:`cell_name`), where its config (or ``--db`` / ``--spool``)
    puts it."""
    cell_id, cfg = cell_name(config, cell)
    trace_cfg = cfg.trace if spool is None else cfg.trace.model_copy(update={"spool": spool})
    return resolve(db, cell_id=cell_id, trace_cfg=trace_cfg)
