"""The faster vision code paths (issue 9, speed) against the versions they replaced (tests/vision_reference.py)
on rendered feeder frames and close-ups and on the real images: the same bits where a path computes the same
arithmetic in another way; the same decisions and numbers within tests/vision_tolerance.py where it sums in
another order or fits in another precision."""

from __future__ import annotations

import math

import numpy as np
import pytest
import vision_reference as ref
from real_data import REAL
from test_teeth import nominal_for
from vision_tolerance import TOL_PX, identification_differences, inspection_differences

import vision.identify as vi
import vision.teeth as vt
from sim_adapters.render import random_feeder_scene, render_closeup
from sim_adapters.washer_model import ToothDefect, WasherGeometry
from vision import kernels
from vision.components import TABLE_DTYPE, component_table
from vision.imageio import read_gray
from vision.polar import PolarParams, unwrap_rays, unwrap_stack

CLOSEUP = REAL / "closeup" / "VisionDemo_sw_closeup.png"

FRAMES = [  # (od mm, px/mm, washers, seed, clearance mm): dense, sparse, other sizes, a gripper annulus
    (16.4, 2.9, 120, 0, 0.0),
    (16.4, 2.9, 150, 3, 2.0),
    (20.0, 3.5, 40, 2, 2.0),
    (26.0, 2.5, 30, 4, 0.0),
]


