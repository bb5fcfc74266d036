"""What a served cell offers for orders follows the recipe book while it runs: a version approved after the start
is offered on the Lot page and taken by the MES API; a lot of a version whose approval pinned a model runs with
that model (not the cell config's), and an order of it is refused, with the reason, when the pinned file is
missing or another."""

from __future__ import annotations

import json
import shutil
import urllib.request
from pathlib import Path

import pytest
from served_service import approve_recipe, qualified_on_real, served_service
from test_serve import _api

from cell.config import load_config
from cell.core.packml import Command, State
from cell.errors import InputError
from cell.orders import OrderRefused, check_request
from cell.recipe import load_recipe, validate_recipe
from cell.recipe_offer import RecipeOffer
from cell.recipe_release import ModelPin, approve, record_qualification
from cell.servers import Listen
from cell.trace import TraceDB

QUICK = {"model": {"train_synthetic_images": 6}, "orders": {"require_approved": True}}


def _sim_cfg():
    from served_cell import with_sections

    cfg, path = load_config("sim")
    return with_sections(cfg, QUICK), path


def _release_with_model(db: Path, name: str, model: Path, base: str = "ka-real") -> int:
    """Recipe ``name`` (``base`` renamed: the same vision, so ``base``'s model fits it) qualified on the real
    sample images with ``model`` (``cell recipe qualify --model``) and approved: its version, whose approval pins
    ``model``."""
    from vision.orientation import OrientationModel

    recipe = validate_recipe(load_recipe(base).canonical() | {"name": name}, f"test recipe {name}")
    pin = ModelPin.of(model)
    loaded = OrientationModel.load(
        pin.file, expect_recipe_digest=recipe.vision_digest, expect_sha256=pin.sha256
    )
    result = qualified_on_real(recipe, model=loaded, model_name=str(model))
    with TraceDB(db, cell_id="sim") as tdb:
        v = record_qualification(tdb, recipe, result, by="test:engineer", model_pin=pin)
        approved = approve(tdb, name, v.version, by="test:engineer")
    assert approved.model_pin == pin
    return v.version


def _studio_model(tmp_path: Path) -> Path:
    """A model for ka-real's vision as the Recipes area saves one (trained on rendered scenes: the file the
    cell's model store keeps), copied to where the engineer keeps it."""
    from cell.assemble import load_calibration
    from cell.model_store import CACHE_DIR, obtain_model
    from cell.plan import plan_for_cell

    cfg, path = _sim_cfg()
    calibration = load_calibration(cfg, path)
    _, version = obtain_model(cfg, path, plan_for_cell(load_recipe("ka-real"), cfg, calibration), calibration)
    out = tmp_path / "models" / "studio-ka-21.model"
    out.parent.mkdir()
    shutil.copy(CACHE_DIR / f"{version.split(':')[0]}.model", out)
    return out


def _order(offer, recipe: str):
    """An order of ``recipe`` checked against ``offer`` as the order desk checks it."""
    raw = {"lot_id": "L", "recipe": recipe, "quantity": 1}
    return check_request(
        raw,
        "t",
        recipes=offer.recipes,
        lots_taken=lambda lot: False,
        approved=offer.approved,
        unavailable=offer.unavailable,
    )


def test_the_offer_follows_the_release_tables_and_is_kept_until_they_change(tmp_path):
    cfg, path = _sim_cfg()
    db = tmp_path / "cell.db"
    TraceDB(db, cell_id="sim").close()
    offer = RecipeOffer(cfg, path, db)
    first = offer.current()
    assert "ka-real" in first.recipes and first.offered() == [] and first.approved == {}
    assert offer.current() is first and offer.computed == 1  # nothing changed: the cache
    version = approve_recipe(db, "sim")  # while the cell serves
    now = offer.current()
    assert now.offered() == [f"ka-real@{version}"] and offer.computed == 2
    assert offer.current() is now
    # a new recipe, only in the trace (made in the Recipes area), approved with a pinned model
    model = tmp_path / "m.model"
    model.write_bytes(b"a model's bytes")
    with TraceDB(db, cell_id="sim") as tdb:
        recipe = validate_recipe(load_recipe("ka-real").canonical() | {"name": "ka-21"}, "test")
        v = record_qualification(
            tdb, recipe, qualified_on_real(recipe), by="test:engineer", model_pin=ModelPin.of(model)
        )
        approve(tdb, "ka-21", v.version, by="test:engineer")
    now = offer.current()
    assert "ka-21@1" in now.offered() and "ka-21" in now.recipes
    assert _order(now, "ka-21").recipe_version == 1
    # the pinned file changed: not offered, and an order of it is refused saying why
    model.write_bytes(b"another model's bytes")
    now = offer.current()
    assert "ka-21@1" not in now.offered()
    assert "has sha256" in now.unavailable["ka-21@1"] and "not the pinned" in now.unavailable["ka-21@1"]
    with pytest.raises(
        OrderRefused, match=r"recipe_version: ka-21@1 is approved but cannot run here: the model"
    ):
        _order(now, "ka-21@1")
    model.unlink()
    assert "is missing" in offer.current().unavailable["ka-21@1"]


