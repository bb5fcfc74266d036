"""The geometry proposed from a close-up of the real lab washer: the inspection's measurement (no nominal) gives
the diameters, teeth, pitch and notches of ``ka-real`` and tolerances its rules accept."""

from __future__ import annotations

import pytest
from real_data import REAL

from cell.geometry_proposal import propose_geometry
from cell.recipe import load_recipe
from cell.recipe_form import as_text, check_form
from vision.imageio import read_gray
from vision.teeth import InspectParams, inspect_closeup

CLOSEUP = REAL / "closeup" / "VisionDemo_sw_closeup.png"
PX_PER_MM = 29.6  # the label of that close-up (tests/fixtures/real/closeup_labels.csv)


@pytest.mark.skipif(not CLOSEUP.is_file(), reason=f"needs the real images in {REAL}")
def test_the_lab_washer_s_geometry_from_its_close_up():
    base = load_recipe("ka-20")  # another size: everything measured must come from the image
    inspection = inspect_closeup(read_gray(CLOSEUP), InspectParams(px_per_mm=PX_PER_MM))
    p = propose_geometry(inspection, PX_PER_MM, base.canonical()["geometry"])
    g, real = p.geometry, load_recipe("ka-real").geometry
    assert (g["tooth_count"], g["pitch_deg"], g["notch_positions_deg"]) == (15, 20.0, [60, 180, 300])
    assert g["od_mm"] == pytest.approx(real.od_mm, abs=0.3)
    assert g["root_d_mm"] == pytest.approx(real.root_d_mm, abs=0.3)
    assert g["id_mm"] == pytest.approx(real.id_mm, abs=0.3)
    assert g["tooth_width_mm"] == pytest.approx(real.tooth_width_mm, abs=0.25)
    assert (g["thickness_mm"], g["bend_deg"]) == (base.geometry.thickness_mm, base.geometry.bend_deg)
    # what it proposes is a recipe the rules accept, and the close-up then inspects as a good part
    checked = check_form(base, {f"geometry.{k}": as_text(v) for k, v in g.items()})
    assert checked.errors == {} and checked.recipe is not None
    assert p.measured["teeth"] == 15 and p.measured["px_per_mm"] == PX_PER_MM


def test_a_bad_scale_is_refused():
    with pytest.raises(ValueError, match="px_per_mm = 0"):
        propose_geometry(None, 0, {})