def _same(a, b) -> bool:
    if isinstance(a, float) and isinstance(b, float):
        return a == b or (math.isnan(a) and math.isnan(b))
    if isinstance(a, (tuple, list)) and isinstance(b, (tuple, list)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    return a == b


def _identify_both(frame, params, monkeypatch):
    fast = vi.identify(frame, params)
    with monkeypatch.context() as m:
        m.setattr(vi, "_fit_circles", ref.fit_circles_reference)
        m.setattr(vi, "_block_mean4", ref.flatten_downscale_reference)
        m.setattr(vi, "component_table", ref.component_table_reference)
        slow = vi.identify(frame, params)
    return fast, slow


@pytest.mark.parametrize("od_mm, px_per_mm, n, seed, clearance_mm", FRAMES)
def test_identify_is_close_to_the_reference_on_rendered_frames(
    monkeypatch, od_mm, px_per_mm, n, seed, clearance_mm
):
    """The centre fit is not the same bits as the reference (distances as the square root of the sum of
    squares, not hypot): the same components, washers and decisions, centres and radii within
    vision_tolerance's limits."""
    geometry = WasherGeometry.kartridge(od_mm)
    params = vi.IdentifyParams.from_mm(geometry.od_mm, px_per_mm, 0.2, clearance_mm=clearance_mm)
    frame, _ = random_feeder_scene(seed, n, geometry, px_per_mm=px_per_mm)
    fast, slow = _identify_both(frame, params, monkeypatch)
    assert len(fast.washers) >= n // 2
    assert fast.threshold == slow.threshold and fast.n_components == slow.n_components
    assert np.array_equal(fast.table, slow.table)
    assert identification_differences(fast, slow) == []
    # the hole radius is found for most washers: the comparison covers it, not only NaNs
    assert np.isfinite([w.hole_radius_px for w in fast.washers]).mean() > 0.5


@pytest.mark.parametrize("name", ["VisionDemo_sw_on_feeder.png", "pyadept_test.png"])
def test_identify_is_close_to_the_reference_on_the_real_feeder_images(monkeypatch, name):
    path = REAL / "feeder" / name
    if not path.exists():
        pytest.skip(f"real data not available at {path}")
    fast, slow = _identify_both(read_gray(path), vi.IdentifyParams(size_px=(35, 55)), monkeypatch)
    assert len(fast.washers) > 0
    assert np.array_equal(fast.table, slow.table)
    assert identification_differences(fast, slow) == []


def test_the_centre_fit_is_close_to_the_reference_also_at_the_image_border():
    geometry = WasherGeometry.kartridge(16.4)
    frame, _ = random_feeder_scene(7, 80, geometry, px_per_mm=2.9)
    rng = np.random.default_rng(7)
    # centres near and on the border, some rays leaving the image
    centres = np.column_stack(
        [rng.uniform(-5, frame.shape[1] + 5, 200), rng.uniform(-5, frame.shape[0] + 5, 200)]
    )
    radii = rng.uniform(15, 30, 200)
    c_f, r_f, h_f, ok_f = vi._fit_circles(frame, 120.0, centres, radii)
    c_s, r_s, h_s, ok_s = ref.fit_circles_reference(frame, 120.0, centres, radii)
    assert np.array_equal(ok_f, ok_s) and np.array_equal(np.isnan(h_f), np.isnan(h_s))
    assert np.abs(c_f - c_s).max() <= TOL_PX and np.abs(r_f - r_s).max() <= TOL_PX
    assert np.nanmax(np.abs(h_f - h_s)) <= TOL_PX


def test_radius_major_rays_are_the_samples_of_unwrap_stack():
    img = np.random.default_rng(0).integers(0, 256, (300, 400), dtype=np.uint8)
    centres = np.random.default_rng(1).uniform(20, 280, (50, 2))
    radii = np.random.default_rng(2).uniform(5, 25, 50)
    params = PolarParams(n_angles=32, n_pixels=17, l_ignored_frac=0.3)
    stack, _ = unwrap_stack(img, centres, radii, params)  # (A, n, K) float32 of whole grey levels
    rays = unwrap_rays(img, centres, radii, params)  # (K, A, n) uint8
    assert rays.dtype == np.uint8 and np.array_equal(rays, stack.transpose(2, 0, 1))
    # more discs than one remap row holds: chunked, same samples
    many = np.tile(centres, (25, 1))
    assert np.array_equal(unwrap_rays(img, many, np.tile(radii, 25), params), np.tile(rays, (1, 1, 25)))


@pytest.mark.parametrize("shape", [(768, 1024), (96, 128), (64, 64)])
def test_block_means_equal_opencv_area_downscale(shape):
    rng = np.random.default_rng(shape[0])
    for img in (
        rng.integers(0, 256, shape, dtype=np.uint8),
        np.full(shape, 255, np.uint8),
        np.zeros(shape, np.uint8),
    ):
        assert np.array_equal(vi._block_mean4(img), ref.flatten_downscale_reference(img))


@pytest.mark.parametrize("seed", range(4))
def test_the_component_table_equals_opencvs_statistics(seed):
    """Random masks of every density and shape (runs touching the edges, single pixels, one big blob,
    widths around the 8-byte chunks of the run scan) and mask values other than 255."""
    rng = np.random.default_rng(seed)
    for _ in range(150):
        shape = (int(rng.integers(1, 70)), int(rng.integers(1, 100)))
        mask = (rng.random(shape) < rng.random()).astype(np.uint8) * rng.integers(1, 256, dtype=np.uint8)
        assert np.array_equal(component_table(mask), ref.component_table_reference(mask))
    for mask in (np.zeros((5, 9), np.uint8), np.full((7, 17), 255, np.uint8)):
        assert np.array_equal(component_table(mask), ref.component_table_reference(mask))


@pytest.mark.parametrize("radius_major", [True, False])
def test_polar_maps_are_the_numpy_float32_arithmetic_bit_for_bit(radius_major):
    from vision.polar import _polar_maps

    rng = np.random.default_rng(5)
    for n, params in (
        (1, PolarParams(720, 128, 0.0)),
        (37, PolarParams(64, 12, 0.5)),
        (120, PolarParams(32, 31, 0.3)),
    ):
        cx, cy = rng.uniform(-50, 1100, n), rng.uniform(-50, 800, n)
        radii = rng.uniform(0.5, 300, n)
        fast = _polar_maps(cx, cy, radii, params, radius_major=radius_major)
        slow = ref.polar_maps_reference(cx, cy, radii, params, radius_major=radius_major)
        assert fast.shape == slow.shape and np.array_equal(fast, slow)


def test_the_compiled_loops_refuse_buffers_that_do_not_match_their_shape():
    """The C side reads only what the stated shape allows: a short or mistyped buffer is a ValueError
    naming it, never a read past its end."""
    mask = np.zeros((4, 5), np.uint8)
    with pytest.raises(ValueError, match="20 bytes for a 5 x 5 mask"):
        kernels.component_table(mask, 5, 5)
    with pytest.raises(ValueError, match="expected a non-empty 2-D mask"):
        component_table(np.zeros((0, 3), np.uint8))
    n_samp, n_rays, n = 8, 32, 2
    args = [
        np.zeros((n_samp, n_rays, n), np.uint8),
        n_samp,
        n_rays,
        n,
        np.full((n, 2), 50.0),
        100,
        100,
        np.ones(n),
        np.ones(n),
        np.linspace(0.3, 1, n_samp),
        np.ones(n_rays),
        np.zeros(n_rays),
        100.0,
        np.empty((n, 4)),
        np.empty(n, np.uint8),
    ]
    kernels.fit_concentric(*args)  # the right sizes pass
    for i, name in ((4, "centres"), (7, "r_scan"), (13, "out")):
        bad = list(args)
        bad[i] = np.ones(1)
        with pytest.raises(ValueError, match=name):
            kernels.fit_concentric(*bad)
    bad = list(args)
    bad[2] = 300
    with pytest.raises(ValueError, match="bad shape"):
        kernels.fit_concentric(*bad)
    f32 = np.ones(3, np.float32)
    with pytest.raises(ValueError, match="polar_maps"):
        kernels.polar_maps(f32, f32[:2], f32, f32, f32, f32, True, np.empty(2 * 3 * 3 * 3, np.float32))
    with pytest.raises(ValueError, match="polar_maps"):
        kernels.polar_maps(f32, f32, f32, f32, f32, f32, True, np.empty(5, np.float32))
    with pytest.raises(ValueError, match="need sides divisible by 4"):
        kernels.block_mean4(np.zeros((6, 8), np.uint8), 6, 8, np.empty(2, np.uint8))
    assert TABLE_DTYPE.itemsize == 36  # the packed record vision/_kernels.c writes


def test_median_and_histogram_equal_numpy():
    rng = np.random.default_rng(4)
    for n in (1, 2, 5, 6, 101):
        for a in (rng.normal(size=n), rng.normal(size=n).astype(np.float32), rng.integers(-50, 50, n)):
            assert vt._median(a) == ref.median_reference(a)
        ints = rng.integers(0, 9, n).tolist()
        assert vt._median(ints) == ref.median_reference(ints)
    band = rng.normal(120, 60, (720, 57))
    assert np.array_equal(vt.grey_histogram(band), ref.grey_histogram_reference(band))
    assert math.isnan(vt._median([1.0, float("nan")]))


def _inspect_both(img, params, nominal, monkeypatch):
    fast = vt.inspect_closeup(img, params, nominal)
    with monkeypatch.context() as m:
        m.setattr(vt, "_morph_angle", ref.morph_angle_reference)
        m.setattr(vt, "_fill_enclosed", ref.fill_enclosed_reference)
        m.setattr(vt, "_median", ref.median_reference)
        m.setattr(vt, "grey_histogram", ref.grey_histogram_reference)
        m.setattr(vt, "_measure_teeth", ref.measure_teeth_reference)
        m.setattr(vt, "_components_wrapped", ref.components_wrapped_reference)
        m.setattr(vt, "fit_circle", ref.fit_circle_reference)
        m.setattr(vt, "component_table", ref.component_table_reference)
        slow = vt.inspect_closeup(img, params, nominal)
    return fast, slow


CLOSEUPS = [  # (od mm, rotation deg, seed, defects): plain, another size, a missing and a short tooth
    (16.4, 13.0, 0, ()),
    (20.0, 47.0, 1, ()),
    (16.4, 100.0, 2, ()),
    (16.4, 71.0, 3, (ToothDefect(100.0, "missing"), ToothDefect(220.0, "short"))),
]


@pytest.mark.parametrize("od_mm, rotation_deg, seed, defects", CLOSEUPS)
def test_inspect_is_close_to_the_reference_on_rendered_closeups(
    monkeypatch, od_mm, rotation_deg, seed, defects
):
    """All teeth measured in one array pass (``_measure_teeth``) instead of one tooth at a time: sums in
    another order, so not the same bits; the same decisions and numbers within vision_tolerance's limits."""
    geometry = WasherGeometry.kartridge(od_mm)
    img, _ = render_closeup(
        geometry, defects=defects, px_per_mm=36.0, rotation_deg=rotation_deg, rng=np.random.default_rng(seed)
    )
    params = vt.InspectParams(px_per_mm=36.0)
    fast, slow = _inspect_both(img, params, nominal_for(geometry), monkeypatch)
    assert fast.tooth_count >= 10 and fast.verdict == ("defect" if defects else "ok")
    assert inspection_differences(fast, slow) == []
    assert np.array_equal(fast.view.binary, slow.view.binary) and fast.view.threshold == slow.view.threshold


def test_inspect_is_close_to_the_reference_on_the_real_closeup(monkeypatch):
    if not CLOSEUP.exists():
        pytest.skip(f"real data not available at {CLOSEUP}")
    fast, slow = _inspect_both(read_gray(CLOSEUP), vt.InspectParams(), None, monkeypatch)
    assert fast.tooth_count == 15 and len(fast.notches_deg) == 3
    assert inspection_differences(fast, slow) == []


def test_wrapped_components_equal_the_reference_on_random_masks():
    rng = np.random.default_rng(8)
    for frac in (0.05, 0.3, 0.55):
        mask = rng.random((360, 40)) < frac
        mask[:3, 5:9] = mask[-3:, 6:10] = True  # a component across the seam, one column off
        fast, slow = vt._components_wrapped(mask), ref.components_wrapped_reference(mask)
        assert len(fast) == len(slow) > 0
        for (rf, cf), (rs, cs) in zip(fast, slow, strict=True):
            assert np.array_equal(rf, rs) and np.array_equal(cf, cs)


def test_angle_morphology_equals_opencv_on_random_masks():
    rng = np.random.default_rng(5)
    for k in (3, 5):
        mask = rng.random((360, 40)) < 0.5
        assert np.array_equal(vt._morph_angle(mask, k), ref.morph_angle_reference(mask, k))
        assert np.array_equal(vt._fill_enclosed(mask, k_rows=k), ref.fill_enclosed_reference(mask, k_rows=k))


def test_hypot32_is_numpy_hypot_bit_for_bit():
    from vision.features import hypot32

    rng = np.random.default_rng(6)
    for scale in (1e-30, 1e-3, 1.0, 255.0, 1e30):
        x = (rng.normal(size=200_000) * scale).astype(np.float32)
        y = (rng.normal(size=200_000) * scale).astype(np.float32)
        assert np.array_equal(hypot32(x, y).view(np.int32), np.hypot(x, y).view(np.int32)), scale
    edge = np.array([0.0, -0.0, 3.0, 1e-45, 3.4e38], np.float32)
    assert np.array_equal(hypot32(edge, edge[::-1]).view(np.int32), np.hypot(edge, edge[::-1]).view(np.int32))
