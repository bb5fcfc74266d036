"""Washer identification: real feeder images, synthetic scenes with truth, and the pickability rules."""

from __future__ import annotations

import csv
from pathlib import Path

import cv2
import numpy as np
import pytest
from real_data import REAL

from vision.components import TABLE_DTYPE
from vision.errors import VisionInputError
from vision.identify import IdentifyParams, identify, match_points


def _real(name: str) -> Path:
    p = REAL / name
    if not p.exists():
        pytest.skip(f"real data not available: {p}")
    return p


def _csv_centres(image: str) -> np.ndarray:
    path = _real("derived/washer_detections_otsu_ccomp.csv")
    with path.open() as fh:
        rows = [r for r in csv.DictReader(fh) if r["image"] == image]
    return np.array([(float(r["x_center"]), float(r["y_center"])) for r in rows])


@pytest.mark.real_data
@pytest.mark.parametrize(
    ("image", "size_px", "count"),
    [("feeder/pyadept_test.png", (35, 55), 7), ("feeder/VisionDemo_sw_on_feeder.png", (50, 70), 4)],
)
def test_real_feeder_images_counts_and_centres(image, size_px, count):
    from vision.imageio import read_gray

    img = read_gray(_real(image))
    res = identify(img, IdentifyParams(size_px=size_px))
    assert len(res.washers) == count
    assert all(w.pickable for w in res.washers)
    truth = _csv_centres(image)
    assert len(truth) == count
    di, ti = match_points(res.centers_xy(), truth, 1.5)
    assert len(di) == count, f"centres farther than 1.5 px from the reference: {res.centers_xy()} vs {truth}"
    err = np.hypot(*(res.centers_xy()[di] - truth[ti]).T)
    assert err.max() < 1.5
    # Raster order of the centres.
    ys = [w.y_px for w in res.washers]
    assert ys == sorted(ys)
    assert [w.index for w in res.washers] == list(range(count))


@pytest.mark.real_data
def test_real_table_is_the_component_table_without_background():
    from vision.imageio import read_gray

    img = read_gray(_real("feeder/pyadept_test.png"))
    res = identify(img, IdentifyParams(size_px=(35, 55)))
    assert res.table.dtype == TABLE_DTYPE
    assert len(res.table) == res.n_components
    # Every reported washer's box is a row of the table (label = row + 1).
    for w in res.washers:
        row = res.table[w.label - 1]
        assert (row["left"], row["top"], row["width"], row["height"], row["area"]) == (
            w.left,
            w.top,
            w.width,
            w.height,
            w.area,
        )
    # The background (label 0) would be the whole image: not in the table.
    assert res.table["area"].max() < img.size / 2


# ------------------------------------------------------------------------------- synthetic, hand-drawn


def _ring(
    img: np.ndarray, x: float, y: float, r_out: float = 22.0, r_in: float = 15.5, grey: int = 30
) -> None:
    sh = 4  # sub-pixel centres
    cv2.circle(
        img,
        (round(x * 16), round(y * 16)),
        round((r_out + r_in) / 2 * 16),
        grey,
        round(r_out - r_in),
        cv2.LINE_AA,
        sh,
    )


def _canvas(shape=(300, 400), bg=215) -> np.ndarray:
    return np.full(shape, bg, np.uint8)


def test_solid_blobs_and_specks_are_not_washers():
    img = _canvas()
    _ring(img, 100, 100)
    cv2.circle(img, (250, 100), 22, 30, -1)  # a solid disc of washer size: fill ~1
    cv2.circle(img, (200, 220), 3, 30, -1)  # a speck
    res = identify(img, IdentifyParams(size_px=(35, 55)))
    assert len(res.washers) == 1
    assert abs(res.washers[0].x_px - 100) < 0.5 and abs(res.washers[0].y_px - 100) < 0.5


def test_border_cut_washer_is_reported_not_pickable():
    img = _canvas()
    _ring(img, 100, 100)
    _ring(img, 10, 200)  # cut by the left edge
    res = identify(img, IdentifyParams(size_px=(35, 55)))
    by_x = sorted(res.washers, key=lambda w: w.x_px)
    assert len(by_x) == 2
    assert by_x[0].reasons == ("border",) and not by_x[0].pickable
    assert by_x[1].pickable and by_x[1].reasons == ()


