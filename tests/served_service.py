"""A running in-process `cell serve` (``cell.service``) on the simulated cell, in a background thread, with its
servers, for the tests that order lots the way the HMI, the MES or the PLC does."""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import Iterator
from pathlib import Path

from served_cell import ServedCell, in_thread, with_sections

from cell.config import load_config
from cell.servers import Listen
from cell.service import open_service, serve
from cell.trace import resolve

REPO = Path(__file__).resolve().parents[1]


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
    cfg = with_sections(cfg, sections)
    where = resolve(tmp_path / "cell.db", cell_id=cfg.name, trace_cfg=cfg.trace)
    session, service = open_service(cfg, path, where, recipe_name=recipe, time_scale=time_scale)

    async def run_servers(urls_ready) -> None:
        task = asyncio.create_task(serve(session, service, None, listen))
        while not hasattr(service, "urls"):
            await asyncio.sleep(0.01)
        urls_ready(service.urls)
        await task

    try:
        with in_thread(session, run_servers) as cell:
            yield cell, service
    finally:
        service.book.close()


def qualified_on_real(recipe, **model):
    """``cell recipe qualify`` of ``recipe`` on the real sample images (the lab washer's, with their labels;
    ``model``: ``model=`` and ``model_name=`` of :func:`cell.qualify.qualify`), asserted to pass."""
    from real_data import REAL

    from cell.qualify import qualify

    labels = REPO / "tests" / "fixtures" / "real"
    result = qualify(
        recipe,
        feeder_dir=REAL / "feeder",
        feeder_labels=labels / "feeder_labels.csv",
        closeup_dir=REAL / "closeup",
        closeup_labels=labels / "closeup_labels.csv",
        **model,
    )
    assert result.passed, result.format_table()
    return result


def approve_recipe(db: Path, cell_id: str, name: str = "ka-real") -> int:
    """Release recipe ``name`` into the trace file ``db`` as an engineer does: qualified on the real sample
    images (:func:`qualified_on_real`), then approved (:mod:`cell.recipe_release`). Its version."""
    from cell.recipe import load_recipe
    from cell.recipe_release import approve, record_qualification
    from cell.trace import TraceDB

    recipe = load_recipe(name)
    result = qualified_on_real(recipe)
    with TraceDB(db, cell_id=cell_id) as tdb:
        version = record_qualification(tdb, recipe, result, by="test:engineer").version
        approve(tdb, name, version, by="test:engineer")
    return version


def check_changeover(db: Path, lots: dict[str, str], quantity: int, source: str) -> dict:
    """After two lots ordered by ``source`` (``lots``: lot id -> recipe, in order) of two recipes whose pallets
    differ: both complete with ``quantity`` parts done, one changeover traced from the first recipe to the
    second with the feeder's washers counted before its purge, the pallet exchange asked for and confirmed,
    the two lots on pallets of their own, the changeover time kept with the second order. The changeover's
    trace record."""
    from cell.orders import OrderBook
    from cell.trace import TraceDB

    (lot_a, recipe_a), (lot_b, recipe_b) = lots.items()
    with TraceDB(db, readonly=True) as tdb:
        ended = {x.lot_id: x for x in tdb.lots()}
        done = {lot: [p for p in tdb.parts(lot) if p.status == "done"] for lot in lots}
        actions = tdb.operator_actions()
        alarms = [a.code for a in tdb.alarms()]
    for lot in lots:
        assert ended[lot].end_state == "complete" and ended[lot].target_parts == quantity, ended[lot]
        assert len(done[lot]) == quantity
    (changeover,) = [a for a in actions if a["action"] == "changeover"]
    detail = changeover["detail"]
    assert (detail["from"], detail["to"]) == (recipe_a, recipe_b) and isinstance(
        detail["purged_counted"], int
    )
    assert "CHANGEOVER_PALLET" in alarms and "pallet_exchanged" in [a["action"] for a in actions]
    pallets = {lot: {p.pallet_id for p in done[lot] if p.pallet_id} for lot in lots}
    assert not pallets[lot_a] & pallets[lot_b], pallets
    book = OrderBook(db, "sim")
    try:
        orders = {o.lot_id: o for o in book.recent()}
    finally:
        book.close()
    assert [(orders[lot].recipe, orders[lot].state, orders[lot].source) for lot in lots] == [
        (recipe_a, "complete", source),
        (recipe_b, "complete", source),
    ]
    assert orders[lot_b].changeover_s is not None and orders[lot_b].changeover_s > 0
    return changeover
