"""What identify cannot count one by one: touching groups and piles, on rendered images with known truth,
and how the cell's vision stack turns them into decision-table counts."""

from __future__ import annotations

import numpy as np
import pytest

from sim_adapters import render
from vision.identify import CLUSTER_KINDS, Cluster, IdentifyParams, identify

PX_PER_MM = 3.2
SIZE_RC = (768, 1024)


def _geometry():
    return render.default_geometry()


def _params(**kw) -> IdentifyParams:
    g = _geometry()
    return IdentifyParams.from_mm(g.od_mm, PX_PER_MM, 0.2, fill_min=0.2, fill_max=0.9, clearance_mm=3.0, **kw)


def _pile(center_xy, n, rng, spread_frac=0.35):
    """``n`` washers lying on each other around ``center_xy`` (px): centres scattered by a third of a
    diameter, so they overlap heavily."""
    d = _geometry().od_mm * PX_PER_MM
    out = []
    for k in range(n):
        dx, dy = rng.normal(0.0, spread_frac * d, 2)
        out.append(
            render.WasherPose(
                x_px=float(center_xy[0] + dx),
                y_px=float(center_xy[1] + dy),
                rotation_deg=float(rng.uniform(0, 360)),
                correct=bool(k % 2),
            )
        )
    return out


def _scene(seed=0):
    """Two lone washers, one touching pair, a pile of 8 and a pile of 12 along a 'wall' (a row)."""
    rng = np.random.default_rng(seed)
    d = _geometry().od_mm * PX_PER_MM
    lone = [
        render.WasherPose(x_px=180.0, y_px=160.0, rotation_deg=0.0, correct=True),
        render.WasherPose(x_px=180.0, y_px=600.0, rotation_deg=40.0, correct=False),
    ]
    pair = [
        render.WasherPose(x_px=480.0, y_px=160.0, rotation_deg=10.0, correct=True),
        render.WasherPose(x_px=480.0 + d, y_px=160.0, rotation_deg=30.0, correct=False),  # tips touch
    ]
    pile8 = _pile((560.0, 480.0), 8, rng)
    # a long pile along the right-hand edge of the surface, as washers pushed against the front wall
    wall = []
    for k in range(12):
        wall.append(
            render.WasherPose(
                x_px=float(880.0 + rng.normal(0, 0.25 * d)),
                y_px=float(200.0 + k * 0.55 * d),
                rotation_deg=float(rng.uniform(0, 360)),
                correct=bool(k % 3 == 0),
            )
        )
    img, _truth = render.render_feeder(
        lone + pair + pile8 + wall,
        _geometry(),
        px_per_mm=PX_PER_MM,
        lighting=render.Lighting.backlit(),
        size_rc=SIZE_RC,
        rng=rng,
    )
    return img


@pytest.fixture(scope="module")
def scene():
    return _scene()


def _contains(c: Cluster, x: float, y: float) -> bool:
    return c.left <= x <= c.left + c.width and c.top <= y <= c.top + c.height


def test_piles_and_touching_groups_are_reported_with_area_and_estimated_count(scene):
    res = identify(scene, _params())
    assert all(isinstance(c, Cluster) and c.kind in CLUSTER_KINDS for c in res.clusters)
    pair = [c for c in res.clusters if _contains(c, 480.0, 160.0)]
    pile8 = [c for c in res.clusters if _contains(c, 560.0, 480.0)]
    wall = [c for c in res.clusters if _contains(c, 880.0, 400.0)]
    assert len(pair) == len(pile8) == len(wall) == 1, res.clusters
    assert len(res.clusters) == 3  # the lone washers are no cluster
    (pair,), (pile8,), (wall,) = pair, pile8, wall
    assert pair.est_washers == 2
    # overlapping washers hide each other: the estimate (area / one washer) is below the truth, but a pile
    # is always more than one washer and a bigger pile estimates bigger
    assert 2 <= pile8.est_washers <= 8
    assert wall.kind == "pile" and pile8.est_washers < wall.est_washers <= 12
    for c in res.clusters:
        assert c.area_mm2 == pytest.approx(c.area_px / PX_PER_MM**2)
        assert c.area_px == int(res.table["area"][c.label - 1])
    # the two lone washers are found and pickable, and no washer of the list sits inside the wall pile
    lone = [w for w in res.washers if w.pickable]
    assert len(lone) == 2
    for w, (x, y) in zip(sorted(lone, key=lambda w: w.y_px), ((180.0, 160.0), (180.0, 600.0)), strict=True):
        assert abs(w.x_px - x) < 1.5 and abs(w.y_px - y) < 1.5
    assert not any(_contains(wall, w.x_px, w.y_px) for w in res.washers)


def test_cluster_area_in_mm2_only_with_a_scale(scene):
    p = _params()
    res = identify(scene, IdentifyParams(**{**p.__dict__, "px_per_mm": None}))
    assert res.clusters and all(c.area_mm2 is None for c in res.clusters)


def test_separate_washers_make_no_cluster():
    g = _geometry()
    img, truth = render.random_feeder_scene(
        7, 12, g, px_per_mm=PX_PER_MM, lighting=render.Lighting.backlit(), n_touching_pairs=0, n_border_cut=0
    )
    res = identify(img, _params())
    assert res.clusters == ()
    assert len(res.washers) == 12


def test_bad_scale_refused():
    from vision.errors import VisionInputError

    with pytest.raises(VisionInputError, match="px_per_mm = -1"):
        IdentifyParams(px_per_mm=-1.0)


def test_vision_stack_counts_piled_washers_in_total(scene):
    from cell.plan import compile_plan
    from cell.recipe import load_recipe
    from cell.vision_stack import VisionStack
    from vision.calibration import Calibration

    cal = Calibration.synthetic((SIZE_RC[1], SIZE_RC[0]), PX_PER_MM)
    plan = compile_plan(
        load_recipe("ka-real"),
        feeder_px_per_mm=PX_PER_MM,
        principal_point_xy_px=None,
        inspection_px_per_mm=None,
        feeder_size_px=_params().size_px,  # the rendered washer's window (the renderer's default OD)
    )
    stack = VisionStack(plan, None, cal)
    assert stack.identify_params.px_per_mm == PX_PER_MM
    view = stack.see_feeder(scene)
    c = view.counts
    res = view.identification
    assert c.clusters == 3
    assert c.piled == sum(cl.est_washers for cl in res.clusters)
    # a touching group is one entry of the washer list (the pair, and the pile of 8 here); it counts with its
    # estimate instead. The wall pile is no entry: it counts only through its estimate.
    touching = [cl for cl in res.clusters if cl.kind == "touching"]
    assert {cl.label for cl in touching} <= {w.label for w in res.washers}
    assert c.total == len(res.washers) - len(touching) + c.piled
    assert c.unknown == len(res.washers)  # no orientation model: every entry is unknown