def test_touching_pairs_merged_and_separate():
    img = _canvas((300, 500))
    _ring(img, 80, 80)
    _ring(img, 80 + 40, 80)  # overlapping: one merged component
    _ring(img, 300, 200)
    _ring(img, 300 + 47, 200)  # 3 px gap: two components closer than r1 + r2 + margin
    _ring(img, 100, 220)  # alone
    # Without the closing, which would join a 3 px gap (and report the pair merged, also "touching").
    res = identify(img, IdentifyParams(size_px=(35, 55), close_px=1, touch_margin_px=4))
    reasons = sorted((round(w.x_px), w.reasons) for w in res.washers)
    assert len(res.washers) == 4, reasons
    merged = [w for w in res.washers if w.width > 60]
    assert len(merged) == 1 and merged[0].reasons == ("touching",)
    pair = [w for w in res.washers if w.y_px > 150 and w.x_px > 200]
    assert len(pair) == 2 and all(w.reasons == ("touching",) for w in pair)
    alone = [w for w in res.washers if w.pickable]
    assert len(alone) == 1 and abs(alone[0].x_px - 100) < 0.5


def test_clearance_annulus_blocks_a_pick():
    img = _canvas()
    _ring(img, 100, 120)
    _ring(img, 280, 120)
    cv2.circle(img, (100 + 22 + 5, 120), 2, 30, -1)  # debris 5 px outside the first washer's teeth
    free = identify(img, IdentifyParams(size_px=(35, 55)))
    assert [w.pickable for w in free.washers] == [True, True]
    res = identify(img, IdentifyParams(size_px=(35, 55), clearance_px=10, clearance_min_area_px=4))
    by_x = sorted(res.washers, key=lambda w: w.x_px)
    assert by_x[0].reasons == ("clearance",) and not by_x[0].pickable
    assert by_x[1].pickable
    # A finger annulus narrower than the gap lets it pass again.
    narrow = identify(img, IdentifyParams(size_px=(35, 55), clearance_px=3.5, clearance_min_area_px=4))
    assert [w.pickable for w in narrow.washers] == [True, True]


def test_from_mm_and_parameter_errors():
    p = IdentifyParams.from_mm(16.4, 2.9, 0.2, clearance_mm=3.0)
    assert p.size_px == pytest.approx((16.4 * 2.9 * 0.8, 16.4 * 2.9 * 1.2))
    assert p.clearance_px == pytest.approx(8.7)
    with pytest.raises(VisionInputError, match="size_px"):
        IdentifyParams(size_px=(50, 40))
    with pytest.raises(VisionInputError, match="fill_min"):
        IdentifyParams(fill_min=0.9, fill_max=0.5)
    with pytest.raises(VisionInputError, match="px_per_mm"):
        IdentifyParams.from_mm(16.4, 0.0)
    with pytest.raises(VisionInputError, match="uint8"):
        identify(np.zeros((100, 100), np.float32))
    with pytest.raises(VisionInputError, match="2-D"):
        identify(np.zeros((100, 100, 3), np.uint8))


# ------------------------------------------------------------------------------- synthetic, rendered


from sim_adapters import render  # noqa: E402


def _scene(seed, lighting, od_mm=16.4, px_per_mm=2.9, n=70):
    from sim_adapters.washer_model import WasherGeometry

    g = WasherGeometry.kartridge(od_mm)
    return render.random_feeder_scene(
        seed, n, g, px_per_mm=px_per_mm, lighting=lighting, n_touching_pairs=3, n_border_cut=4, debris=10
    )


@pytest.mark.parametrize("preset", ["backlit", "frontlit_grey"])
def test_detection_recall_and_no_false_detections_on_rendered_scenes(preset):
    lighting = getattr(render.Lighting, preset)()
    n_pick = n_found = n_false = n_wrong_pickable = 0
    errs, cc_errs = [], []
    for seed, od in ((501, 16.4), (502, 20.0), (503, 15.0)):
        img, truth = _scene(seed, lighting, od_mm=od)
        res = identify(img, IdentifyParams.from_mm(od, 2.9, 0.2))
        tc = np.array([(w.pose.x_px, w.pose.y_px) for w in truth.washers])
        tp = np.array([w.pickable for w in truth.washers])
        dp = np.array([w.pickable for w in res.washers])
        di, ti = match_points(res.centers_xy(), tc, 5.0)
        n_pick += int(tp.sum())
        n_found += int((tp[ti] & dp[di]).sum())
        unmatched = np.setdiff1d(np.arange(len(res.washers)), di)
        n_false += int(dp[unmatched].sum())
        n_wrong_pickable += int((dp[di] & ~tp[ti]).sum())
        ok = tp[ti] & dp[di]
        errs.extend(np.hypot(*(res.centers_xy()[di] - tc[ti]).T)[ok])
        rows = res.table[[res.washers[i].label - 1 for i in di[ok]]]
        cc_errs.extend(np.hypot(rows["x_center"] - tc[ti[ok], 0], rows["y_center"] - tc[ti[ok], 1]))
    assert n_found / n_pick >= 0.995, f"{preset}: found {n_found} of {n_pick} pickable washers"
    assert n_false == 0, f"{preset}: {n_false} pickable detections match no washer"
    assert n_wrong_pickable == 0, f"{preset}: {n_wrong_pickable} border/touching washers called pickable"
    # The circle fit: sub-pixel on median, and not worse than the component centroid.
    assert np.median(errs) < 1.0
    assert np.percentile(errs, 95) < 2.0
    assert np.median(errs) <= np.median(cc_errs) + 0.05


