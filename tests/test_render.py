"""Synthetic feeder and close-up images: determinism, ground truth, sizes, orientation physics, defects."""

from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np
import pytest
from real_data import REAL

from sim_adapters import render
from sim_adapters.render import (
    Lighting,
    ToothDefect,
    WasherGeometry,
    WasherPose,
    random_feeder_scene,
    render_closeup,
    render_feeder,
)

G = WasherGeometry.kartridge()


def quiet(lighting: Lighting) -> Lighting:
    """The same lighting without sensor noise, so comparisons see only the scene."""
    return dataclasses.replace(lighting, noise_sigma=0.0)


def one_washer(pose: WasherPose, *, lighting: Lighting | None = None, px_per_mm: float = 2.9, geometry=G):
    lighting = quiet(lighting or Lighting.backlit())
    return render_feeder(
        [pose], geometry, px_per_mm=px_per_mm, lighting=lighting, rng=np.random.default_rng(0)
    )


# ------------------------------------------------------------------------------------ determinism


def test_same_seed_same_bytes_and_different_seed_differs():
    kw = dict(n_touching_pairs=1, n_border_cut=2, debris=6)
    a, ta = random_feeder_scene(11, 20, G, **kw)
    b, tb = random_feeder_scene(11, 20, G, **kw)
    c, tc = random_feeder_scene(12, 20, G, **kw)
    assert a.tobytes() == b.tobytes()
    assert ta == tb
    assert a.tobytes() != c.tobytes()
    assert [w.pose for w in ta.washers] != [w.pose for w in tc.washers]


def test_sprite_cache_does_not_change_the_image():
    poses = [WasherPose(200.5, 300.25, 33.0, True), WasherPose(700.0, 400.0, 123.0, False)]
    render.clear_caches()
    cold, _ = render_feeder(
        poses, G, px_per_mm=2.9, lighting=Lighting.backlit(), rng=np.random.default_rng(3)
    )
    warm, _ = render_feeder(
        poses, G, px_per_mm=2.9, lighting=Lighting.backlit(), rng=np.random.default_rng(3)
    )
    assert cold.tobytes() == warm.tobytes()


def test_closeup_is_deterministic_for_a_seeded_rng():
    a, _ = render_closeup(
        G, rng=np.random.default_rng(5), rotation_deg=10.0, size_rc=(480, 640), px_per_mm=16.0
    )
    b, _ = render_closeup(
        G, rng=np.random.default_rng(5), rotation_deg=10.0, size_rc=(480, 640), px_per_mm=16.0
    )
    c, _ = render_closeup(
        G, rng=np.random.default_rng(6), rotation_deg=10.0, size_rc=(480, 640), px_per_mm=16.0
    )
    assert a.tobytes() == b.tobytes()
    assert a.tobytes() != c.tobytes()


@pytest.mark.parametrize("size_rc", [(768, 1024), (1024, 768), (240, 320)])
def test_dtype_and_shape(size_rc):
    img, truth = random_feeder_scene(1, 3, G, size_rc=size_rc)
    assert img.dtype == np.uint8 and img.shape == size_rc
    assert len(truth.washers) == 3 and truth.px_per_mm == 2.9 and truth.seed == 1
    close, ct = render_closeup(G, rng=np.random.default_rng(0), size_rc=(300, 400), px_per_mm=10.0)
    assert close.dtype == np.uint8 and close.shape == (300, 400)
    assert ct.tooth_count == 15


# --------------------------------------------------------------------------------- truth records


