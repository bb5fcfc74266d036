"""Feeder image labels by washer: the points file ``cell vision train --labels`` reads (written and read back, a
bad row named), a click's label replacing the earlier one on that washer, and the counts ``cell recipe
qualify`` checks derived from them (what is not a washer does not count; orientations once all are labelled)."""

from __future__ import annotations

import pytest

from cell.assemble import washer_geometry
from cell.errors import InputError
from cell.feeder_labels import Labelled, counts, read_points, relabel, update_counts, write_points
from cell.qualify import FEEDER_COLUMNS, read_labels
from cell.recipe import load_recipe
from vision.orientation import NOT_A_WASHER


def _washers() -> list[Labelled]:
    return [
        Labelled(100.0, 100.0, 20.0, True, -1),
        Labelled(200.0, 100.0, 20.0, True, -1),
        Labelled(300.0, 300.0, 20.0, False, -1),  # touching or at the border: not pickable
    ]


def test_points_are_written_as_the_training_reads_them(tmp_path):
    path = tmp_path / "feeder_washers.csv"
    img = tmp_path / "feeder" / "a.png"
    write_points(path, {img: [(10.0, 20.5, 1), (30.0, 40.0, 0), (50.0, 60.0, NOT_A_WASHER)]})
    assert path.read_text().splitlines() == [
        "image,x,y,label",
        "feeder/a.png,10.0,20.5,correct",
        "feeder/a.png,30.0,40.0,incorrect",
        "feeder/a.png,50.0,60.0,not-a-washer",
    ]
    assert read_points(path) == {img: [(10.0, 20.5, 1), (30.0, 40.0, 0), (50.0, 60.0, NOT_A_WASHER)]}
    path.write_text("image,x,y,label\nfeeder/a.png,10,20,sideways\n")
    with pytest.raises(InputError, match=r"feeder_washers.csv:2: label 'sideways' must be 'correct'"):
        read_points(path)
    write_points(path, {img: []})  # no labels left: no file
    assert not path.exists()


def test_a_click_replaces_the_label_of_its_washer_and_the_counts_follow(tmp_path):
    washers = _washers()
    points = relabel(washers, [], 105, 95, 1)
    points = relabel(washers, points, 200, 100, 0)
    assert points == [(100.0, 100.0, 1), (200.0, 100.0, 0)]
    assert relabel(washers, points, 98, 101, 0) == [(200.0, 100.0, 0), (100.0, 100.0, 0)]
    assert relabel(washers, points, 100, 100, -1) == [(200.0, 100.0, 0)]  # "no label"
    with pytest.raises(InputError, match="no washer at x=150, y=200 px"):
        relabel(washers, points, 150, 200, 1)

    half = [
        Labelled(w.x_px, w.y_px, w.radius_px, w.pickable, lab)
        for w, lab in zip(washers, (1, -1, -1), strict=True)
    ]
    assert counts(half, 3.2) == {
        "washers": 3,
        "pickable": 2,
        "correct": None,
        "incorrect": None,
        "px_per_mm": 3.2,
    }
    done = [
        Labelled(w.x_px, w.y_px, w.radius_px, w.pickable, lab)
        for w, lab in zip(washers, (1, 0, NOT_A_WASHER), strict=True)
    ]
    row = counts(done, 3.2)
    assert row == {"washers": 2, "pickable": 2, "correct": 1, "incorrect": 1, "px_per_mm": 3.2}
    path = tmp_path / "feeder_labels.csv"
    update_counts(path, {"a.png": row, "b.png": counts(half, 3.2)})
    update_counts(path, {"b.png": None})
    assert read_labels(path, FEEDER_COLUMNS, "washers") == {"a.png": row}  # qualify's own reader


def test_the_labels_of_a_rendered_image_are_matched_to_the_washers_the_cell_finds():
    from cell.feeder_labels import labelled
    from cell.plan import compile_plan
    from sim_adapters.render import Lighting, random_feeder_scene
    from vision.identify import identify

    recipe = load_recipe("ka-real")
    image, truth = random_feeder_scene(
        7, 8, washer_geometry(recipe.geometry), px_per_mm=3.2, lighting=Lighting.backlit()
    )
    plan = compile_plan(recipe, feeder_px_per_mm=3.2, principal_point_xy_px=None, inspection_px_per_mm=None)
    ident = identify(image, plan.feeder_identify())
    points = [(w.pose.x_px, w.pose.y_px, int(w.pose.correct)) for w in truth.washers]
    found = labelled(ident, points, "scene 7")
    assert len(found) == len(ident.washers) >= 6
    assert all(w.label in (0, 1) for w in found if w.pickable)
    row = counts(found, 3.2)
    assert row["correct"] + row["incorrect"] == row["pickable"] == sum(w.pickable for w in ident.washers)
