"""The compiled recipe plan: each value from one source, read by vision, strategy, inspection and runner."""

from __future__ import annotations

import json

import pytest
import yaml

from cell import assemble
from cell.cli import main
from cell.config import CELLS_DIR, load_config
from cell.core.strategy import FeederStrategy
from cell.errors import ConfigError, RecipeError
from cell.plan import plan_for_cell
from cell.recipe import RECIPES_DIR, derive_recipe, load_recipe, parse_yaml, validate_recipe


@pytest.fixture(scope="module")
def sim():
    cfg, path = load_config("sim")
    return cfg, path, assemble.load_calibration(cfg, path)


def test_every_consumer_reads_the_plan(sim):
    cfg, _, cal = sim
    recipe = derive_recipe(load_recipe("ka-20"), ["robot.settle_s=0.35"])
    plan = plan_for_cell(recipe, cfg, cal)
    # inspection scale: the cell's, nowhere else
    assert plan.inspection_px_per_mm == cfg.calibration.inspection_px_per_mm == plan.inspect.px_per_mm
    assert plan.nominal.tooth_width_mm == recipe.geometry.tooth_width_mm and plan.unchecked == ()
    # the twin renders the close-up at the same scale; the runner waits the recipe's settle time
    assert assemble.twin_config(cfg, plan, cal).closeup_px_per_mm == plan.inspection_px_per_mm
    settings = assemble.run_settings(plan, "L1", 5)
    assert settings.gripper_settle_s == 0.35
    assert settings.pick_dz_mm == recipe.robot.pick_dz_mm + recipe.geometry.thickness_mm / 2
    # the feeder vision: calibration scale and principal point, recipe confidence
    assert plan.feeder_px_per_mm == cal.px_per_mm
    assert plan.features.principal_point_xy_px == cal.principal_point_xy_px
    lo, hi = plan.identify.size_px
    assert lo == pytest.approx(
        recipe.geometry.od_mm * cal.px_per_mm * (1 - recipe.vision.feeder.size_tol_frac)
    )
    assert plan.min_confidence == recipe.vision.orientation.min_confidence
    # the strategy the controller gets decides as the recipe's table does
    assert plan.feeder_strategy().format_table() == FeederStrategy.from_recipe(recipe).format_table()


def test_plan_is_frozen(sim):
    cfg, _, cal = sim
    plan = plan_for_cell(load_recipe("ka-real"), cfg, cal)
    with pytest.raises(AttributeError):
        plan.min_confidence = 0.5  # type: ignore[misc]


def test_recipe_cannot_set_the_inspection_scale():
    text = (RECIPES_DIR / "ka-20.yaml").read_text()
    data = parse_yaml(text, "ka-20.yaml")
    data["vision"]["inspection"]["px_per_mm"] = 29.0
    with pytest.raises(
        RecipeError, match=r"vision\.inspection\.px_per_mm.*calibration\.inspection_px_per_mm"
    ):
        validate_recipe(data, "ka-20.yaml")


def test_simulated_cell_needs_the_inspection_scale(sim, tmp_path):
    _, _, cal = sim
    data = yaml.safe_load((CELLS_DIR / "sim.yaml").read_text())
    del data["calibration"]["inspection_px_per_mm"]
    path = tmp_path / "cell.yaml"
    path.write_text(yaml.safe_dump(data))
    cfg2, _ = load_config(path)
    plan = plan_for_cell(load_recipe("ka-20"), cfg2, cal)
    assert plan.unchecked == ("width", "length") and plan.nominal.tooth_width_mm is None
    with pytest.raises(ConfigError, match="inspection_px_per_mm"):
        assemble.twin_config(cfg2, plan, cal)


def test_recipe_show_plan(capsys):
    assert main(["recipe", "show", "ka-real", "--plan"]) == 0
    out = capsys.readouterr().out
    assert (
        "inspection_px_per_mm: 29.5" in out
        and "settle_s: 0.2" in out
        and "0  pickable_correct >= 1 -> pick" in out
    )
    assert main(["recipe", "show", "ka-real", "--plan", "--json"]) == 0
    plan = json.loads(capsys.readouterr().out)["plan"]
    assert plan["inspect"]["px_per_mm"] == 29.5 and plan["motions"]["flip"] == {"reps": 2, "speed": 6}