def test_a_pinned_model_is_loaded_by_its_digest_or_refused_naming_the_version(tmp_path):
    from cell.assemble import load_calibration
    from cell.model_store import obtain_model
    from cell.plan import plan_for_cell
    from cell.trace import open_reader

    model = _studio_model(tmp_path)
    db = tmp_path / "cell.db"
    TraceDB(db, cell_id="sim").close()
    _release_with_model(db, "ka-21", model)
    with open_reader(db, "sim") as tdb:
        from cell.recipe_release import approved_versions

        (release,) = approved_versions(tdb, "ka-21")
    cfg, path = _sim_cfg()
    calibration = load_calibration(cfg, path)
    plan = plan_for_cell(release.recipe(), cfg, calibration)
    _, version = obtain_model(cfg, path, plan, calibration, release=release)
    assert version.startswith("studio-ka-21:")  # the pinned file, not the cell's cached model
    shutil.copy(model, tmp_path / "kept.model")
    with model.open("ab") as fh:
        fh.write(b"\0")
    with pytest.raises(
        InputError, match=r"^vision.orientation.model: the model its approval pinned, .* has sha256"
    ):
        obtain_model(cfg, path, plan, calibration, release=release)
    model.unlink()
    with pytest.raises(
        InputError, match=r"^vision.orientation.model: the model its approval pinned, .* is missing"
    ):
        obtain_model(cfg, path, plan, calibration, release=release)


@pytest.mark.slow  # a served cell and one lot of one part: a few seconds
def test_a_version_approved_while_the_cell_serves_is_offered_and_its_lot_runs_with_the_pinned_model(tmp_path):
    from test_hmi_studio import Client

    model = _studio_model(tmp_path)
    with served_service(tmp_path, Listen(hmi="127.0.0.1:0"), sections=QUICK) as (cell, service):
        base, c = cell.urls["hmi"], cell.controller
        op = Client(base)
        op.login("operator")
        _, _, page = op.request("GET", "/lot")
        assert 'id="order-none"' in page  # nothing approved yet
        assert _api(base + "api/orders")[1]["offered"] == []
        version = approve_recipe(tmp_path / "cell.db", "sim")  # an engineer approves, the cell serves on
        v21 = _release_with_model(tmp_path / "cell.db", "ka-21", model)  # a new recipe made in the studio
        _, _, page = op.request("GET", "/lot")
        for label in (f"ka-real@{version}", f"ka-21@{v21}"):
            assert f'<option value="{label}">' in page
        assert _api(base + "api/orders")[1]["offered"] == [f"ka-21@{v21}", f"ka-real@{version}"]
        schema = json.loads(urllib.request.urlopen(base + "api/openapi.json", timeout=10).read())
        assert "ka-21" in schema["components"]["schemas"]["OrderIn"]["properties"]["recipe"]["enum"]
        # an order taken, then its pinned model changed before the lot loads it: refused with the reason
        status, a = _api(base + "api/orders", {"lot_id": "A", "recipe": "ka-21", "quantity": 1})
        assert status == 201 and a["recipe_label"] == f"ka-21@{v21}"
        kept = tmp_path / "kept.model"
        shutil.move(model, kept)
        status, refused = _api(base + "api/orders", {"lot_id": "X", "recipe": "ka-21", "quantity": 1})
        assert status == 400 and refused["field"] == "recipe_version" and "is missing" in refused["error"]
        _, _, page = op.request("GET", "/lot")
        assert f"<li>ka-21@{v21} is approved but not offered: the model its approval pinned" in page
        assert f'<option value="ka-21@{v21}">' not in page
        cell.call(lambda: c.send(Command.RESET, source="test"))
        cell.wait_for(lambda: service.book.get(a["order_id"]).state == "refused", 60, "order A refused")
        reason = service.book.get(a["order_id"]).reason
        assert reason.startswith(
            f"recipe ka-21@{v21}: vision.orientation.model: the model its approval pinned"
        )
        assert "is missing" in reason
        # the file back: the next order runs with it
        shutil.move(kept, model)
        status, b = _api(base + "api/orders", {"lot_id": "B", "recipe": "ka-21", "quantity": 1})
        assert status == 201
        cell.wait_for(lambda: service.lots_done == ["B"], 90, "lot B complete")
        cell.wait_state(State.IDLE)
    with TraceDB(tmp_path / "cell.db", readonly=True, cell_id="sim") as db:
        lot = next(x for x in db.lots() if x.lot_id == "B")
    assert (lot.recipe_name, lot.end_state) == ("ka-21", "complete")
    assert lot.model_version.startswith("studio-ka-21:")  # the model the approval pinned
