"""Polar unwrapping of circular parts (paper, section IV-C).

Conventions
-----------
* Image coordinates: ``x`` is the column, ``y`` the row, origin at the top-left pixel centre.
* Angles: ``theta_i = i * 360 / n_angles`` degrees measured from the +x axis towards +y, i.e. clockwise as
  seen on screen. Row ``i`` of the polar image is the ray at ``theta_i``.
* Radii: column ``j`` samples radius ``r_j = l_ignored + j * (R - l_ignored) / n_pixels`` px, where ``R`` is
  the outer radius and ``l_ignored = l_ignored_frac * R`` (the paper used ``R / 1.5``), so the ray covers
  ``[l_ignored, R)`` in ``n_pixels`` equal steps.
* Sampling is bilinear (``cv2.remap``). Offsets for all rays are one outer product, no per-ray loop.

A ray that would leave the image is never read silently: ``unwrap`` raises ``RayOutsideImage`` (or, with
``outside="mask"``, returns the samples with a validity mask) so a washer cut by the border cannot feed
zero-padded pixels into a classifier or a tooth measurement.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

from vision import kernels
from vision.errors import VisionInputError


class RayOutsideImage(VisionInputError):
    """Some polar samples fall outside the image."""


@dataclass(frozen=True)
class PolarParams:
    """Shape of the polar image: ``n_angles`` rows x ``n_pixels`` columns, starting at ``l_ignored_frac * R``."""

    n_angles: int = 100
    n_pixels: int = 50
    l_ignored_frac: float = 1.0 / 1.5

    def __post_init__(self) -> None:
        if not (4 <= self.n_angles <= 32767):
            raise VisionInputError(f"polar n_angles = {self.n_angles}: must be 4..32767")
        if not (2 <= self.n_pixels <= 32767):
            raise VisionInputError(f"polar n_pixels = {self.n_pixels}: must be 2..32767")
        if not (0.0 <= self.l_ignored_frac < 1.0):
            raise VisionInputError(f"polar l_ignored_frac = {self.l_ignored_frac}: must be in [0, 1)")

    def angles_deg(self) -> np.ndarray:
        return np.arange(self.n_angles, dtype=np.float64) * (360.0 / self.n_angles)

    def radii_px(self, radius_px: float) -> np.ndarray:
        l_ignored = self.l_ignored_frac * radius_px
        return l_ignored + np.arange(self.n_pixels, dtype=np.float64) * (
            (radius_px - l_ignored) / self.n_pixels
        )


@dataclass(frozen=True)
class PolarImage:
    """A polar image ``values`` (float32, n_angles x n_pixels) and where each sample lay inside the image."""

    values: np.ndarray
    valid: np.ndarray  # bool, same shape; all True unless unwrap(..., outside="mask")
    center_xy: tuple[float, float]
    radius_px: float
    params: PolarParams


@lru_cache(maxsize=64)
def unit_rays(n_angles: int) -> tuple[np.ndarray, np.ndarray]:
    """cos and sin of the ray angles ``theta_i = i * 2 pi / n_angles``, float64 (n_angles,), read-only.
    Cached: every frame uses the same few grids. The one formula of the ray directions (the unwraps take
    them as float32, the centre fit of ``vision.identify`` as they are)."""
    theta = np.arange(n_angles, dtype=np.float64) * (2.0 * math.pi / n_angles)
    cos_t, sin_t = np.cos(theta), np.sin(theta)
    cos_t.flags.writeable = sin_t.flags.writeable = False
    return cos_t, sin_t


@lru_cache(maxsize=64)
def radial_fractions(n_pixels: int, l_ignored_frac: float) -> np.ndarray:
    """Sample radii as fractions of the outer radius, ``l + j (1 - l) / n_pixels`` (module conventions),
    float64 (n_pixels,), read-only: the one formula of the radial grid."""
    frac = l_ignored_frac + np.arange(n_pixels, dtype=np.float64) * ((1.0 - l_ignored_frac) / n_pixels)
    frac.flags.writeable = False
    return frac


@lru_cache(maxsize=64)
def _unit_rays(n_angles: int) -> tuple[np.ndarray, np.ndarray]:
    """:func:`unit_rays` as float32, the precision of the sampling maps."""
    cos_t, sin_t = (v.astype(np.float32) for v in unit_rays(n_angles))
    cos_t.flags.writeable = sin_t.flags.writeable = False
    return cos_t, sin_t


@lru_cache(maxsize=64)
def _radial_fracs(n_pixels: int, l_ignored_frac: float) -> np.ndarray:
    """:func:`radial_fractions` as float32, the precision of the sampling maps."""
    out = radial_fractions(n_pixels, l_ignored_frac).astype(np.float32)
    out.flags.writeable = False
    return out


def sample_maps(
    center_xy: tuple[float, float], radius_px: float, params: PolarParams
) -> tuple[np.ndarray, np.ndarray]:
    """Absolute sampling coordinates ``(map_x, map_y)``, float32, shape (n_angles, n_pixels).

    The one formula of every unwrap (``_polar_maps``), so single and batched unwraps give identical
    samples."""
    m = _polar_maps(
        np.array([center_xy[0]], np.float32),
        np.array([center_xy[1]], np.float32),
        np.array([radius_px], np.float32),
        params,
        radius_major=False,
    )
    return m[0, :, 0], m[1, :, 0]


def _polar_maps(
    cx: np.ndarray, cy: np.ndarray, radii: np.ndarray, params: PolarParams, *, radius_major: bool
) -> np.ndarray:
    """Sampling coordinates of the rays of discs (float32 centres and radii, (n,)): sample ``p`` of ray
    ``a`` of disc ``i`` at ``c + (cos_a, sin_a) * (frac_p * r_i)`` in float32 (module conventions), as
    (2, n_pixels, n_angles, n) when ``radius_major``, else (2, n_angles, n, n_pixels). Written by
    ``vision/_kernels.c`` in one pass (the numpy broadcast it replaced cost a third of each unwrap)."""
    n, n_a, n_p = len(radii), params.n_angles, params.n_pixels
    cos_t, sin_t = _unit_rays(n_a)
    shape = (2, n_p, n_a, n) if radius_major else (2, n_a, n, n_p)
    out = np.empty(shape, np.float32)
    kernels.polar_maps(
        np.ascontiguousarray(cx, np.float32),
        np.ascontiguousarray(cy, np.float32),
        np.ascontiguousarray(radii, np.float32),
        _radial_fracs(n_p, params.l_ignored_frac),
        cos_t,
        sin_t,
        radius_major,
        out,
    )
    return out


def _inside(map_x: np.ndarray, map_y: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    h, w = shape[:2]
    # Bilinear sampling reads the pixel to the right/below, hence the -1 on the upper bound.
    return (map_x >= 0) & (map_y >= 0) & (map_x <= w - 1) & (map_y <= h - 1)


def unwrap(
    image: np.ndarray,
    center_xy: tuple[float, float],
    radius_px: float,
    params: PolarParams,
    *,
    outside: str = "raise",
) -> PolarImage:
    """Unwrap the disc of ``radius_px`` around ``center_xy`` into a polar image.

    ``outside``: ``"raise"`` (default) raises ``RayOutsideImage`` when any sample leaves the image;
    ``"mask"`` returns the samples (0 outside) with ``valid`` marking the ones inside.
    """
    if image.ndim != 2:
        raise VisionInputError(f"unwrap: expected a 2-D grey image, got shape {image.shape}")
    if not radius_px > 0:
        raise VisionInputError(f"unwrap: radius_px = {radius_px}: must be > 0")
    map_x, map_y = sample_maps(center_xy, radius_px, params)
    h, w = image.shape[:2]
    # Four reductions tell whether every sample is inside (the usual case); the mask is then all True
    # without four comparisons and three ands over the maps. NaN fails the test and takes the full mask.
    if map_x.min() >= 0 and map_y.min() >= 0 and map_x.max() <= w - 1 and map_y.max() <= h - 1:
        valid = np.ones(map_x.shape, bool)
    else:
        valid = _inside(map_x, map_y, image.shape)
    if outside == "raise" and not valid.all():
        raise RayOutsideImage(
            f"polar rays around ({center_xy[0]:.1f}, {center_xy[1]:.1f}) px with radius {radius_px:.1f} px "
            f"leave the {image.shape[1]}x{image.shape[0]} image"
        )
    if outside not in ("raise", "mask"):
        raise VisionInputError(f"unwrap: outside = {outside!r}: must be 'raise' or 'mask'")
    values = cv2.remap(image, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    return PolarImage(
        values.astype(np.float32), valid, (float(center_xy[0]), float(center_xy[1])), float(radius_px), params
    )


def unwrap_stack(
    image: np.ndarray,
    centers_xy: np.ndarray,
    radii_px: np.ndarray,
    params: PolarParams,
) -> tuple[np.ndarray, np.ndarray]:
    """Unwrap many discs, angle-major: ``(values, valid)`` with values float32 (n_angles, n, n_pixels),
    i.e. ``values[:, i]`` is the polar image of disc ``i``, and valid (n,) bool telling which discs lay
    fully inside the image (the others' samples must not be used; outside samples read 0).

    This is the layout ``cv2.remap`` produces when the discs are laid side by side along the columns, so
    it costs one float32 map per frame and no transpose; the ray-wise reductions of the feature and
    edge code work on it directly.
    """
    centers = np.asarray(centers_xy, dtype=np.float64).reshape(-1, 2)
    radii = np.asarray(radii_px, dtype=np.float64).reshape(-1)
    n, n_a, n_p = len(centers), params.n_angles, params.n_pixels
    out = np.empty((n_a, n, n_p), np.float32)
    if n == 0:
        return out, np.zeros(0, bool)
    cos_t, sin_t = _unit_rays(n_a)
    cx, cy = centers.T.astype(np.float32)
    h, w = image.shape[:2]
    # The disc region is convex: a ray is inside when its first and last samples are (their radii, (n, 2),
    # are the float32 products the maps use).
    ends = radii.astype(np.float32)[:, None] * _radial_fracs(n_p, params.l_ignored_frac)[[0, -1]][None, :]
    ex = cx[:, None, None] + cos_t[None, :, None] * ends[:, None, :]
    ey = cy[:, None, None] + sin_t[None, :, None] * ends[:, None, :]
    valid = ((ex >= 0) & (ey >= 0) & (ex <= w - 1) & (ey <= h - 1)).reshape(n, -1).all(axis=1)
    # OpenCV needs each side of the map < 32767: discs go side by side in chunks.
    per_call = max(1, 32766 // n_p)
    for start in range(0, n, per_call):
        sl = slice(start, min(n, start + per_call))
        k = sl.stop - sl.start
        # (2, A, k * P): x and y of the samples of disc i side by side along the columns
        mxy = _polar_maps(cx[sl], cy[sl], radii[sl], params, radius_major=False).reshape(2, n_a, k * n_p)
        res = cv2.remap(
            image, mxy[0], mxy[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0
        )
        out[:, sl, :] = res.reshape(n_a, k, n_p)
    return out, valid


def unwrap_rays(
    image: np.ndarray, centers_xy: np.ndarray, radii_px: np.ndarray, params: PolarParams
) -> np.ndarray:
    """Unwrap many discs, radius-major: samples in the image's dtype, shape (n_pixels, n_angles, n), i.e.
    ``values[k, a, i]`` is sample ``k`` of ray ``a`` of disc ``i`` (0 outside the image; no validity).

    The same samples as :func:`unwrap_stack` (same float32 map arithmetic), laid out so that a reduction
    along a ray (its darkest sample, its first sample below a level) runs over the first axis with the
    rays and discs contiguous: several times faster than along a short last axis.
    """
    centers = np.asarray(centers_xy, dtype=np.float64).reshape(-1, 2)
    radii = np.asarray(radii_px, dtype=np.float64).reshape(-1)
    n, n_a, n_p = len(centers), params.n_angles, params.n_pixels
    cx, cy = centers.T.astype(np.float32)
    # OpenCV needs each side of the map < 32767: discs in chunks (one call up to 1023 discs of 32 rays).
    per_call = max(1, 32766 // n_a)
    out = np.empty((n_p, n_a, n), image.dtype) if n > per_call or n == 0 else None
    for start in range(0, n, per_call):
        sl = slice(start, min(n, start + per_call))
        k = sl.stop - sl.start
        # (2, P, A, k): x and y of sample p of ray a of disc i
        mx, my = _polar_maps(cx[sl], cy[sl], radii[sl], params, radius_major=True).reshape(2, n_p, n_a * k)
        res = cv2.remap(image, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        if out is None:
            return res.reshape(n_p, n_a, k)
        out[:, :, sl] = res.reshape(n_p, n_a, k)
    return out


def unwrap_many(
    image: np.ndarray,
    centers_xy: np.ndarray,
    radii_px: np.ndarray,
    params: PolarParams,
) -> tuple[np.ndarray, np.ndarray]:
    """Unwrap many discs in one ``cv2.remap`` call (per 32766 map columns).

    Returns ``(values, valid)``: float32 (n, n_angles, n_pixels) and a bool (n,) telling which discs lay fully
    inside the image (the others' samples must not be used). Same samples as :func:`unwrap`; see
    :func:`unwrap_stack` for the angle-major layout without the final transpose.
    """
    values, valid = unwrap_stack(image, centers_xy, radii_px, params)
    return np.ascontiguousarray(values.transpose(1, 0, 2)), valid


def unwrap_per_ray_reference(
    image: np.ndarray, center_xy: tuple[float, float], radius_px: float, params: PolarParams
) -> np.ndarray:
    """The prototype's approach, kept as a baseline for benchmarks and as an independent cross-check:
    one Python loop per ray and per sample with explicit bilinear interpolation (same conventions)."""
    img = image.astype(np.float64)
    h, w = img.shape
    out = np.zeros((params.n_angles, params.n_pixels), np.float32)
    radii = params.radii_px(radius_px)
    for i in range(params.n_angles):
        theta = 2.0 * math.pi * i / params.n_angles
        c, s = math.cos(theta), math.sin(theta)
        for j in range(params.n_pixels):
            x = center_xy[0] + c * radii[j]
            y = center_xy[1] + s * radii[j]
            if not (0 <= x <= w - 1 and 0 <= y <= h - 1):
                raise RayOutsideImage(f"ray {i} sample {j} at ({x:.1f}, {y:.1f}) px is outside the image")
            x0, y0 = int(math.floor(x)), int(math.floor(y))
            x1, y1 = min(x0 + 1, w - 1), min(y0 + 1, h - 1)
            fx, fy = x - x0, y - y0
            top = img[y0, x0] * (1 - fx) + img[y0, x1] * fx
            bot = img[y1, x0] * (1 - fx) + img[y1, x1] * fx
            out[i, j] = top * (1 - fy) + bot * fy
    return out
