"""Reference versions of vision algorithms that have a faster implementation in the product: the oracle of
tests/test_vision_fast_path.py (the same bits, or within tests/vision_tolerance.py where the fast version sums
in another order). They are the versions the fast ones replaced, kept here verbatim apart from imports and
``np.median`` for the product's private median, and are not used by the product."""

from __future__ import annotations

import math

import cv2
import numpy as np

from vision.identify import _N_RAYS
from vision.polar import PolarParams, unwrap_stack


def flatten_downscale_reference(src: np.ndarray) -> np.ndarray:
    """The background's 4x downscale as flatten_background made it before ``_block_mean4``."""
    h, w = src.shape
    return cv2.resize(src, (max(1, w // 4), max(1, h // 4)), interpolation=cv2.INTER_AREA)


def samples_inside_reference(
    centers: np.ndarray, r_outer: np.ndarray, params: PolarParams, shape: tuple[int, ...]
) -> np.ndarray:
    """Number of samples of each ray (a prefix, the centre being inside) that lie on the image, (n, A).

    A sample at distance ``t`` along the unit ray ``(c, s)`` is inside while ``0 <= x + t c <= w - 1`` and
    the same for y; bilinear sampling reads one pixel right/below, hence ``w - 1``."""
    h, w = shape[:2]
    theta = np.arange(params.n_angles) * (2 * np.pi / params.n_angles)
    cos_t, sin_t = np.cos(theta)[None, :], np.sin(theta)[None, :]
    cx, cy = centers[:, 0:1], centers[:, 1:2]
    with np.errstate(divide="ignore", invalid="ignore"):
        tx = np.where(cos_t > 1e-12, (w - 1 - cx) / cos_t, np.where(cos_t < -1e-12, -cx / cos_t, np.inf))
        ty = np.where(sin_t > 1e-12, (h - 1 - cy) / sin_t, np.where(sin_t < -1e-12, -cy / sin_t, np.inf))
    t_max = np.minimum(tx, ty)  # (n, A) px
    inside_centre = (cx >= 0) & (cy >= 0) & (cx <= w - 1) & (cy <= h - 1)
    l0 = params.l_ignored_frac
    step = (1.0 - l0) / params.n_pixels
    # sample k sits at (l0 + k step) r_outer; a hair of margin keeps float32 maps from rounding outside.
    k = np.floor((t_max / r_outer[:, None] - l0) / step - 1e-4) + 1
    k = np.clip(np.nan_to_num(k, posinf=params.n_pixels), 0, params.n_pixels).astype(np.int64)
    return np.where(inside_centre, k, 0)


def _row_quantile(a: np.ndarray, q: float) -> np.ndarray:
    """Quantile ``q`` of each row ignoring NaN (NaN where a row has none), without a per-row loop."""
    srt = np.sort(a, axis=1)  # NaN sort last
    count = np.isfinite(a).sum(1)
    k = np.clip(np.floor(q * (count - 1)).astype(int), 0, a.shape[1] - 1)
    out = np.take_along_axis(srt, k[:, None], 1)[:, 0]
    return np.where(count > 0, out, np.nan)


def component_table_reference(mask: np.ndarray) -> np.ndarray:
    """The component table as identify made it from OpenCV's own statistics."""
    from vision.components import TABLE_DTYPE

    _, _, stats, centroids = cv2.connectedComponentsWithStatsWithAlgorithm(mask, 8, cv2.CV_32S, cv2.CCL_BBDT)
    table = np.empty(len(stats) - 1, TABLE_DTYPE)
    for i, name in enumerate(("left", "top", "width", "height", "area")):
        table[name] = stats[1:, i]
    table["x_center"] = centroids[1:, 0]
    table["y_center"] = centroids[1:, 1]
    return table


def polar_maps_reference(cx, cy, radii, params: PolarParams, *, radius_major: bool) -> np.ndarray:
    """The polar sampling coordinates as the numpy broadcast computed them before vision/_kernels.c."""
    from vision.polar import _radial_fracs, _unit_rays

    cos_t, sin_t = _unit_rays(params.n_angles)
    frac = _radial_fracs(params.n_pixels, params.l_ignored_frac)
    rad = np.asarray(radii, np.float32)
    c = np.stack([np.asarray(cx, np.float32), np.asarray(cy, np.float32)])  # (2, n)
    if radius_major:  # (2, P, A, n)
        r = frac[:, None] * rad[None, :]
        m = np.multiply(np.stack([cos_t, sin_t])[:, None, :, None], r[None, :, None, :])
        m += c[:, None, None, :]
    else:  # (2, A, n, P)
        r = rad[:, None] * frac[None, :]
        m = np.multiply(np.stack([cos_t, sin_t])[:, :, None, None], r[None, None, :, :])
        m += c[:, None, :, None]
    return m


def median_reference(values) -> float:
    return float(np.median(values))


def grey_histogram_reference(values: np.ndarray) -> np.ndarray:
    v = np.clip(np.asarray(values, dtype=np.float64).ravel(), 0, 255)
    return np.bincount(v.astype(np.int64), minlength=256).astype(np.float64)


def fit_circles_reference(
    gray: np.ndarray, threshold: float, centers: np.ndarray, radii0: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Concentric circle fit on sub-pixel edge points with a local threshold, all washers at once.

    Returns (centers (n, 2), tip radii (n,), hole radii (n,), ok (n,) bool). ``ok`` is False where the
    rays left the image or too few edges were found; those keep the initial estimate. A hole radius is NaN
    where too few rays found the hole edge or its points do not lie on one circle.

    Each washer's hole edge is found at its own half level, the middle between the hole's brightness and
    the ring's. A global threshold puts the crossing wherever the frame's histogram says, which moves the
    edge with the part's own gain (0.8..1.25 between parts); the half-level crossing of a blurred step does
    not move with the contrast, so the hole radius comes out to a few hundredths of a pixel.
    """
    n = len(centers)
    out_c, out_r, out_h, ok = centers.copy(), radii0.copy(), np.full(n, np.nan), np.zeros(n, bool)
    if n == 0:
        return out_c, out_r, out_h, ok
    r_scan = 1.3 * radii0
    step_px = 0.7
    # Rays start at 0.3 r0: debris lying in the hole (closer to the centre than any star washer's hole
    # edge, id/od >= 0.4) would otherwise be taken for the hole edge on every ray.
    start_frac = 0.3
    n_samp = int(np.clip(np.ceil(r_scan.max() * (1 - start_frac) / step_px), 8, 400))
    params = PolarParams(n_angles=_N_RAYS, n_pixels=n_samp, l_ignored_frac=start_frac)
    s, _ = unwrap_stack(gray, centers, r_scan, params)  # (A, n, K), contiguous: every pass below is too
    frac = params.l_ignored_frac + np.arange(n_samp) * ((1.0 - params.l_ignored_frac) / n_samp)
    # Rays of a washer near the edge leave the image: only the samples inside (a prefix of each ray,
    # since the centre is inside) may give an edge, so the fit uses the rays that stay on the image.
    k_inside = np.full((_N_RAYS, n), n_samp, np.int64)  # (A, n)
    h, w = gray.shape[:2]
    near = (
        (centers[:, 0] < r_scan)
        | (centers[:, 1] < r_scan)
        | (centers[:, 0] > w - 1 - r_scan)
        | (centers[:, 1] > h - 1 - r_scan)
    )  # only these can have rays leaving the image
    if near.any():
        k_inside[:, near] = samples_inside_reference(centers[near], r_scan[near], params, gray.shape).T
    # Local levels: the hole (first samples, inside any star washer's hole) and the ring (darkest sample
    # of each ray); medians over the rays shrug off a speck or a tooth on a few of them. (A running
    # minimum over the short radial axis is several times faster than a reduction along it.)
    ray_min = s[:, :, 0].copy()
    for k in range(1, n_samp):
        np.minimum(ray_min, s[:, :, k], out=ray_min)
    mid = _N_RAYS // 2
    ring = np.partition(ray_min, mid, axis=0)[mid]
    hole = np.partition(s[:, :, 0], mid, axis=0)[mid]
    # Too little contrast for a half level (a grey, very reflective washer): the frame's threshold.
    t_half = np.where(hole - ring > 20, 0.5 * (hole + ring), threshold).astype(np.float32)
    # The centre fit keeps the frame's threshold (on the flattened image the plate is at FLAT_LEVEL
    # everywhere, so it is already local to the plate); the half level gives the hole radius.
    t_in = np.full(n, threshold, np.float32)
    # The outer edge runs over the teeth, whose grey level is the orientation cue: the frame's threshold.
    t_out = t_in
    kk = np.arange(n_samp, dtype=np.int16)
    flat = s.reshape(-1, n_samp)  # one row per ray
    rows = np.arange(flat.shape[0])
    dark_in = s <= t_in[None, :, None]
    # argmax of a boolean row is its first True, or 0 when there is none: the sample itself tells which.
    first_dark = dark_in.argmax(axis=2)  # (A, n)
    any_in = dark_in.reshape(-1, n_samp)[rows, first_dark.ravel()].reshape(first_dark.shape)
    after = (s > t_out[None, :, None]) & (kk[None, None, :] > first_dark.astype(np.int16)[:, :, None])
    first_bright_after = after.argmax(axis=2)
    any_after = after.reshape(-1, n_samp)[rows, first_bright_after.ravel()].reshape(first_dark.shape)
    first_dark = np.where(any_in & (first_dark < k_inside), first_dark, -1)
    first_bright_after = np.where(
        any_in & any_after & (first_bright_after < k_inside), first_bright_after, -1
    )

    def crossing(k_hi: np.ndarray, thr: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Sub-pixel radius (in units of r_scan) where a ray crosses ``thr`` between samples k_hi-1, k_hi."""
        good = k_hi >= 1
        k1 = np.clip(k_hi, 1, n_samp - 1).ravel()
        v1 = flat[rows, k1].reshape(k_hi.shape)
        v0 = flat[rows, k1 - 1].reshape(k_hi.shape)
        denom = v1 - v0
        t = np.where(np.abs(denom) > 1e-6, (thr[None, :] - v0) / np.where(denom == 0, 1, denom), 0.5)
        t = np.clip(t, 0.0, 1.0)
        return (frac[k1.reshape(k_hi.shape) - 1] + t * (frac[1] - frac[0])) * r_scan[None, :], good

    r_in, g_in = crossing(first_dark, t_in)  # bright hole -> dark ring, (A, n) px
    dark_half = s <= t_half[None, :, None]
    k_half = dark_half.argmax(axis=2)
    ok_half = dark_half.reshape(-1, n_samp)[rows, k_half.ravel()].reshape(k_half.shape) & (k_half < k_inside)
    r_half, g_half = crossing(np.where(ok_half, k_half, -1), t_half)
    r_out, g_out = crossing(first_bright_after, t_out)  # dark ring -> bright surface
    theta = np.arange(_N_RAYS) * (2 * np.pi / _N_RAYS)
    cos_t, sin_t = np.cos(theta)[:, None], np.sin(theta)[:, None]
    # Points relative to the initial centre keep the normal equations well conditioned. Rows: rays of
    # the hole edge, then of the outer edge; columns: washers.
    x = np.concatenate([r_in * cos_t, r_out * cos_t], 0)  # (2A, n)
    y = np.concatenate([r_in * sin_t, r_out * sin_t], 0)
    is_in = np.zeros((2 * _N_RAYS, 1))
    is_in[:_N_RAYS] = 1.0
    # The hole edge is a clean circle, the outer edge zig-zags over the teeth: trust the hole more.
    base = np.concatenate([g_in * 1.0, g_out * 0.3], 0)
    w = base
    b = x * x + y * y
    sol = np.zeros((n, 4))
    rad = np.zeros((n, 2))
    resid = np.zeros_like(x)
    for _ in range(2):
        # Normal equations of  2x cx + 2y cy + c_in [hole] + c_out [outer] = x^2 + y^2, built from sums.
        wx, wy, wi, wo = w * x, w * y, w * is_in, w * (1 - is_in)
        ata = np.empty((n, 4, 4))
        ata[:, 0, 0] = 4 * (wx * x).sum(0)
        ata[:, 0, 1] = ata[:, 1, 0] = 4 * (wx * y).sum(0)
        ata[:, 1, 1] = 4 * (wy * y).sum(0)
        ata[:, 0, 2] = ata[:, 2, 0] = 2 * (wi * x).sum(0)
        ata[:, 0, 3] = ata[:, 3, 0] = 2 * (wo * x).sum(0)
        ata[:, 1, 2] = ata[:, 2, 1] = 2 * (wi * y).sum(0)
        ata[:, 1, 3] = ata[:, 3, 1] = 2 * (wo * y).sum(0)
        ata[:, 2, 2] = wi.sum(0)
        ata[:, 3, 3] = wo.sum(0)
        ata[:, 2, 3] = ata[:, 3, 2] = 0.0
        ata += np.eye(4)[None] * 1e-6
        wb = w * b
        atb = np.stack(
            [2 * (wb * x).sum(0), 2 * (wb * y).sum(0), (wb * is_in).sum(0), (wb * (1 - is_in)).sum(0)], 1
        )
        sol = np.linalg.solve(ata, atb[:, :, None])[:, :, 0]
        cx, cy = sol[:, 0], sol[:, 1]
        rad = np.sqrt(np.maximum(sol[:, 2:4] + (cx * cx + cy * cy)[:, None], 0))  # (n, 2) inner, outer
        dist = np.hypot(x - cx[None, :], y - cy[None, :])
        expect = np.where(is_in > 0, rad[None, :, 0], rad[None, :, 1])
        resid = np.abs(dist - expect)
        # Outliers: debris on a ray, a tooth tip that did not threshold, a neighbour's edge.
        scale = np.maximum(1.0, 3.0 * _row_quantile(np.where(base > 0, resid, np.nan).T, 0.5))[None, :]
        w = base * (resid <= scale)
    n_in = (w[:_N_RAYS] > 0).sum(0)
    n_out = (w[_N_RAYS:] > 0).sum(0)
    good = (n_in + n_out >= 8) & np.isfinite(sol).all(1)
    cx, cy = sol[:, 0], sol[:, 1]
    good &= np.hypot(cx, cy) < 0.5 * radii0
    d_out = np.where(g_out, np.hypot(x[_N_RAYS:] - cx[None, :], y[_N_RAYS:] - cy[None, :]), np.nan)
    r_tip = _row_quantile(d_out.T, 0.9)
    good &= np.isfinite(r_tip) & (r_tip > 0.5 * radii0) & (r_tip < 1.25 * radii0)
    # Hole radius: median distance of the half-level hole points from the fitted centre, on the rays whose
    # hole point was an inlier of the fit; trusted when half the rays give one and they lie on a circle.
    use = (w[:_N_RAYS] > 0) & g_half
    d_half = np.where(use, np.hypot(r_half * cos_t - cx[None, :], r_half * sin_t - cy[None, :]), np.nan)
    r_hole = _row_quantile(d_half.T, 0.5)
    spread = _row_quantile(np.abs(d_half - r_hole[None, :]).T, 0.5)
    hole_ok = (
        good & (use.sum(0) >= _N_RAYS // 2) & (spread < 0.5) & (r_hole > 0.3 * radii0) & (r_hole < r_tip)
    )
    out_c[good, 0] = centers[good, 0] + cx[good]
    out_c[good, 1] = centers[good, 1] + cy[good]
    out_r[good] = r_tip[good]
    out_h[hole_ok] = r_hole[hole_ok]
    ok[good] = True
    return out_c, out_r, out_h, ok


def morph_angle_reference(binary: np.ndarray, k_rows: int) -> np.ndarray:
    """Closing then opening along axis 0 (angles) with wrap-around, kernel ``k_rows`` x 1."""
    if k_rows < 2:
        return binary
    pad = k_rows
    u8 = np.concatenate([binary[-pad:], binary, binary[:pad]]).astype(np.uint8)
    kernel = np.ones((k_rows, 1), np.uint8)
    u8 = cv2.morphologyEx(u8, cv2.MORPH_CLOSE, kernel, borderType=cv2.BORDER_REPLICATE)
    u8 = cv2.morphologyEx(u8, cv2.MORPH_OPEN, kernel, borderType=cv2.BORDER_REPLICATE)
    return u8[pad:-pad].astype(bool)


def fill_enclosed_reference(band: np.ndarray, k_rows: int = 3, k_cols: int = 5) -> np.ndarray:
    """Set to 1 the regions of ``band`` enclosed by washer pixels (not reaching its last column, the
    outside). A tooth whose face is lit brighter than the threshold but outlined by a dark rim (bevelled
    edges turn away from the lamp) is then solid again. The outline is closed first (``k_rows`` x
    ``k_cols``) so a rim broken by a pixel or two still encloses."""
    n = band.shape[0]
    pad = k_rows  # rows wrap around (0 deg follows 360 deg); image borders would bias the closing
    wrapped = np.concatenate([band[-pad:], band, band[:pad]]).astype(np.uint8)
    closed = cv2.morphologyEx(wrapped, cv2.MORPH_CLOSE, np.ones((k_rows, k_cols), np.uint8))
    # One extra zero column outside the band joins every outside region; flood it from there.
    padded = np.zeros((closed.shape[0], closed.shape[1] + 1), np.uint8)
    padded[:, :-1] = closed
    mask = np.zeros((padded.shape[0] + 2, padded.shape[1] + 2), np.uint8)
    cv2.floodFill(padded, mask, (padded.shape[1] - 1, 0), 2, flags=4)
    # Everything the outside does not reach is washer (this keeps the closing only where it seals).
    return band | (padded[pad : pad + n, :-1] != 2)


def _measure_tooth(
    rows: np.ndarray,
    cols: np.ndarray,
    *,
    j_right: int,
    radii: np.ndarray,
    step_px: float,
    deg_per_row: float,
    root_r: float,
    values: np.ndarray,
    binary: np.ndarray,
    thr: float,
) -> dict:
    """Geometry of one tooth from its pixels in ``P_R`` (``cols`` relative to ``j_right``).

    ``values``: the (lighting-normalised) polar image, ``thr`` its teeth threshold, ``binary`` P_B.
    """
    n_ang = values.shape[0]
    c_lo, c_hi = j_right + int(cols.min()), j_right + int(cols.max())  # a component's columns are contiguous
    tip_r = float(radii[c_hi] + 0.5 * step_px)
    length = tip_r - root_r
    r_lo, r_hi = int(rows.min()), int(rows.max())
    # Row i samples the ray at i * deg_per_row: the extent runs half a row beyond the outer rows.
    start_deg = (r_lo - 0.5) * deg_per_row
    stop_deg = (r_hi + 0.5) * deg_per_row
    # Middle of the tooth's radial extent (clear of the root cut and of the rounded tip).
    col_r = radii[c_lo : c_hi + 1]
    keep = (col_r >= root_r + 0.2 * length) & (col_r <= root_r + 0.8 * length)
    if not keep.any():
        keep = np.ones(len(col_r), bool)
    # Per column (radius), the tooth's two side edges at sub-row precision: where the grey level crosses
    # the threshold between the outermost washer row and its outside neighbour (linear interpolation).
    # One row is 0.5 deg at 720 angles (about 2 px at the root): too coarse for widths and offsets alone.
    win = np.arange(r_lo - 1, r_hi + 2)
    idx = np.mod(win, n_ang)
    patch = values.take(idx, axis=0)[:, c_lo : c_hi + 1][:, keep]
    inside = binary.take(idx, axis=0)[:, c_lo : c_hi + 1][:, keep]
    inside[0] = inside[-1] = False  # rows just outside the component's extent
    has = inside.any(axis=0)
    r_sel = col_r[keep][has]
    patch, inside = patch[:, has], inside[:, has]
    if len(r_sel):
        cols_i = np.arange(inside.shape[1])
        first = np.argmax(inside, axis=0)
        last = inside.shape[0] - 1 - np.argmax(inside[::-1], axis=0)
        p_in_l, p_out_l = patch[first, cols_i], patch[first - 1, cols_i]
        p_in_r, p_out_r = patch[last, cols_i], patch[np.minimum(last + 1, inside.shape[0] - 1), cols_i]
        f_l = np.clip((p_out_l - thr) / np.maximum(p_out_l - p_in_l, 1e-6), 0.0, 1.0)
        f_r = np.clip((p_out_r - thr) / np.maximum(p_out_r - p_in_r, 1e-6), 0.0, 1.0)
        # Edge positions in rows (row centres at integers): the crossing lies between the two samples.
        left = first - 0.5 - (f_l - 0.5)
        right = last + 0.5 + (f_r - 0.5)
        left_row = win[0] + left
        right_row = win[0] + right
        w_rows = np.maximum(right_row - left_row, 0.0)
        width_px = float(np.median(w_rows * r_sel)) * math.radians(deg_per_row)
        # Centre line at mid-length: the tooth's angle (row i samples i * deg_per_row).
        center_deg = float(np.mean(0.5 * (left_row + right_row))) * deg_per_row
        r_mid = float(np.mean(r_sel))
    else:
        width_px = 0.0
        center_deg = float(rows.mean()) * deg_per_row
        r_mid = 0.5 * (root_r + tip_r)
    return {
        "start_deg": start_deg,
        "stop_deg": stop_deg,
        "center_deg": center_deg,
        "length_px": length,
        "width_px": width_px,
        "r_mid": r_mid,
        "tip_r": tip_r,
        "area": len(rows),
    }


def measure_teeth_reference(pieces, *, binaries, **kw) -> list[dict]:
    """``teeth._measure_teeth`` as it was: one ``_measure_tooth`` call per tooth."""
    return [_measure_tooth(r, c, binary=binaries[b], thr=thr, **kw) for r, c, b, thr in pieces]


def components_wrapped_reference(p_r: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """Connected components (8-connected) of ``p_r`` with rows wrapping around.

    Returns, per component, ``(rows, cols)`` where rows of a component straddling row 0 are unwrapped into a
    contiguous range (they may be negative).
    """
    n_rows = p_r.shape[0]
    mask = p_r.astype(np.uint8)
    n, labels = cv2.connectedComponentsWithAlgorithm(mask, 8, cv2.CV_32S, cv2.CCL_BBDT)
    parent = list(range(n))

    def find(a: int) -> int:
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    top, bottom = labels[0], labels[-1]
    for dj in (-1, 0, 1):
        b = np.roll(bottom, dj)
        if dj == -1:
            b[-1] = 0
        elif dj == 1:
            b[0] = 0
        for la, lb in set(
            zip(top[(top > 0) & (b > 0)].tolist(), b[(top > 0) & (b > 0)].tolist(), strict=True)
        ):
            ra, rb = find(la), find(lb)
            if ra != rb:
                parent[max(ra, rb)] = min(ra, rb)
    # The labelled pixels in raster order (those of the uint8 mask: a pixel is labelled where it is set),
    # as flat indices: one pass over a quarter of the bytes of the labels, and one take instead of a 2-D
    # fancy index; rows and columns come from the flat index of each pixel once it is in component order.
    at = np.flatnonzero(mask)
    roots = np.array([find(i) for i in range(n)])[labels.ravel().take(at)]
    order = np.argsort(roots, kind="stable")
    at = at.take(order)
    rows = at // labels.shape[1]  # a division by one number (numpy's fast path), not np.divmod
    cols = at - rows * labels.shape[1]
    roots = roots.take(order)
    bounds = np.flatnonzero(np.diff(roots)) + 1
    out = []
    for r_, c_ in zip(np.split(rows, bounds), np.split(cols, bounds), strict=True):
        if len(r_) == 0:
            continue
        if r_.min() == 0 and r_.max() == n_rows - 1:
            # Straddles the seam: place the rows of the lower half before row 0.
            present = np.zeros(n_rows, bool)
            present[r_] = True
            empty = np.flatnonzero(~present)
            if len(empty):
                cut = empty[-1]  # rows after the last empty row belong before row 0
                r_ = np.where(r_ > cut, r_ - n_rows, r_)
        out.append((r_, c_))
    return out


def fit_circle_reference(xy: np.ndarray, *, iterations: int = 3) -> tuple[float, float, float, np.ndarray]:
    """Least-squares (Kasa) circle fit with outlier rejection at 3 robust sigmas.

    Returns ``(cx, cy, r, inliers)``. Needs at least 3 non-collinear points.
    """
    pts = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    keep = np.ones(len(pts), bool)
    cx = cy = r = float("nan")
    for _ in range(iterations):
        p = pts[keep]
        if len(p) < 3:
            raise ValueError(f"circle fit: {len(p)} edge points, need >= 3")
        a = np.column_stack([2 * p[:, 0], 2 * p[:, 1], np.ones(len(p))])
        b = (p**2).sum(axis=1)
        sol, *_ = np.linalg.lstsq(a, b, rcond=None)
        cx, cy = float(sol[0]), float(sol[1])
        r = float(math.sqrt(max(sol[2] + cx * cx + cy * cy, 0.0)))
        res = np.hypot(pts[:, 0] - cx, pts[:, 1] - cy) - r
        mad = float(np.median(np.abs(res[keep] - np.median(res[keep])))) * 1.4826
        new_keep = np.abs(res) <= max(3.0 * mad, 0.5)
        if np.array_equal(new_keep, keep):
            break
        keep = new_keep
    return cx, cy, r, keep