def _recall_counts(images, truths, ip):
    """(pickable in truth, of those found pickable, pickable detections matching no washer, border/touching
    washers called pickable)."""
    n_pick = n_found = n_false = n_wrong = 0
    for img, truth in zip(images, truths, strict=True):
        res = identify(img, ip)
        tc = np.array([(w.pose.x_px, w.pose.y_px) for w in truth.washers])
        tp = np.array([w.pickable for w in truth.washers])
        dp = np.array([w.pickable for w in res.washers], bool)
        di, ti = match_points(res.centers_xy(), tc, 5.0)
        n_pick += int(tp.sum())
        n_found += int((tp[ti] & dp[di]).sum())
        n_false += int(dp[np.setdiff1d(np.arange(len(res.washers)), di)].sum())
        n_wrong += int((dp[di] & ~tp[ti]).sum())
    return n_pick, n_found, n_false, n_wrong


@pytest.mark.parametrize("preset", ["backlit", "frontlit_grey"])
def test_large_washers_near_each_other_and_near_the_edge_are_found(preset):
    """OD 24 mm (~70 px): tooth tips a few px apart must not be closed into one blob, and a washer whose
    blurred tips reach the last row is judged by its fitted circle, not by its box."""
    lighting = getattr(render.Lighting, preset)()
    images, truths = [], []
    for seed in (603, 604):
        img, truth = _scene(seed, lighting, od_mm=24.0, n=45)
        images.append(img)
        truths.append(truth)
    n_pick, n_found, n_false, n_wrong = _recall_counts(images, truths, IdentifyParams.from_mm(24.0, 2.9, 0.2))
    assert n_pick >= 60
    assert n_found / n_pick >= 0.995, f"{preset}: found {n_found} of {n_pick} pickable 24 mm washers"
    assert n_false == 0 and n_wrong == 0, (n_false, n_wrong)


@pytest.mark.parametrize("preset", ["backlit", "frontlit_grey"])
def test_an_empty_plate_has_no_washers_and_no_piles(preset):
    """An empty plate is only sensor noise around the flat level, and Otsu still splits it in two: the noise
    specks, closed together, read as washers and piles at the size window of a 26.5 mm washer at 3.2 px/mm
    (the simulated cell's ka-26), so the feeder purged and flipped an empty surface instead of dispensing
    until FLIP_BUDGET held the lot. Foreground must be clearly darker than the plate."""
    from sim_adapters.washer_model import WasherGeometry

    lighting = getattr(render.Lighting, preset)()
    for od_mm in (15.0, 20.0, 26.5):
        for seed in range(3):
            img, _truth = render.render_feeder(
                [],
                WasherGeometry.kartridge(od_mm),
                px_per_mm=3.2,
                lighting=lighting,
                rng=np.random.default_rng(seed),
            )
            res = identify(img, IdentifyParams.from_mm(od_mm, 3.2, 0.2))
            assert (len(res.washers), len(res.clusters)) == (0, 0), (
                f"{preset}, {od_mm} mm, seed {seed}: {len(res.washers)} washers and "
                f"{[(c.kind, c.est_washers) for c in res.clusters]} on an empty plate (threshold {res.threshold})"
            )
    # one washer on the plate is still found at the threshold its contrast gives
    g = WasherGeometry.kartridge(26.5)
    img, _truth = render.render_feeder(
        [render.WasherPose(512.0, 384.0, 0.0, True)],
        g,
        px_per_mm=3.2,
        lighting=lighting,
        rng=np.random.default_rng(0),
    )
    res = identify(img, IdentifyParams.from_mm(26.5, 3.2, 0.2))
    assert [w.pickable for w in res.washers] == [True] and res.threshold < 180


def test_mixed_lighting_large_and_bright_washers_are_found():
    """Seeded scenes with a moved lamp: a reflective washer whose ring is grey under the front lamp, and
    large ones 3 px from the image edge."""
    from cell.training import synthetic_scenes
    from sim_adapters.washer_model import WasherGeometry

    counts = np.zeros(4, int)
    for od, seed, n_img, n in ((24.0, 540, 2, 40), (20.0, 500, 8, 60)):
        images, truths, _ = synthetic_scenes(
            n_img, seed=seed, geometry=WasherGeometry.kartridge(od), n_washers=n
        )
        # Only the scenes that held the hard cases, to keep the test short.
        keep = [1] if od == 24.0 else [7]
        counts += _recall_counts(
            [images[k] for k in keep], [truths[k] for k in keep], IdentifyParams.from_mm(od, 2.9, 0.2)
        )
    n_pick, n_found, n_false, n_wrong = counts
    assert n_found == n_pick, f"found {n_found} of {n_pick}"
    assert n_false == 0 and n_wrong == 0


