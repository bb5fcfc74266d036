"""The compiled loops (vision/_kernels.c) at the edges of what their callers may pass: arbitrary small masks
and frames against the oracle (tests/vision_reference.py, OpenCV), thresholds outside the grey levels, sizes
whose products leave the integer types. The cases that used to crash run in a child process, so a
regression fails its test instead of killing the run."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import cv2
import numpy as np
import pytest
import vision_reference as ref
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from vision_tolerance import TOL_PX

import vision.identify as vi
from vision import kernels
from vision.components import component_table

PROPERTY = settings(
    max_examples=300, derandomize=True, deadline=None, suppress_health_check=[HealthCheck.too_slow]
)


def _same_table(mask: np.ndarray) -> None:
    fast, slow = component_table(mask), ref.component_table_reference(mask)
    assert np.array_equal(fast, slow), (mask, fast, slow)


@PROPERTY
@given(
    st.integers(1, 9).flatmap(
        lambda h: st.integers(1, 37).flatmap(
            lambda w: arrays(np.uint8, (h, w), elements=st.sampled_from([0, 0, 1, 255, 7]))
        )
    )
)
def test_the_component_table_equals_opencv_on_arbitrary_small_masks(mask):
    _same_table(mask)


def test_components_are_numbered_by_their_first_2x2_block_not_their_first_pixel():
    """OpenCV's block labellers number a component by its first 2x2 block in block raster order: one whose
    first pixel lies in the second row of a block can come before one that starts in the first row."""
    m = np.zeros((4, 7), np.uint8)
    m[0, 4] = 1  # first pixel in raster order, block (0, 2)
    m[1, 0] = 1  # second row of block (0, 0): label 1
    m[1, 2] = m[3, 6] = m[2, 6] = 1  # block (0, 1); an odd last column's block (1, 3)
    _same_table(m)
    assert component_table(m)["left"].tolist() == [0, 2, 4, 6]
    # odd heights and widths, a component starting in the one-row last block row
    for h, w in ((1, 1), (3, 1), (1, 5), (5, 3), (3, 5)):
        for m in (np.ones((h, w), np.uint8), (np.indices((h, w)).sum(0) % 2).astype(np.uint8)):
            _same_table(m)
    m = np.zeros((5, 5), np.uint8)
    m[4, 0] = m[3, 4] = 1
    _same_table(m)


def test_the_component_table_of_masks_with_the_most_runs():
    """Every other column set (one run per pixel pair) and a checkerboard (diagonal chains): the run array
    grows far beyond its first guess."""
    stripes = np.zeros((600, 301), np.uint8)
    stripes[:, ::2] = 1
    _same_table(stripes)
    _same_table((np.indices((400, 401)).sum(0) % 2).astype(np.uint8))
    dots = np.zeros((801, 9), np.uint8)
    dots[::2, ::2] = 255
    _same_table(dots)


def test_a_mask_of_another_dtype_is_foreground_where_it_is_non_zero():
    """The mask was cast to uint8, which turned 256 and 0.5 into background."""
    mask = np.array([[256, 0, 1, 0], [0, 0, 0, 0], [-512, 0, 0, 3]], np.int16)
    expect = ref.component_table_reference((mask != 0).astype(np.uint8))
    assert len(expect) == 4
    for m in (mask, mask.astype(np.float64) / 1024, mask.astype(np.int64).T.copy().T):
        assert np.array_equal(component_table(m), ref.component_table_reference((m != 0).astype(np.uint8)))
    assert np.array_equal(component_table(mask != 0), expect)


def test_block_means_refuse_what_opencvs_area_downscale_refuses():
    """An int8 image was read as bytes (-1 as 255); cv2.resize has no area path for it."""
    img = np.full((8, 8), -1, np.int8)
    with pytest.raises(cv2.error):
        ref.flatten_downscale_reference(img)
    with pytest.raises(ValueError, match="uint8"):
        vi._block_mean4(img)


def test_block_means_take_the_smallest_image_round_half_to_even_and_refuse_sizes_one_off():
    img = np.zeros((4, 8), np.uint8)
    img[:2, :4] = 1  # sum 8: a mean of 0.5, to 0
    img[:2, 4:] = 3  # sum 24: 1.5, to 2
    out = np.empty(2, np.uint8)
    kernels.block_mean4(img, 4, 8, out)
    assert out.tolist() == [0, 2] == cv2.resize(img, (2, 1), interpolation=cv2.INTER_AREA).ravel().tolist()
    img = np.full((4, 4), 255, np.uint8)
    img[0, :3] = (5, 5, 6)  # a mean of 208.1875: 208, as OpenCV gives
    out[1] = 77
    kernels.block_mean4(img, 4, 4, out[:1])
    assert out[0] == cv2.resize(img, (1, 1), interpolation=cv2.INTER_AREA)[0, 0]
    assert out[1] == 77  # nothing written past the output
    kernels.block_mean4(np.full((4, 4), 255, np.uint8), 4, 4, out[:1])
    assert out[0] == 255
    for h, w, src, dst in ((3, 4, 12, 1), (4, 3, 12, 1), (8, 6, 48, 2), (6, 8, 48, 2), (0, 4, 0, 0),
                           (4, 8, 31, 2), (4, 8, 33, 2), (4, 8, 32, 1), (4, 8, 32, 3)):  # fmt: skip
        with pytest.raises(ValueError, match="block_mean4"):
            kernels.block_mean4(np.zeros(src, np.uint8), h, w, np.empty(dst, np.uint8))


def test_polar_maps_take_empty_and_exact_outputs_and_refuse_a_float_more_or_less():
    f3, f2 = np.ones(3, np.float32), np.ones(2, np.float32)
    none = np.empty(0, np.float32)
    kernels.polar_maps(none, none, none, f3, f2, f2, True, np.empty(0, np.float32))  # no discs
    kernels.polar_maps(f3, f3, f3, none, f2, f2, False, np.empty(0, np.float32))  # no samples
    one = np.ones(1, np.float32)
    kernels.polar_maps(f3, f3, f3, f3, one, one, True, np.empty(2 * 3 * 3, np.float32))  # a single ray
    out = np.full(2 * 3 * 3 * 2, np.nan, np.float32)
    kernels.polar_maps(f3, f3, f3 * 2, f3, f2, f2 * 0, True, out)
    assert out[:18].tolist() == [3.0] * 18 and out[18:].tolist() == [1.0] * 18  # x = 1 + 1 * 2, y = 1 + 0
    for args in (
        (none, none, none, f3, f2, f2, np.empty(1, np.float32)),
        (f3, f3, f3, f3, f2, f2, np.empty(2 * 3 * 3 * 2 + 1, np.float32)),
        (f3, f3, f3, f3, f2, f2, np.empty(2 * 3 * 3 * 2 - 1, np.float32)),
        (f3, f3, f3, f3, f2, f2, np.empty(2 * 3 * 3 * 3, np.float32)),
        (f3, f2, f3, f3, f2, f2, np.empty(36, np.float32)),
        (f2, f3, f3, f3, f2, f2, np.empty(36, np.float32)),
        (f3, f3, f3, f3, f2, f3, np.empty(36, np.float32)),
        (b"\0" * 13, b"\0" * 13, b"\0" * 13, f3, f2, f2, np.empty(36, np.float32)),
        (f3, f3, f3, b"\0" * 13, f2, f2, np.empty(36, np.float32)),
        (f3, f3, f3, f3, b"\0" * 9, b"\0" * 9, np.empty(36, np.float32)),
        (f3, f3, f3, f3, f2, f2, bytearray(145)),
    ):
        with pytest.raises(ValueError, match="polar_maps: buffer sizes do not match"):
            kernels.polar_maps(*args[:6], True, args[6])


def _run_isolated(code: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True, timeout=120
    )


def test_sizes_whose_byte_count_overflows_are_refused_not_written_past():
    """polar_maps checked the output's size as 2 * n * P * A * 4 in Py_ssize_t: with n = P = 2**20 and
    A = 2**21 the product wraps to 0, an empty output passed the check and the loops wrote 2**63 floats
    past it. A mask row of 2**31 - 1 bytes: the 16-byte scan's bound x + 16 <= w overflowed int and read
    past the row. Each is now refused or scanned within bounds."""
    done = _run_isolated(
        """
        import numpy as np
        from vision import kernels
        from vision.components import component_table
        a, c = np.zeros(2**20, np.float32), np.zeros(2**21, np.float32)
        try:
            kernels.polar_maps(a, a, a, a, c, c, True, np.empty(0, np.float32))
        except ValueError as exc:
            print("refused:", exc)
        m = np.zeros((1, 2**31 - 1), np.uint8)  # zero pages: no memory is touched but the last one
        m[0, -3:-1] = 1
        print("table:", component_table(m).tolist())
        """
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert "refused: polar_maps: buffer sizes do not match" in done.stdout
    # one run at the last columns; its centroid's column sum x0 + x1 no longer overflows int32 either
    assert f"table: [(2147483644, 0, 2, 1, 2, {2**31 - 3.5}, 0.0)]" in done.stdout


def test_a_mask_with_more_pixels_than_an_int32_area_holds_is_refused():
    """The table's area is int32 (OpenCV's CV_32S): a 46341 x 46341 foreground has 2147488281 pixels and
    came out with area -2147479015. Masks of more than 2**31 - 1 pixels are refused before any is read
    (this one is zero pages only)."""
    with pytest.raises(ValueError, match="more than 2147483647 pixels"):
        component_table(np.zeros((46341, 46341), np.uint8))


# --- the centre fit ---------------------------------------------------------------------------------------


def _rings(rng: np.random.Generator, h: int, w: int, n: int, contrast: int, noise: float):
    """A frame of blurred dark rings with bright holes around (n,) centres near the image, and their
    initial estimates (centre off by a few pixels, radius off by up to 20 %)."""
    plate = int(rng.integers(90, 256))
    img = np.full((h, w), plate, np.uint8)
    centres, radii = [], []
    for _ in range(n):
        c = rng.uniform(-8, [w + 8, h + 8])
        r = rng.uniform(3, 25)
        ring = int(np.clip(plate - contrast, 0, 255))
        cv2.circle(img, (int(c[0]), int(c[1])), int(r), ring, -1)
        cv2.circle(img, (int(c[0]), int(c[1])), int(r * rng.uniform(0.3, 0.7)), plate, -1)
        centres.append(c + rng.normal(0, 2, 2))
        radii.append(r * rng.uniform(0.8, 1.2))
    img = cv2.GaussianBlur(img, (5, 5), 0)
    if noise:
        img = np.clip(img + rng.normal(0, noise, img.shape), 0, 255).astype(np.uint8)
    return img, np.array(centres).reshape(-1, 2), np.array(radii)


def _assert_fit_close(img, threshold, centres, radii):
    c_f, r_f, h_f, ok_f = vi._fit_circles(img, threshold, centres, radii)
    c_s, r_s, h_s, ok_s = ref.fit_circles_reference(img, threshold, centres, radii)
    assert np.array_equal(ok_f, ok_s) and np.array_equal(np.isnan(h_f), np.isnan(h_s))
    with np.errstate(invalid="ignore"):
        for a, b in ((c_f, c_s), (r_f, r_s), (h_f, h_s)):
            same = (a == b) | (np.isnan(a) & np.isnan(b)) | (np.abs(a - b) <= TOL_PX)
            assert same.all(), (a, b)
    return ok_f, h_f


FRAMES = dict(
    seed=st.integers(0, 2**32 - 1),
    h=st.integers(1, 90),
    w=st.integers(1, 90),
    n=st.integers(1, 6),
    contrast=st.sampled_from([5, 15, 60, 120, 255]),
    noise=st.sampled_from([0.0, 0.0, 8.0, 30.0]),
)


@PROPERTY
@given(**FRAMES, threshold=st.one_of(st.floats(0, 255), st.integers(0, 255).map(float)))
def test_the_centre_fit_equals_the_reference_on_random_frames(seed, h, w, n, contrast, noise, threshold):
    img, centres, radii = _rings(np.random.default_rng(seed), h, w, n, contrast, noise)
    _assert_fit_close(img, threshold, centres, radii)


@settings(PROPERTY, max_examples=40)
@given(
    **{**FRAMES, "h": st.integers(20, 90), "w": st.integers(20, 90), "contrast": st.sampled_from([15, 255])},
    threshold=st.one_of(
        st.floats(-1e6, -1e-6),
        st.floats(255.5, 1e6),
        st.sampled_from([float("nan"), float("inf"), float("-inf"), 65636.0]),
    ),
)
def test_the_centre_fit_equals_the_reference_for_thresholds_outside_the_grey_levels(
    seed, h, w, n, contrast, noise, threshold
):
    img, centres, radii = _rings(np.random.default_rng(seed), h, w, n, contrast, noise)
    _assert_fit_close(img, threshold, centres, radii)


def test_a_threshold_outside_the_grey_levels_marks_what_the_reference_marks():
    """A sample is dark where it is <= the threshold. The loops compare whole grey levels with the
    threshold's floor: that was clamped to 0 (a negative threshold made black samples dark), left NaN to
    an undefined conversion, and the half level, taken as int16, wrapped 65636 to 100."""
    rng = np.random.default_rng(11)
    img, centres, radii = _rings(rng, 80, 90, 5, 250, 0.0)  # rings at grey 0
    for threshold in (-3.0, -0.5, float("nan"), float("-inf")):
        ok, _ = _assert_fit_close(img, threshold, centres, radii)
        assert not ok.any()  # nothing is at or below it
    # a grey washer (hole - ring <= 20): the half level is the frame's threshold, far above 255
    grey, centres, radii = _rings(rng, 80, 90, 5, 15, 0.0)
    for threshold in (65536.0 + 100.0, 1e5, float("inf")):
        _assert_fit_close(grey, threshold, centres, radii)


def test_a_sample_exactly_at_the_threshold_or_at_the_top_grey_level_is_at_or_below_it():
    """Grey washers (ring 250 on a plate and holes of 255, no blur): the half level is the frame's threshold,
    and the samples sit exactly on it, or exactly on the top grey level, 255. A threshold of 250 finds both
    edges and the hole; 254.5 still leaves the plate bright; from 255 up every sample is dark, nothing fits."""
    img = np.full((160, 180), 255, np.uint8)
    discs = ((44, 42, 26), (124, 80, 30), (60, 120, 22))
    for x, y, r in discs:
        cv2.circle(img, (x, y), r, 250, -1)
        cv2.circle(img, (x, y), r // 2, 255, -1)
    centres = np.array([(x + 1.5, y - 1.0) for x, y, _ in discs])
    radii = np.array([r * 1.1 for *_, r in discs])
    for threshold in (250.0, 250.5, 254.0, 254.5):
        ok, hole = _assert_fit_close(img, threshold, centres, radii)
        assert ok.all() and not np.isnan(hole).any(), threshold
    for threshold in (255.0, 255.5, 300.0):
        ok, _ = _assert_fit_close(img, threshold, centres, radii)
        assert not ok.any(), threshold
    ok, _ = _assert_fit_close(img, 249.5, centres, radii)  # the rings are bright now
    assert not ok.any()


def test_the_centre_fit_takes_the_radii_the_reference_takes():
    """float32 estimates (r_scan in float32, 4 bytes per washer) and an infinite one (its scan clipped to
    400 samples) ran in the reference and failed the fast path."""
    img, centres, radii = _rings(np.random.default_rng(4), 90, 90, 5, 120, 0.0)
    _assert_fit_close(img, 100.0, centres, radii.astype(np.float32))
    _assert_fit_close(img, 100.0, centres.astype(np.float32), radii.astype(np.float32))
    inf = radii.copy()
    inf[2] = np.inf
    with np.errstate(invalid="ignore", over="ignore"):
        _assert_fit_close(img, 100.0, centres, inf)
    with pytest.raises(ValueError, match="uint8"):
        vi._fit_circles(img.astype(np.float32), 100.0, centres, radii)


def test_the_fit_refuses_more_samples_than_its_int16_indices_hold_before_sizing_anything():
    """n_samp was checked after the buffer sizes, whose product n_samp * n_rays * n could overflow."""
    big = 2**31 - 1
    one, out = np.zeros(1), np.empty(4)
    args = [b"", big, 256, big, one, 100, 100, one, one, one, one, one, 100.0, out, np.empty(1, np.uint8)]
    with pytest.raises(ValueError, match="bad shape"):
        kernels.fit_concentric(*args)


def test_a_checkout_whose_extension_was_never_built_says_how_to_build_it():
    """Without the compiled module the vision's import fails with the one line naming what to run, not a
    bare "cannot import name" from deep inside identify."""
    code = (
        "import sys\n"
        "sys.modules['vision._kernels'] = None  # as if setup.py never compiled vision/_kernels.c\n"
        "try:\n"
        "    import vision.identify\n"
        "except ImportError as exc:\n"
        "    print(exc)\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr[-2000:]
    assert "vision/_kernels.c is not compiled" in done.stdout and "scripts/setup.sh" in done.stdout


# ------------------------------------------------------------------------------------- line morphology

LINE_OPS = st.lists(
    st.tuples(st.integers(1, 9), st.integers(0, 1), st.booleans()), min_size=0, max_size=5
).map(tuple)


@PROPERTY
@given(
    st.integers(1, 12).flatmap(lambda h: st.integers(1, 40).flatmap(lambda w: arrays(np.bool_, (h, w)))),
    LINE_OPS,
)
def test_the_compiled_line_morphology_equals_the_shifted_array_operations(mask, ops):
    from vision.teeth import _lines, _window

    slow = mask
    for k, axis, is_max in ops:
        slow = _window(slow, k, axis, np.maximum if is_max else np.minimum)
    assert np.array_equal(_lines(mask, ops), slow), (mask, ops)


def test_the_line_morphology_refuses_a_size_that_is_not_its_buffers_and_a_bad_op():
    src = np.zeros((4, 5), np.uint8)
    with pytest.raises(ValueError, match="line_morph"):
        kernels.line_morph(src, 4, 6, ((3, 0, 1),), np.zeros((4, 5), np.uint8))
    with pytest.raises(ValueError, match="line_morph"):
        kernels.line_morph(src, 4, 5, ((3, 2, 1),), np.zeros((4, 5), np.uint8))
    with pytest.raises(ValueError, match="line_morph"):
        kernels.line_morph(src, 4, 5, ((0, 0, 1),), np.zeros((4, 5), np.uint8))
