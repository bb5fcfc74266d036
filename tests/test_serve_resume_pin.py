"""A restart of ``cell serve`` that finds an order of an approved recipe version running resumes it with the model
that version's approval pinned (not the cell config's), and refuses to resume it, naming the pin, when the pinned
file is another (before any device or the trace is opened)."""

from __future__ import annotations

import pytest
from test_recipe_offer import _release_with_model, _sim_cfg, _studio_model

from cell.errors import InputError
from cell.model_store import model_version
from cell.orders import OrderBook, OrderRequest
from cell.recipe_release import versions
from cell.service import open_service
from cell.trace import TraceDB, resolve
from vision.orientation import OrientationModel


def _running_order(db, recipe, version: int, traced_model: str) -> None:
    """What a service killed mid-lot leaves: its order running, its lot open in the trace (with the model the
    lot ran with)."""
    book = OrderBook(db, "sim")
    try:
        order = book.add(OrderRequest("L7", recipe.name, 2, "test", recipe_version=version))
        book.move(order.order_id, "running")
    finally:
        book.close()
    with TraceDB(db, cell_id="sim") as tdb:
        tdb.start_lot(
            "L7",
            recipe_name=recipe.name,
            recipe_digest=recipe.digest,
            model_version=traced_model,
            target_parts=2,
        )


def test_a_restart_resumes_an_approved_versions_order_with_its_pinned_model(tmp_path):
    model = _studio_model(tmp_path)
    db = tmp_path / "cell.db"
    version = _release_with_model(db, "ka-21", model)
    with TraceDB(db, cell_id="sim", readonly=True) as tdb:
        release = next(v for v in versions(tdb, "ka-21") if v.version == version)
    pinned = model_version(OrientationModel.load(model), model)  # as the first service traced it
    assert pinned.startswith("studio-ka-21:")
    _running_order(db, release.recipe(), version, pinned)
    cfg, path = _sim_cfg()
    where = resolve(db, cell_id=cfg.name, trace_cfg=cfg.trace)
    session, service = open_service(cfg, path, where, recipe_name="ka-real", time_scale=0.0)
    try:
        assert service.current.lot_id == "L7" and service.current.recipe_version == version
        assert session.recipe.name == "ka-21"
        assert session.controller.model_version == pinned, session.controller.model_version  # the pinned file
    finally:
        service.book.close()
        session.close()
    model.write_bytes(model.read_bytes() + b"\0")  # another file where the pin points
    with pytest.raises(InputError, match=r"the model its approval pinned, .* has sha256"):
        open_service(cfg, path, where, recipe_name="ka-real", time_scale=0.0)