def dark_mask(img: np.ndarray) -> np.ndarray:
    t, _ = cv2.threshold(img, 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
    return img < t


def test_bbox_contains_the_dark_silhouette_and_matches_the_radius():
    img, truth = random_feeder_scene(21, 25, G, lighting=quiet(Lighting.backlit()), n_border_cut=3)
    dark = dark_mask(img)
    rows, cols = img.shape
    yy, xx = np.mgrid[0:rows, 0:cols]
    for w in truth.washers:
        near = dark & (np.hypot(xx - w.pose.x_px, yy - w.pose.y_px) <= w.radius_px + 3)
        ys, xs = np.nonzero(near)
        left, top, width, height = w.bbox
        assert (
            xs.min() >= left - 1
            and xs.max() <= left + width
            and ys.min() >= top - 1
            and ys.max() <= top + height
        )
        if not w.border_cut:
            # a notch or a gap at the extreme shortens the box by up to a tooth length
            tooth_px = G.tooth_length_mm * math.cos(math.radians(G.bend_deg)) * truth.px_per_mm
            assert 2 * w.radius_px - tooth_px - 1 <= width <= 2 * w.radius_px + 2
            assert 2 * w.radius_px - tooth_px - 1 <= height <= 2 * w.radius_px + 2
            # pixel centres are at integers: the bbox centre is left + (width - 1) / 2
            assert abs(left + (width - 1) / 2 - w.pose.x_px) <= tooth_px / 2 + 1
            assert abs(top + (height - 1) / 2 - w.pose.y_px) <= tooth_px / 2 + 1


def test_border_cut_flags_match_the_bbox_touching_the_frame():
    img, truth = random_feeder_scene(4, 16, G, n_border_cut=5)
    rows, cols = img.shape
    flags = []
    for w in truth.washers:
        left, top, width, height = w.bbox
        at_edge = left == 0 or top == 0 or left + width == cols or top + height == rows
        assert w.border_cut == at_edge, w
        flags.append(w.border_cut)
    assert sum(flags) == 5


def test_touching_pairs_are_flagged_and_merge_after_thresholding():
    img, truth = random_feeder_scene(8, 14, G, lighting=quiet(Lighting.backlit()), n_touching_pairs=2)
    touching = [w for w in truth.washers if w.touching]
    assert len(touching) == 4
    n, labels = cv2.connectedComponents(dark_mask(img).astype(np.uint8), connectivity=8)
    for w in touching:
        partner = min(
            (o for o in touching if o is not w),
            key=lambda o: math.hypot(o.pose.x_px - w.pose.x_px, o.pose.y_px - w.pose.y_px),
        )
        assert (
            math.hypot(partner.pose.x_px - w.pose.x_px, partner.pose.y_px - w.pose.y_px)
            <= w.radius_px + partner.radius_px + 1
        )

        # the pair is one blob: the ring pixel of each washer nearest the other carries the same label
        def ring_label(a, b):
            ang = math.atan2(b.pose.y_px - a.pose.y_px, b.pose.x_px - a.pose.x_px)
            r = 0.5 * (G.root_d_mm + G.id_mm) / 2 * truth.px_per_mm
            return labels[round(a.pose.y_px + r * math.sin(ang)), round(a.pose.x_px + r * math.cos(ang))]

        assert ring_label(w, partner) == ring_label(partner, w) != 0
    for w in truth.washers:
        assert w.pickable == (not w.border_cut and not w.touching)
    assert sum(w.pickable for w in truth.washers) == 10


def test_pickable_washers_are_separate_components_of_washer_size():
    img, truth = random_feeder_scene(30, 30, G, debris=8)
    dark = dark_mask(img).astype(np.uint8)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(dark, connectivity=8)
    for w in truth.washers:
        lab = labels[w.bbox[1] : w.bbox[1] + w.bbox[3], w.bbox[0] : w.bbox[0] + w.bbox[2]]
        ids, counts = np.unique(lab[lab > 0], return_counts=True)
        main = ids[np.argmax(counts)]
        x, y, bw, bh, _ = stats[main]
        assert abs(bw - w.bbox[2]) <= 2 and abs(bh - w.bbox[3]) <= 2
    assert len(truth.debris) == 8


def test_debris_are_dark_specks_and_albedo_varies_per_part():
    img, truth = random_feeder_scene(9, 10, G, lighting=quiet(Lighting.backlit()), debris=12)
    plate = np.median(img)
    for x, y, size in truth.debris:
        if size >= 3:
            assert img[round(y), round(x)] < plate - 40
    albedos = [w.pose.albedo for w in truth.washers]
    assert np.std(albedos) > 0.03 and len(set(albedos)) == 10
    # a more reflective part is brighter at the same pose
    pose = WasherPose(400.0, 300.0, 5.0, True)
    dull, _ = one_washer(dataclasses.replace(pose, albedo=0.8))
    shiny, _ = one_washer(dataclasses.replace(pose, albedo=1.3))
    ring = (slice(300 - 22, 300 + 23), slice(400 - 22, 400 + 23))
    assert shiny[ring].astype(float).sum() > dull[ring].astype(float).sum()


# ------------------------------------------------------------------------------------------ sizes


def test_sizes_scale_with_px_per_mm_and_match_the_real_camera():
    pose = WasherPose(512.0, 384.0, 0.0, True)
    _, t29 = one_washer(pose, px_per_mm=2.9)
    _, t40 = one_washer(pose, px_per_mm=4.0)
    w29, w40 = t29.washers[0].bbox[2], t40.washers[0].bbox[2]
    assert w40 / w29 == pytest.approx(4.0 / 2.9, rel=0.05)
    assert t40.washers[0].radius_px / t29.washers[0].radius_px == pytest.approx(4.0 / 2.9, rel=1e-3)
    # the real feeder images: ~44 px (pyadept test.png) and ~60 px (sw_on_feeder.png) for OD ~15..20 mm
    assert 40 <= w29 <= 50
    _, t_big = one_washer(pose, px_per_mm=2.9, geometry=WasherGeometry.kartridge(26.5))
    assert 70 <= t_big.washers[0].bbox[2] <= 80


def test_closeup_spans_like_the_real_inspection_image():
    img, truth = render_closeup(G, rng=np.random.default_rng(0))
    assert img.shape == (1024, 1360)
    ys, xs = np.nonzero(dark_mask(img))
    assert 570 <= xs.max() - xs.min() + 1 <= 610 and 570 <= ys.max() - ys.min() + 1 <= 610
    assert truth.ring_radius_px == pytest.approx(255, abs=8)
    assert truth.tip_radius_px == pytest.approx(296, abs=8)


# ---------------------------------------------------------------------------- orientation physics


def band_asymmetry(img: np.ndarray, pose: WasherPose, truth, lighting: Lighting) -> float:
    """Mean grey of the tooth band on the side facing the lamp minus the side away from it."""
    rows, cols = img.shape
    yy, xx = np.mgrid[0:rows, 0:cols]
    dx, dy = xx - pose.x_px, yy - pose.y_px
    r = np.hypot(dx, dy)
    band = (r > G.root_d_mm / 2 * truth.px_per_mm) & (r < truth.washers[0].radius_px)
    lx, ly, _ = lighting.lamp_xyz_mm
    to_lamp = (
        lx - (pose.x_px - (cols - 1) / 2) / truth.px_per_mm,
        ly - (pose.y_px - (rows - 1) / 2) / truth.px_per_mm,
    )
    toward = dx * to_lamp[0] + dy * to_lamp[1] > 0
    return float(img[band & toward].mean() - img[band & ~toward].mean())


@pytest.mark.parametrize("xy", [(150.3, 150.6), (512.3, 384.6), (900.3, 650.6)])
@pytest.mark.parametrize(
    "lighting", [Lighting.backlit(), Lighting.frontlit_grey()], ids=["backlit", "frontlit"]
)
def test_orientations_differ_in_shading_not_in_silhouette(xy, lighting):
    up, t_up = one_washer(WasherPose(*xy, 11.0, True), lighting=lighting)
    down, t_down = one_washer(WasherPose(*xy, 11.0, False), lighting=lighting)
    x, y = round(xy[0]), round(xy[1])
    a, b = (
        up[y - 30 : y + 31, x - 30 : x + 31].astype(float),
        down[y - 30 : y + 31, x - 30 : x + 31].astype(float),
    )
    diff = np.abs(a - b)
    assert diff.mean() > 1.0 and diff.max() > 25  # measurable...
    assert diff.mean() < 12  # ...but subtle: the same dark ring on the same plate
    if lighting.backlight > 0:  # under the backlight the silhouette is the part's outline alone
        thr = 0.6 * np.median(a)
        area_up, area_down = (a < thr).sum(), (b < thr).sum()
        assert abs(area_up - area_down) / area_up < 0.05
    # teeth bent towards the camera lean their facets inwards: the teeth on the far side from the lamp
    # face it, so the tooth band is relatively brighter away from the lamp than with the part upside down
    assert band_asymmetry(up, t_up.washers[0].pose, t_up, lighting) < band_asymmetry(
        down, t_down.washers[0].pose, t_down, lighting
    )


def test_grey_pattern_depends_on_position_relative_to_the_lamp():
    light = Lighting.backlit()
    near = WasherPose(150.3, 150.6, 11.0, True)
    far = WasherPose(900.3, 650.6, 11.0, True)
    img_n, t_n = one_washer(near, lighting=light)
    img_f, t_f = one_washer(far, lighting=light)
    # near the lamp the band is darker on the side facing it, far from it brighter: the pattern swings
    # with the direction and distance of the lamp, so position matters to a classifier
    assert band_asymmetry(img_n, near, t_n, light) < -5
    assert band_asymmetry(img_f, far, t_f, light) > 5


def test_lifted_ring_shifts_outwards_by_parallax():
    # black parts on a plain backlight: only geometry is left
    silhouette = Lighting(backlight=220.0, lamp_xyz_mm=(0.0, 0.0, 400.0), lamp_gain=0.0, ambient=0.0)

    def hole_centre(x, y, correct):
        img, truth = render_feeder([WasherPose(x, y, 0.0, correct)], G, px_per_mm=2.9, lighting=silhouette,
                                   rng=np.random.default_rng(0))  # fmt: skip
        yy, xx = np.mgrid[0 : img.shape[0], 0 : img.shape[1]]
        inner = np.hypot(xx - x, yy - y) < G.id_mm / 2 * 2.9 + 2
        wgt = img[inner].astype(float)
        return np.array([(xx[inner] * wgt).sum() / wgt.sum() - x, (yy[inner] * wgt).sum() / wgt.sum() - y])

    centre = (511.5, 383.5)
    corner = (60.0, 60.0)
    # wrong side up the ring stands tooth_rise higher: seen from the pinhole it moves away from the
    # optical centre by rise * (distance from the axis) / camera height
    expected = G.tooth_rise_mm * (np.array(corner) - np.array(centre)) / 500.0
    shift = hole_centre(*corner, False) - hole_centre(*corner, True)
    assert shift == pytest.approx(expected, abs=0.2)
    assert np.abs(hole_centre(*centre, False) - hole_centre(*centre, True)).max() < 0.1


def test_walls_hide_parts_and_cut_them():
    walls = (50, 12, 30, 0)
    img, truth = random_feeder_scene(3, 20, G, walls_px=walls, n_border_cut=4, debris=5)
    rows, cols = img.shape
    assert np.median(img[:50]) < 80 and np.median(img[60:-20, 40:]) > 180  # dark walls, bright plate
    cut = [w for w in truth.washers if w.border_cut]
    assert len(cut) == 4
    for w in truth.washers:
        left, top, width, height = w.bbox
        assert left >= 30 and top >= 50 and top + height <= rows - 12
        at_edge = left == 30 or top == 50 or left + width == cols or top + height == rows - 12
        assert w.border_cut == at_edge
    for x, y, _ in truth.debris:
        assert x >= 30 and 50 <= y <= rows - 13
    with pytest.raises(ValueError, match="walls_px"):
        render_feeder([], G, px_per_mm=2.9, lighting=Lighting.backlit(), rng=np.random.default_rng(0),
                      walls_px=(400, 400, 0, 0))  # fmt: skip


def test_rotation_follows_the_image_angle_convention():
    # part rotated by +90 deg with its tooth at part angle 0 missing: image angle = part angle + 90,
    # measured from +x towards +y (down the rows)
    pose = WasherPose(512.0, 384.0, 90.0, True, defects=(ToothDefect(0.0, "missing"),))
    img, truth = one_washer(pose, px_per_mm=6.0)
    r_mid = (G.root_d_mm / 2 + 0.5 * G.tooth_length_mm * math.cos(math.radians(G.bend_deg))) * 6.0

    def grey(image_angle_deg):
        a = math.radians(image_angle_deg)
        return int(img[round(384 + r_mid * math.sin(a)), round(512 + r_mid * math.cos(a))])

    assert grey(90) > 150  # part angle 0: the missing tooth, straight below the centre
    assert grey(270) > 150  # part angle 180: a notch
    assert grey(70) < 120 and grey(110) < 120  # part angles 340 and 20: teeth
    assert grey(150) > 150  # part angle 60: a notch (clockwise on screen from the missing tooth)


# -------------------------------------------------------------------------------------- close-up


def closeup_profile(img: np.ndarray, truth, radius_px: float, n: int = 3600) -> np.ndarray:
    """Dark (part) flags around a circle of ``radius_px``; index i = image angle i * 360 / n deg."""
    th = np.arange(n) * 2 * np.pi / n
    mx = (truth.center_xy_px[0] + radius_px * np.cos(th)).astype(np.float32)[None]
    my = (truth.center_xy_px[1] + radius_px * np.sin(th)).astype(np.float32)[None]
    v = cv2.remap(img.astype(np.float32), mx, my, cv2.INTER_LINEAR)[0]
    fixture = np.median(
        cv2.remap(
            img.astype(np.float32),
            mx * 0 + truth.center_xy_px[0],
            my * 0 + truth.center_xy_px[1],
            cv2.INTER_LINEAR,
        )
    )
    return v < 0.75 * fixture


def runs(flags: np.ndarray) -> list[tuple[float, float]]:
    """(centre deg, width deg) of the circular runs of True."""
    n = flags.size
    if flags.all() or not flags.any():
        return []
    start = int(np.argmin(flags))  # begin on a False so no run wraps
    f = np.roll(flags, -start)
    edges = np.flatnonzero(np.diff(np.r_[0, f.astype(np.int8), 0]))
    out = []
    for a, b in zip(edges[::2], edges[1::2], strict=True):
        out.append((((a + b - 1) / 2 + start) % n * 360 / n, (b - a) * 360 / n))
    return out


def mid_radius(truth) -> float:
    return 0.5 * (truth.ring_radius_px + truth.tip_radius_px) + 4


def nearest_run(rs, angle_deg):
    return min(rs, key=lambda r: abs((r[0] - angle_deg + 180) % 360 - 180))


@pytest.fixture(scope="module")
def good_closeup():
    return render_closeup(G, rng=np.random.default_rng(1), rotation_deg=7.0, center_offset_px=(12.0, -9.0))


def test_closeup_tooth_count_and_angles_match_truth(good_closeup):
    img, truth = good_closeup
    rs = runs(closeup_profile(img, truth, mid_radius(truth)))
    assert len(rs) == truth.tooth_count == 15
    for tooth in truth.teeth:
        c, w = nearest_run(rs, tooth["angle_deg"])
        assert abs((c - tooth["angle_deg"] + 180) % 360 - 180) < 1.0
        assert w == pytest.approx(tooth["width_deg"], abs=2.5)
    assert truth.notches_deg == pytest.approx((67.0, 187.0, 307.0))


def test_closeup_notches_are_flat_and_toothless(good_closeup):
    img, truth = good_closeup
    ring_edge = [
        r for r in runs(closeup_profile(img, truth, truth.ring_radius_px - 2)) if r[1] > 2
    ]  # not noise
    # just inside the ring edge the outline is continuous except where a notch cuts it flat
    gaps = [((c + w / 2) % 360) for c, w in ring_edge]
    assert len(ring_edge) == 3
    for n_deg in truth.notches_deg:
        assert min(abs((g_ - n_deg + 180) % 360 - 180) for g_ in gaps) < 15


DEFECT_AT = 40.0  # a toothed position; truth and image angles are part angle + rotation


@pytest.mark.parametrize("kind", ["missing", "short", "narrow", "wide", "bent", "extra"])
def test_each_defect_changes_the_silhouette_as_expected(kind, good_closeup):
    good_img, good = good_closeup
    pos = 60.0 if kind == "extra" else DEFECT_AT
    defect = ToothDefect(pos, kind)
    img, truth = render_closeup(
        G, defects=(defect,), rng=np.random.default_rng(1), rotation_deg=7.0, center_offset_px=(12.0, -9.0)
    )
    angle = pos + 7.0
    r_mid = mid_radius(truth)
    before, after = runs(closeup_profile(good_img, good, r_mid)), runs(closeup_profile(img, truth, r_mid))
    assert truth.defects == (defect,)
    if kind == "missing":
        assert len(after) == 14 and truth.tooth_count == 14
        assert min(abs((c - angle + 180) % 360 - 180) for c, _ in after) > 12
    elif kind == "extra":
        assert len(after) == 16 and truth.tooth_count == 16
        assert min(abs((c - angle + 180) % 360 - 180) for c, _ in after) < 1.5
        assert len(truth.notches_deg) == 2
    elif kind == "short":
        # the tip of the short tooth is inside the others' tip circle
        r_tip = truth.tip_radius_px - 6
        tips = runs(closeup_profile(img, truth, r_tip))
        assert len(tips) == 14 and min(abs((c - angle + 180) % 360 - 180) for c, _ in tips) > 12
    elif kind in ("narrow", "wide"):
        w_good = nearest_run(before, angle)[1]
        w_bad = nearest_run(after, angle)[1]
        assert (w_bad < 0.8 * w_good) if kind == "narrow" else (w_bad > 1.2 * w_good)
        assert len(after) == 15
    elif kind == "bent":
        c_good = nearest_run(before, angle)[0]
        c_bad = nearest_run(after, angle)[0]
        tooth = next(t for t in truth.teeth if t["defect"] == "bent")
        assert (c_bad - c_good + 180) % 360 - 180 > 1.0  # skewed towards increasing angle
        assert abs((c_bad - tooth["angle_deg"] + 180) % 360 - 180) < 1.0


def test_closeup_teeth_are_grey_with_darker_rims_on_a_bright_fixture(good_closeup):
    img, truth = good_closeup
    th = np.radians(truth.teeth[0]["angle_deg"])
    cx, cy = truth.center_xy_px
    # along the tooth centre line: dark ring, grey tooth, darker rim at the tip, bright fixture
    prof = [float(img[round(cy + r * math.sin(th)), round(cx + r * math.cos(th))]) for r in range(230, 320)]
    ring = np.mean(prof[0:15])
    tooth_mid = np.mean(prof[int(mid_radius(truth)) - 230 - 3 : int(mid_radius(truth)) - 230 + 3])
    fixture = np.mean(prof[-10:])
    tip = int(truth.tip_radius_px) - 230
    rim = min(prof[tip - 6 : tip])
    assert ring < tooth_mid < fixture
    assert rim < tooth_mid - 5


# ------------------------------------------------------------------------------------- bad input


def test_bad_input_is_rejected_with_a_clear_message():
    with pytest.raises(ValueError, match="kind"):
        ToothDefect(40.0, "crooked")
    with pytest.raises(ValueError, match="notch"):
        render_closeup(
            G, defects=(ToothDefect(40.0, "extra"),), rng=np.random.default_rng(0), size_rc=(64, 64)
        )
    with pytest.raises(ValueError, match="notch"):
        render_closeup(
            G, defects=(ToothDefect(180.0, "short"),), rng=np.random.default_rng(0), size_rc=(64, 64)
        )
    with pytest.raises(ValueError, match="tooth_count"):
        dataclasses.replace(G, tooth_count=18)
    with pytest.raises(ValueError, match="od_mm"):
        dataclasses.replace(G, od_mm=20.0)
    with pytest.raises(ValueError, match="cannot place"):
        random_feeder_scene(0, 400, G)
    with pytest.raises(ValueError, match="lamp"):
        dataclasses.replace(Lighting.backlit(), lamp_xyz_mm=(0.0, 0.0, -5.0))


# ------------------------------------------------------------------------------------ real images


@pytest.mark.real_data
def test_grey_levels_resemble_the_real_feeder_images():
    pairs = [("feeder/pyadept_test.png", Lighting.frontlit_grey(), (1024, 768), 2.7),
             ("feeder/VisionDemo_sw_on_feeder.png", Lighting.backlit(), (768, 1024), 2.9)]  # fmt: skip
    for name, light, size, ppm in pairs:
        path = REAL / name
        if not path.exists():
            pytest.skip(f"real images not found at {REAL}")
        real = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        syn, _ = random_feeder_scene(2, 12, G, lighting=light, size_rc=size, px_per_mm=ppm)
        for img in (real, syn):
            assert img.shape == size
        stats = []
        for img in (real, syn):
            t, b = cv2.threshold(img, 0, 255, cv2.THRESH_BINARY_INV + cv2.THRESH_OTSU)
            n, lab, st, _ = cv2.connectedComponentsWithStats(b)
            keep = [i for i in range(1, n) if 38 <= st[i, 2] <= 66 and 38 <= st[i, 3] <= 66]
            part = np.concatenate([img[lab == i] for i in keep])
            plate = np.median(img[lab == 0])
            stats.append((np.median(part) / plate, len(keep)))
        (real_ratio, _), (syn_ratio, n_syn) = stats
        assert n_syn == 12
        assert syn_ratio == pytest.approx(real_ratio, abs=0.12), name


def _closeup_whole_frame(geometry, rotation_deg, offset, rng):
    """The close-up computed on the whole frame, step by step (shadow, composite, lens, blur, noise): what
    render_closeup's windowed composite must equal."""
    from sim_adapters import render as R

    lighting, metal, px_per_mm, H = R.Lighting.closeup(), R.Metal(), 36.0, 150.0
    rows, cols = 1024, 1360
    specs = R.tooth_specs(geometry, ())
    cy, cx = (rows - 1) / 2.0, (cols - 1) / 2.0
    x_c, y_c = cx + offset[0], cy + offset[1]
    par = np.array([[(x_c - cx) / H, (y_c - cy) / H]])
    z_max = geometry.thickness_mm + geometry.tooth_rise_mm * 1.05
    r_px = (geometry.tip_radius_mm + 0.3) * px_per_mm * H / (H - z_max)
    half = math.ceil(r_px + float(np.hypot(*par[0])) * z_max + 3)
    x0, y0 = math.floor(x_c) - half, math.floor(y_c) - half
    c0, c1, r0, r1 = max(0, x0), min(cols, x0 + 2 * half + 1), max(0, y0), min(rows, y0 + 2 * half + 1)
    base, lamp_lit, lens = R._surface_maps(lighting, (rows, cols), px_per_mm)
    img = (base + lamp_lit).astype(np.float32)
    qx = (np.arange(c0, c1) - x_c).astype(np.float32).reshape(1, 1, -1)
    qy = (np.arange(r0, r1) - y_c).astype(np.float32).reshape(1, -1, 1)
    px = R._rasterise(
        qx, qy, [R._Part(geometry, specs, True)], np.array([rotation_deg]), par, px_per_mm, H, metal
    )
    rr, cc = px.flat // (c1 - c0) + r0, px.flat % (c1 - c0) + c0
    x_mm, y_mm = ((cc - cx) / px_per_mm).astype(np.float32), ((rr - cy) / px_per_mm).astype(np.float32)
    shade = R._shade_metal(px.nx, px.ny, px.nz, x_mm, y_mm, px.z_mm, lighting, H, metal)
    img -= lamp_lit * R._lamp_shadow(rr, cc, px.alpha, x_mm, y_mm, px.z_mm, lighting, px_per_mm, (rows, cols))
    img[rr, cc] = img[rr, cc] * (1.0 - px.alpha) + shade * px.alpha
    return R._finish(img * lens, lighting, rng)


@pytest.mark.parametrize(
    "rotation_deg, offset", [(0.0, (0.0, 0.0)), (13.7, (35.2, -20.5)), (200.1, (-650.0, -500.0))]
)
def test_the_windowed_closeup_equals_the_whole_frame_bit_for_bit(rotation_deg, offset):
    g = render.default_geometry()
    image, _ = render_closeup(
        g, rotation_deg=rotation_deg, center_offset_px=offset, rng=np.random.default_rng(4)
    )
    assert np.array_equal(image, _closeup_whole_frame(g, rotation_deg, offset, np.random.default_rng(4)))


def _feeder_whole_frame(poses, geometry, px_per_mm, lighting, size_rc, rng):
    """The feeder frame with every step on the whole frame (the path walls and debris take): what the
    windowed render of a plain plate must equal."""
    from sim_adapters import render as R

    capture = {}
    windowed = R._feeder_windowed

    def spy(layer, *args):
        capture["layer"] = layer
        return windowed(layer, *args)

    R._feeder_windowed = spy
    try:
        R.render_feeder(
            poses, geometry, px_per_mm=px_per_mm, lighting=lighting, size_rc=size_rc,
            rng=np.random.default_rng(),
        )  # fmt: skip
    finally:
        R._feeder_windowed = windowed
    img, _ = R._feeder_whole_frame(
        capture["layer"], lighting, px_per_mm, size_rc, (0, 0, 0, 0), 0, geometry, None
    )
    return R._finish(img, lighting, rng)


@pytest.mark.parametrize(
    "seed, n, size_rc, px_per_mm, lighting",
    [
        (35, 10, (768, 1024), 2.9, Lighting.backlit()),  # a window's last columns fell out of SIMD lanes
        (7, 30, (701, 1001), 3.2, Lighting.frontlit_grey()),
        (12, 9, (480, 645), 3.2, Lighting.backlit()),
    ],
)
def test_the_windowed_feeder_equals_the_whole_frame_bit_for_bit(seed, n, size_rc, px_per_mm, lighting):
    """Parts cut by the frame's edges, touching pairs, frame widths off the 8-column lanes."""
    _, truth = random_feeder_scene(
        seed, n, G, px_per_mm=px_per_mm, lighting=lighting, n_touching_pairs=2, n_border_cut=3,
        size_rc=size_rc,
    )  # fmt: skip
    poses = [w.pose for w in truth.washers]
    image, _ = render_feeder(
        poses, G, px_per_mm=px_per_mm, lighting=lighting, size_rc=size_rc, rng=np.random.default_rng(seed)
    )
    whole = _feeder_whole_frame(poses, G, px_per_mm, lighting, size_rc, np.random.default_rng(seed))
    assert np.array_equal(image, whole)


def test_a_memoised_closeup_is_the_part_turned_by_its_symmetry_and_a_hit_is_the_same_image():
    assert render.symmetry_deg(G) == 120.0  # notches at 60, 180, 300 deg
    defect = (ToothDefect(60.0, "extra"),)
    kw = dict(px_per_mm=29.5, size_rc=(1024, 1360))
    miss, truth = render_closeup(
        G, defects=defect, rotation_deg=250.0, rng=np.random.default_rng(3), memo=True, **kw
    )
    hit, truth_hit = render_closeup(
        G, defects=defect, rotation_deg=250.0, rng=np.random.default_rng(3), memo=True, **kw
    )
    drawn, _ = render_closeup(
        G, defects=(ToothDefect(300.0, "extra"),), rotation_deg=10.0, rng=np.random.default_rng(3), **kw
    )
    exact, exact_truth = render_closeup(
        G, defects=defect, rotation_deg=250.0, rng=np.random.default_rng(3), **kw
    )
    assert np.array_equal(miss, hit) and truth == truth_hit
    assert np.array_equal(miss, drawn)  # turned back by two symmetry turns, the defect forward as much
    assert truth == exact_truth  # the truth is the pose asked for
    # the same part in the same pose: only the rounding of the turned coordinates differs
    assert np.abs(miss.astype(int) - exact).max() <= 1 and np.mean(miss != exact) < 1e-4


def test_sensor_noise_has_its_sigma_and_differs_between_frames():
    lighting = Lighting.closeup()
    flat = np.full((1024, 1360), 100.0, np.float32)
    a = render._to_mono8(flat, lighting, np.random.default_rng(1)).astype(float) - 100
    b = render._to_mono8(flat, lighting, np.random.default_rng(2)).astype(float) - 100
    assert a.std() == pytest.approx(lighting.noise_sigma, rel=0.05) and abs(a.mean()) < 0.05
    assert abs(np.corrcoef(a.ravel(), b.ravel())[0, 1]) < 0.01  # unrelated frames, pixel for pixel


def test_training_scenes_of_a_large_washer_hold_as_many_as_fit_apart():
    """60 washers of 26 mm do not fit apart on a 1024x768 frame at 3.2 px/mm (random placement jams): the
    training scenes take as many as fit with room to spare, and a 20 mm washer keeps its 60."""
    from cell.training import SCENE_WASHERS, synthetic_scenes
    from sim_adapters.render import washers_that_fit

    big, small = WasherGeometry.kartridge(26.0), WasherGeometry.kartridge(20.0)
    assert washers_that_fit(small, 3.2, (768, 1024)) >= SCENE_WASHERS
    n = washers_that_fit(big, 3.2, (768, 1024))
    assert 20 <= n < SCENE_WASHERS
    images, truths, _ = synthetic_scenes(2, 3, geometry=big, px_per_mm=3.2, lighting="backlit")
    assert [len(t.washers) for t in truths] == [n, n] and images[0].shape == (768, 1024)