def test_debris_in_the_hole_does_not_move_the_centre():
    img = _canvas()
    _ring(img, 150.3, 140.6)
    cv2.circle(img, (150, 141), 6, 30, -1)  # a speck lying in the hole
    res = identify(img, IdentifyParams(size_px=(35, 55)))
    assert len(res.washers) == 1
    w = res.washers[0]
    assert abs(w.x_px - 150.3) < 0.5 and abs(w.y_px - 140.6) < 0.5, w
    assert abs(w.radius_px - 22.0) < 1.5


def test_washer_close_to_the_edge_uses_its_fitted_circle():
    img = _canvas()
    _ring(img, 100, 100)
    _ring(img, 200, 22.0 + 2.5)  # whole, its edge 2.5 px from the top row
    _ring(img, 300, 20.0)  # 2 px of it cut off by the top edge
    res = identify(img, IdentifyParams(size_px=(35, 55)))
    by_x = sorted(res.washers, key=lambda w: w.x_px)
    assert [round(w.x_px) for w in by_x] == [100, 200, 300]
    assert by_x[0].pickable and by_x[1].pickable, by_x
    assert by_x[2].reasons == ("border",)


def test_radius_matches_truth_on_rendered_scene():
    img, truth = _scene(511, render.Lighting.backlit())
    res = identify(img, IdentifyParams.from_mm(16.4, 2.9, 0.2))
    tc = np.array([(w.pose.x_px, w.pose.y_px) for w in truth.washers])
    di, ti = match_points(res.centers_xy(), tc, 5.0)
    sel = [
        (d, t) for d, t in zip(di, ti, strict=True) if res.washers[d].pickable and truth.washers[t].pickable
    ]
    err = [res.washers[d].radius_px - truth.washers[t].radius_px for d, t in sel]
    assert abs(np.median(err)) < 1.0


def test_border_and_touching_flags_follow_truth():
    img, truth = _scene(521, render.Lighting.backlit())
    res = identify(img, IdentifyParams.from_mm(16.4, 2.9, 0.2))
    tc = np.array([(w.pose.x_px, w.pose.y_px) for w in truth.washers])
    blocked = [t for t in truth.washers if not t.pickable]
    accounted = []
    for t in blocked:
        # detections centred on the washer's visible part (a cut washer's centroid, a merged pair's middle)
        left, top, width, height = t.bbox
        near = [w for w in res.washers if left <= w.x_px < left + width and top <= w.y_px < top + height]
        # Every border-cut / touching washer seen by the vision is reported as not pickable.
        assert all(not w.pickable for w in near), (t, near)
        accounted.append(bool(near))
    # ... and each one was seen, so the check above did not run on nothing
    assert blocked and all(accounted), f"{sum(accounted)} of {len(blocked)} blocked washers seen"
    assert any("border" in w.reasons for w in res.washers)
    assert any("touching" in w.reasons for w in res.washers)
    assert len(tc) == len(truth.washers)


def test_stage_profile_does_not_change_the_result():
    from sim_adapters.render import random_feeder_scene
    from sim_adapters.washer_model import WasherGeometry
    from vision.stages import Stages

    img, _ = random_feeder_scene(5, 30, WasherGeometry.kartridge(16.4), px_per_mm=2.9)
    params = IdentifyParams.from_mm(16.4, 2.9, 0.2)
    stages = Stages()
    plain, timed = identify(img, params), identify(img, params, stages=stages)
    assert plain.washers == timed.washers and plain.threshold == timed.threshold
    assert list(stages.mean_ms()) == [
        "blur", "background", "threshold", "labelling", "filter", "centre_fit", "touching", "clearance", "result",
    ]  # fmt: skip
    assert stages.calls == 1 and all(v >= 0 for v in stages.mean_ms().values())
    assert sum(stages.mean_ms().values()) > 0  # the stages were timed, not left at zero


def test_a_gripper_annulus_under_a_pixel_wide_is_checked_not_refused():
    # clearance 2.9 px leaves 0.9 px beyond the 2 px gap: the annulus grid still needs two radii
    from sim_adapters.render import random_feeder_scene
    from sim_adapters.washer_model import WasherGeometry

    geometry = WasherGeometry.kartridge(16.4)
    frame, _ = random_feeder_scene(1, 40, geometry, px_per_mm=2.9)
    params = IdentifyParams.from_mm(geometry.od_mm, 2.9, 0.2, clearance_mm=1.0)
    found = identify(frame, params)
    assert len(found.washers) >= 30 and any(w.pickable for w in found.washers)
