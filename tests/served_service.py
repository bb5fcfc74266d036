"""A running in-process `cell serve` (``cell.service``) on the simulated cell, in a background thread, with its
servers, for the tests that order lots the way the HMI, the MES or the PLC does."""

from __future__ import annotations

import asyncio
import contextlib
import threading
from collections.abc import Iterator
from pathlib import Path

from served_cell import ServedCell

from cell.config import load_config
from cell.servers import Listen
from cell.service import open_service, serve
from cell.trace import resolve


@contextlib.contextmanager
def served_service(
    tmp_path: Path,
    listen: Listen,
    *,
    time_scale: float = 0.0,
    sections: dict | None = None,
    recipe: str = "ka-real",
) -> Iterator[tuple[ServedCell, object]]:
    """The served cell (as :func:`served_cell.served_cell` gives it) and its :class:`cell.service.CellService`."""
    cfg, path = load_config("sim")
    for name, changes in (sections or {}).items():
        cfg = cfg.model_copy(update={name: getattr(cfg, name).model_copy(update=changes)})
    where = resolve(tmp_path / "cell.db", cell_id=cfg.name, trace_cfg=cfg.trace)
    session, service = open_service(cfg, path, where, recipe_name=recipe, time_scale=time_scale)
    loop = asyncio.new_event_loop()
    started, ready = threading.Event(), {}

    async def main():
        try:
            task = asyncio.create_task(serve(session, service, None, listen))
            while not hasattr(service, "urls"):
                await asyncio.sleep(0.01)
            ready["urls"] = service.urls
            started.set()
            await task
        except BaseException as exc:
            ready["error"] = exc
            started.set()
            raise

    thread = threading.Thread(target=lambda: loop.run_until_complete(main()), daemon=True)
    thread.start()
    assert started.wait(60), "the service did not start"
    if "error" in ready:
        raise ready["error"]
    cell = ServedCell(session, ready["urls"], loop)
    try:
        yield cell, service
    finally:
        loop.call_soon_threadsafe(session.controller.shutdown)
        thread.join(30)
        loop.close()
        service.book.close()
