"""Finding star washers on the feeder image (paper, section IV-B), done more carefully than the prototype.

Pipeline
--------
1. Optional Gaussian blur (removes most single-pixel specks, which otherwise become hundreds of components).
2. Flat-field correction (divide by a local background, ``flatten_background``), then
   inverse threshold, Otsu by default: the washers are darker than the feeder surface, both on the backlit
   feeder and on the front-lit grey one of the real images. Foreground = pixels ``<= threshold``.
3. Connected components (8-connectivity, ``vision.components``: the numbers of
   ``cv2.connectedComponentsWithStats``) give the paper's table
   ``(left, top, width, height, area, x_center, y_center)``; label 0 (background) is excluded.
4. Decision table per component (vectorised, see ``REASONS``):

   * **washer**: width and height inside ``size_px``, ``|w/h - 1| <= max_aspect_dev`` and ring fill ratio
     ``area / (pi/4 w h)`` inside ``[fill_min, fill_max]`` (a ring with a big hole fills ~0.4; solid blobs ~1);
   * **touching** (reported, not pickable): one component holding several washers, i.e. 1.5..4.5x the area
     of one washer and up to about two washers wide;
   * **border** (reported, not pickable): a washer-sized piece whose box touches the image edge;
   * anything else (specks, debris, feeder walls) is not a washer.

5. Centre and radius of each washer from a **concentric least-squares circle fit** to sub-pixel edge points:
   32 rays are sampled on the blurred image (bilinear) from inside the hole (0.39 of the box radius, so
   debris in the hole is not taken for its edge) to beyond the teeth; on each ray
   the hole edge (bright -> dark) and the outer edge (dark -> bright) are located by linear interpolation of
   the threshold crossing. One linear solve per washer fits a common centre with two radii (the hole is a
   clean circle, the outer edge is wavy because of the teeth), with two rounds of outlier rejection. All
   washers are fitted at once with batched numpy; there is no per-washer Python loop. The outer (tooth-tip)
   radius is the 90th percentile of the outer-edge distances. On synthetic frames with known truth the
   centre error is well below a pixel (see ``tests/test_identify.py``), while the bounding-box centre moves
   with every tooth that happens to stick out.
6. Washers closer than the sum of their radii plus ``touch_margin_px`` are both marked ``touching``; a washer
   with at least ``clearance_min_area_px`` of foreground inside the gripper-finger annulus
   ``(radius_px + 2, radius_px + clearance_px]`` (or whose annulus leaves the image) is marked ``clearance``; a washer whose disc of
   ``radius_px * border_radius_scale`` leaves the image is marked ``border`` (its polar image would read
   outside the frame).

7. **Clusters** (``Identification.clusters``, see :func:`find_clusters`): what the washer list cannot count
   one by one. A *touching* cluster is a merged component of the washer list (several washers in one
   blob, counted there once); a *pile* is any other foreground component, away from the image edge, of at
   least 1.5 washers' area and at least washer-wide (washers pushed together against a wall, lying on each
   other): it is not in the washer list at all. Each cluster has its area (px, and mm^2 when
   ``IdentifyParams.px_per_mm`` is set) and an estimated washer count, area / one washer's area.

Conventions: pixel coordinates ``x`` = column, ``y`` = row, origin at the top-left pixel centre. Washers are
returned in **raster order of their centres**: by ``y_px``, then ``x_px``, then component label; ``index``
is the position in that order.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from vision import kernels
from vision.components import component_table
from vision.errors import VisionInputError
from vision.polar import PolarParams, radial_fractions, unit_rays, unwrap_rays, unwrap_stack
from vision.records import frozen_records
from vision.stages import Stages

#: Why a detected washer is not pickable. Several reasons may apply; they are listed in this order.
REASONS = {
    "border": "cut by the image border or too close to it to be seen whole",
    "touching": "touching or merged with another washer",
    "clearance": "other foreground inside the gripper-finger annulus",
}

_N_RAYS = 32
#: Grey level of the plate after ``flatten_background``.
FLAT_LEVEL = 200


@dataclass(frozen=True)
class IdentifyParams:
    """Parameters of washer identification. Sizes in pixels of the feeder camera image.

    ``size_px``: accepted (min, max) bounding-box width and height of one washer.
    ``threshold``: fixed grey level (foreground ``<= threshold``), or None for Otsu.
    ``blur_ksize``: odd Gaussian kernel size before thresholding, 0 or 1 for none.
    ``clearance_px``: width of the gripper-finger annulus outside the washer; 0 disables the check.
    ``clearance_min_area_px``: less foreground than this (px^2) in the annulus never blocks a pick (noise).
    ``touch_margin_px``: two washers closer than ``r1 + r2 + touch_margin_px`` are touching.
    ``flatten``: divide by a local background estimate before thresholding (see ``flatten_background``);
    without it a global threshold fails wherever lamp fall-off makes the plate as dark as the parts.
    ``close_px``: binary closing kernel joining a ring broken by specular reflections (None: about 4 %
    of the washer size, i.e. 3 px for 38..87 px washers; 0 or 1 disables). It fills gaps narrower than the
    kernel, so washers closer than that merge and are reported as touching (the safe side, but a lost
    pick): a kernel of 11 % merged 70 px washers whose tooth tips were 6..8 px apart.
    ``min_contrast_grey``: with ``flatten`` and Otsu, foreground is at least this much darker than the
    flattened plate (``FLAT_LEVEL``): Otsu always splits the histogram in two, and on an empty plate, whose
    flattened grey levels are only sensor noise (197..201), it put the threshold inside the noise; the
    closing then joined the noise specks into washer- and pile-sized blobs, and the feeder was told to purge
    and flip an empty surface instead of dispensing. Real washers are 40 and more below the plate (Otsu at
    about 150 on the paper's feeder images), so 20 never moves a threshold that has parts to find.
    ``grey_ring_frac``: with ``flatten`` and Otsu, the foreground threshold is raised from Otsu's ``t`` to
    ``t + grey_ring_frac * (FLAT_LEVEL - t)``: a very reflective washer under a front lamp has a grey ring
    (about 160 where the plate is 200 and other rings 60) and only its teeth fall below Otsu, so the ring
    breaks into specks; the raised threshold keeps it whole. 0 is plain Otsu.
    ``border_radius_scale``: the washer disc of ``radius_px * border_radius_scale`` must lie inside the image
    (use the polar feature radius scale, so features never read outside the frame).
    ``px_per_mm``: camera scale, only used to report cluster areas in mm^2 (None: px only).
    """

    size_px: tuple[float, float] = (35.0, 55.0)
    max_aspect_dev: float = 0.2
    fill_min: float = 0.15
    fill_max: float = 0.8
    threshold: int | None = None
    blur_ksize: int = 3
    clearance_px: float = 0.0
    clearance_min_area_px: int = 6
    touch_margin_px: float = 2.0
    border_radius_scale: float = 1.0
    flatten: bool = True
    close_px: int | None = None
    grey_ring_frac: float = 0.2
    min_contrast_grey: int = 20
    px_per_mm: float | None = None

    def __post_init__(self) -> None:
        lo, hi = (float(v) for v in self.size_px)
        if not (0 < lo <= hi):
            raise VisionInputError(f"size_px = {tuple(self.size_px)}: need 0 < min <= max")
        object.__setattr__(self, "size_px", (lo, hi))
        if not (0 <= self.max_aspect_dev < 1):
            raise VisionInputError(f"max_aspect_dev = {self.max_aspect_dev}: must be in [0, 1)")
        if not (0 <= self.fill_min < self.fill_max):
            raise VisionInputError(
                f"fill_min/fill_max = {self.fill_min}/{self.fill_max}: need 0 <= min < max"
            )
        if self.threshold is not None and not (0 <= int(self.threshold) <= 255):
            raise VisionInputError(f"threshold = {self.threshold}: must be 0..255 or None (Otsu)")
        if self.blur_ksize < 0 or (self.blur_ksize > 1 and self.blur_ksize % 2 == 0):
            raise VisionInputError(f"blur_ksize = {self.blur_ksize}: must be 0, 1 or an odd number")
        if self.clearance_px < 0:
            raise VisionInputError(f"clearance_px = {self.clearance_px}: must be >= 0")
        if not (0 <= int(self.min_contrast_grey) < FLAT_LEVEL):
            raise VisionInputError(
                f"min_contrast_grey = {self.min_contrast_grey}: must be in [0, {FLAT_LEVEL})"
            )
        if not (0 <= self.grey_ring_frac < 1):
            raise VisionInputError(f"grey_ring_frac = {self.grey_ring_frac}: must be in [0, 1)")
        if self.border_radius_scale < 1:
            raise VisionInputError(f"border_radius_scale = {self.border_radius_scale}: must be >= 1")
        if self.px_per_mm is not None and not (float(self.px_per_mm) > 0):
            raise VisionInputError(f"px_per_mm = {self.px_per_mm}: must be > 0 or None")

    def closing_px(self) -> int:
        """Kernel of the binary closing that joins a washer broken up by reflections (odd, px)."""
        if self.close_px is not None:
            return int(self.close_px)
        return max(1, int(round(0.04 * 0.5 * (self.size_px[0] + self.size_px[1]))) | 1)

    @classmethod
    def from_mm(
        cls, od_mm: float, px_per_mm: float, size_tol_frac: float = 0.15, *, clearance_mm: float = 0.0, **kw
    ) -> IdentifyParams:
        """Size window ``od_mm * px_per_mm * (1 -/+ size_tol_frac)`` and clearance from mm."""
        if not (od_mm > 0 and px_per_mm > 0):
            raise VisionInputError(f"from_mm: od_mm = {od_mm}, px_per_mm = {px_per_mm}: both must be > 0")
        if not (0 <= size_tol_frac < 1):
            raise VisionInputError(f"size_tol_frac = {size_tol_frac}: must be in [0, 1)")
        d_px = od_mm * px_per_mm
        kw.setdefault("px_per_mm", px_per_mm)
        return cls(
            size_px=(d_px * (1 - size_tol_frac), d_px * (1 + size_tol_frac)),
            clearance_px=clearance_mm * px_per_mm,
            **kw,
        )


@dataclass(frozen=True)
class Washer:
    """One washer found on the feeder. Box and area are the connected component's; ``x_px, y_px`` and
    ``radius_px`` (outer, tooth tips) come from the circle fit. ``reasons`` is empty when pickable."""

    index: int
    left: int
    top: int
    width: int
    height: int
    area: int
    x_px: float
    y_px: float
    radius_px: float
    pickable: bool
    reasons: tuple[str, ...] = ()
    label: int = field(default=0, compare=False)
    #: Radius of the hole edge from the same concentric fit (half-level crossings, sd ~0.02 px); NaN where
    #: the hole edge was not found on enough rays (then the orientation features fall back to the tips).
    hole_radius_px: float = math.nan


#: The fields of :class:`Washer` in the order ``identify`` builds its records (``frozen_records``).
_WASHER_FIELDS = (
    "index",
    "left",
    "top",
    "width",
    "height",
    "area",
    "x_px",
    "y_px",
    "radius_px",
    "pickable",
    "reasons",
    "label",
    "hole_radius_px",
)

#: Kinds of :class:`Cluster`.
CLUSTER_KINDS = {
    "touching": "several washers merged into one blob; counted once in the washer list",
    "pile": "a blob of washers pushed together or lying on each other; not in the washer list",
}


@dataclass(frozen=True)
class Cluster:
    """A blob holding more than one washer (see ``CLUSTER_KINDS``). Box, area and centroid are the
    connected component's; ``est_washers`` = round(area / one washer's area), at least 2; ``area_mm2`` is
    None without ``IdentifyParams.px_per_mm``."""

    kind: str
    left: int
    top: int
    width: int
    height: int
    area_px: int
    area_mm2: float | None
    x_px: float
    y_px: float
    est_washers: int
    label: int = field(default=0, compare=False)


@dataclass(frozen=True)
class Identification:
    """Result of :func:`identify`. ``table`` is the paper's component table (structured array, dtype
    ``vision.components.TABLE_DTYPE``, row ``i`` is label ``i + 1``); ``image_shape`` is (rows, cols)."""

    threshold: float
    washers: tuple[Washer, ...]
    n_components: int
    table: np.ndarray
    image_shape: tuple[int, int]
    clusters: tuple[Cluster, ...] = ()

    @property
    def pickable(self) -> tuple[Washer, ...]:
        return tuple(w for w in self.washers if w.pickable)

    def centers_xy(self) -> np.ndarray:
        return np.array([(w.x_px, w.y_px) for w in self.washers], np.float64).reshape(-1, 2)

    def radii_px(self) -> np.ndarray:
        return np.array([w.radius_px for w in self.washers], np.float64)


def check_gray(image: np.ndarray, where: str = "identify") -> np.ndarray:
    if not isinstance(image, np.ndarray):
        raise VisionInputError(f"{where}: expected a numpy array, got {type(image).__name__}")
    if image.ndim != 2 or image.dtype != np.uint8:
        raise VisionInputError(f"{where}: expected a 2-D uint8 grey image, got {image.dtype} {image.shape}")
    if min(image.shape) < 8:
        raise VisionInputError(f"{where}: image {image.shape[1]}x{image.shape[0]} px is too small")
    return image


def flatten_background(src: np.ndarray, washer_px: float, *, level: int = FLAT_LEVEL) -> np.ndarray:
    """Flat-field correction: ``src / background * level`` (uint8, saturating).

    The background is a grey closing (dilate, then erode) that removes dark structures narrower than about
    one washer, computed on a 4x downscaled copy and smoothed, so it costs about a millisecond. Lighting
    fall-off is multiplicative, hence the division. Dark areas wider than the kernel (feeder walls) are
    part of the background and come out bright, so they no longer form huge foreground components.
    """
    h, w = src.shape
    f = 4 if min(h, w) >= 64 else 1
    if f == 4 and h % 4 == 0 and w % 4 == 0:
        small = _block_mean4(src)
    else:
        small = cv2.resize(src, (max(1, w // f), max(1, h // f)), interpolation=cv2.INTER_AREA)
    k = max(3, int(round(washer_px * 0.9 / f)) | 1)
    kernel = cv2.getStructuringElement(cv2.MORPH_RECT, (k, k))
    bg = cv2.morphologyEx(small, cv2.MORPH_CLOSE, kernel)
    # Clamp before upsampling: bilinear interpolation of values >= 1 stays >= 1, so this is the same as
    # clamping the full-size image, on a sixteenth of the pixels.
    bg = np.maximum(cv2.blur(bg, (k, k)), 1)
    bg = cv2.resize(bg, (w, h), interpolation=cv2.INTER_LINEAR)
    return cv2.divide(src, bg, scale=float(level))


def _block_mean4(src: np.ndarray) -> np.ndarray:
    """Mean of each 4x4 block, rounded half to even: what ``cv2.resize(..., INTER_AREA)`` gives for an
    exact 4x downscale of a uint8 image (same bytes, tested), in a few times less time: OpenCV's
    integer-factor area path is vectorised only for a factor of 2 (``vision/_kernels.c``). Needs both sides
    divisible by 4."""
    if src.dtype != np.uint8:  # the compiled loop reads bytes; cv2.resize's area path, its oracle, too
        raise ValueError(f"_block_mean4: expected a uint8 image, got {src.dtype}")
    h, w = src.shape
    out = np.empty((h // 4, w // 4), np.uint8)
    kernels.block_mean4(np.ascontiguousarray(src), h, w, out)
    return out


def _fit_circles(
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

    Speed (issue 9): the rays are sampled in one ``cv2.remap`` (``unwrap_rays``, uint8, radius-major); the
    edge search, the levels and the two rounds of the weighted fit are a loop per washer in
    ``vision/_kernels.c``, with the arithmetic of the array version it replaced
    (``tests/vision_reference.py``): the results equal it within ``tests/vision_tolerance.py`` (the 4x4
    solve is not LAPACK's, so the last bits may differ).
    """
    n = len(centers)
    out_c, out_r, out_h, ok = centers.copy(), radii0.copy(), np.full(n, np.nan), np.zeros(n, bool)
    if n == 0:
        return out_c, out_r, out_h, ok
    if gray.dtype != np.uint8:  # the compiled loop reads the rays' samples as bytes
        raise ValueError(f"_fit_circles: expected a uint8 grey image, got {gray.dtype}")
    # In the estimates' own precision (float32 estimates scan float32 radii), then float64 for the loop.
    r_scan = 1.3 * radii0
    step_px = 0.7
    # Rays start at 0.3 r0: debris lying in the hole (closer to the centre than any star washer's hole
    # edge, id/od >= 0.4) would otherwise be taken for the hole edge on every ray.
    start_frac = 0.3
    # Clipped before the conversion: an infinite estimate scans the most samples.
    n_samp = int(np.clip(np.ceil(r_scan.max() * (1 - start_frac) / step_px), 8, 400))
    params = PolarParams(n_angles=_N_RAYS, n_pixels=n_samp, l_ignored_frac=start_frac)
    s = unwrap_rays(gray, centers, r_scan, params)  # (K, A, n) uint8: sample k of ray a of washer i
    frac = radial_fractions(n_samp, start_frac)
    # The edge search and the fit run per washer in vision/_kernels.c (the arithmetic of
    # tests/vision_reference.py), on the samples of each ray that lie on the image (a washer near the edge
    # has rays leaving it); it writes the centre offset, the tip and the hole radius.
    cos_t, sin_t = unit_rays(_N_RAYS)
    fit = np.empty((n, 4))
    good = np.empty(n, np.uint8)
    h, w = gray.shape[:2]
    kernels.fit_concentric(
        s,
        n_samp,
        _N_RAYS,
        n,
        np.ascontiguousarray(centers, np.float64),
        h,
        w,
        np.ascontiguousarray(r_scan, np.float64),
        np.ascontiguousarray(radii0, np.float64),
        frac,
        cos_t,
        sin_t,
        float(threshold),
        fit,
        good,
    )
    good = good.view(bool)
    out_c[good] = centers[good] + fit[good, :2]
    out_r[good] = fit[good, 2]
    out_h[good] = fit[good, 3]
    ok[good] = True
    return out_c, out_r, out_h, ok


def _touching(centers: np.ndarray, radii: np.ndarray, margin_px: float) -> np.ndarray:
    """True for each washer closer than ``r1 + r2 + margin_px`` to another one.

    Candidate pairs come from a k-d tree within the largest possible distance, then the exact test: the
    same answer as comparing all pairs, in O(n log n) instead of O(n^2) (1920 washers: 0.9 ms, not 77)."""
    n = len(centers)
    touch = np.zeros(n, bool)
    if n < 2:
        return touch
    from scipy.spatial import cKDTree

    pairs = cKDTree(centers).query_pairs(2 * float(radii.max()) + margin_px, output_type="ndarray")
    if len(pairs) == 0:
        return touch
    i, j = pairs[:, 0], pairs[:, 1]
    d = np.hypot(centers[i, 0] - centers[j, 0], centers[i, 1] - centers[j, 1])
    hit = d < radii[i] + radii[j] + margin_px
    touch[i[hit]] = True
    touch[j[hit]] = True
    return touch


def _clearance_blocked(
    raw_mask: np.ndarray, centers: np.ndarray, radii: np.ndarray, clearance_px: float, min_area_px: int
) -> np.ndarray:
    """True where the gripper-finger annulus ``(radius + 2, radius + clearance_px]`` holds at least
    ``min_area_px`` foreground pixels, or leaves the image (what is there cannot be seen).

    The annulus is sampled on the thresholded mask *before* the closing (which may have glued a nearby
    speck to the washer) at about one sample per square pixel, all washers in one ``remap``.
    """
    n = len(centers)
    blocked = np.zeros(n, bool)
    inner_gap = 2.0  # tooth tips scatter about a pixel around the fitted tip radius
    if n == 0 or clearance_px <= inner_gap:
        return blocked
    r_outer = radii + clearance_px
    # One sample per ~1.5 px of arc: a speck that could stop a finger (a few px^2) is not missed.
    n_angles = int(np.clip(np.ceil(2 * np.pi * r_outer.max() / 1.5), 16, 4096))
    n_rad = int(np.clip(np.ceil(clearance_px - inner_gap), 2, 400))  # a polar grid needs 2 radii
    # One common fraction per washer: samples from r_inner to r_outer.
    frac = float(np.min((radii + inner_gap) / r_outer))
    params = PolarParams(n_angles=n_angles, n_pixels=n_rad, l_ignored_frac=min(frac, 0.999))
    samples, valid = unwrap_stack(raw_mask, centers, r_outer, params)  # (A, n, n_rad)
    r_in = radii + inner_gap
    frac_k = params.l_ignored_frac + np.arange(n_rad) * ((1.0 - params.l_ignored_frac) / n_rad)
    r_k = r_outer[:, None] * frac_k[None, :]  # (n, n_rad)
    in_annulus = r_k > r_in[:, None]
    # Each sample stands for (arc step x radial step) square pixels.
    cell_area = (2 * np.pi * r_k / n_angles) * ((r_outer - r_outer * params.l_ignored_frac) / n_rad)[:, None]
    fg_per_radius = (samples > 127).sum(axis=0)  # (n, n_rad)
    area = (fg_per_radius * (in_annulus * cell_area)).sum(axis=1)
    blocked = (area >= max(1, min_area_px)) | ~valid
    return blocked


def find_clusters(
    table: np.ndarray,
    params: IdentifyParams,
    ref_area_px: float,
    counted: np.ndarray,
    merged: np.ndarray,
    at_border: np.ndarray,
) -> tuple[Cluster, ...]:
    """Clusters among the components of ``table``: the ``merged`` ones (touching groups already in the
    washer list) and piles, i.e. components not ``counted`` as a washer or a washer piece, not ``at_border``
    (a component touching the image edge may be a wall or the dark frame of the plate), with at least 1.5x
    ``ref_area_px`` (one washer's area) and at least 0.8 of the smallest washer size wide on their short side
    (a long thin shadow or scratch is no pile). Raster order of the centroids."""
    if len(table) == 0:
        return ()
    cw = table["width"].astype(np.float64)
    ch = table["height"].astype(np.float64)
    area = table["area"].astype(np.float64)
    pile = ~counted & ~merged & ~at_border & (area >= 1.5 * ref_area_px)
    pile &= np.minimum(cw, ch) >= 0.8 * params.size_px[0]
    px_per_mm = params.px_per_mm
    out = []
    for comp in np.flatnonzero(merged | pile):
        a = int(table["area"][comp])
        out.append(
            Cluster(
                kind="touching" if merged[comp] else "pile",
                left=int(table["left"][comp]),
                top=int(table["top"][comp]),
                width=int(table["width"][comp]),
                height=int(table["height"][comp]),
                area_px=a,
                area_mm2=a / (px_per_mm * px_per_mm) if px_per_mm else None,
                x_px=float(table["x_center"][comp]),
                y_px=float(table["y_center"][comp]),
                est_washers=max(2, int(round(a / max(ref_area_px, 1.0)))),
                label=int(comp) + 1,
            )
        )
    out.sort(key=lambda c: (c.y_px, c.x_px, c.label))
    return tuple(out)


def identify(
    image: np.ndarray, params: IdentifyParams | None = None, *, stages: Stages | None = None
) -> Identification:
    """Find the washers in a Mono8 feeder image. See the module docstring for the method. ``stages``
    collects the time of each stage (``cell bench vision``)."""
    params = params or IdentifyParams()
    lap = stages.lap if stages is not None else _no_lap
    if stages is not None:
        stages.start()
    gray = check_gray(image)
    h, w = gray.shape
    k = params.blur_ksize
    src = cv2.GaussianBlur(gray, (k, k), 0) if k > 1 else gray
    lap("blur")
    if params.flatten:
        src = flatten_background(src, params.size_px[1])
    lap("background")
    if params.threshold is None:
        thr, mask = cv2.threshold(src, 0, 255, cv2.THRESH_BINARY_INV | cv2.THRESH_OTSU)
        max_thr = FLAT_LEVEL - int(params.min_contrast_grey)
        if params.flatten and thr > max_thr:  # no dark mode: Otsu split the plate's noise
            thr, mask = cv2.threshold(src, max_thr, 255, cv2.THRESH_BINARY_INV)
        # The clearance check keeps the Otsu mask: what stops a finger is the dark, solid stuff.
        raw_mask = mask
        if params.flatten and params.grey_ring_frac > 0 and thr < FLAT_LEVEL:
            thr = float(min(int(thr + params.grey_ring_frac * (FLAT_LEVEL - thr)), max_thr))
            _, mask = cv2.threshold(src, thr, 255, cv2.THRESH_BINARY_INV)
    else:
        thr, mask = cv2.threshold(src, int(params.threshold), 255, cv2.THRESH_BINARY_INV)
        raw_mask = mask
    # THRESH_BINARY_INV sets pixels > thr to 0, so foreground is "<= thr".
    close_px = params.closing_px()
    if close_px > 1:
        ker = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (close_px, close_px))
        mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, ker)
    lap("threshold")
    table = component_table(mask)
    lap("labelling")
    if len(table) == 0:
        return Identification(float(thr), (), 0, table, (h, w))

    lo, hi = params.size_px
    cw = table["width"].astype(np.float64)
    ch = table["height"].astype(np.float64)
    area = table["area"].astype(np.float64)
    fill = area / (np.pi / 4 * cw * ch)
    size_ok = (cw >= lo) & (cw <= hi) & (ch >= lo) & (ch <= hi)
    square = np.abs(cw / ch - 1) <= params.max_aspect_dev
    fill_ok = (fill >= params.fill_min) & (fill <= params.fill_max)
    at_border = (
        (table["left"] == 0) | (table["top"] == 0) | (table["left"] + cw >= w) | (table["top"] + ch >= h)
    )
    # A washer-sized ring whose box touches the edge is still fitted: whether it is cut is decided from
    # the fitted circle and the image border below, not from the box (a blurred tooth tip or its shadow
    # reaching the last row does not make a whole washer a border piece).
    single = size_ok & square & fill_ok
    mid = 0.5 * (lo + hi)
    ref_area = (
        float(np.median(area[single & ~at_border]))
        if (single & ~at_border).sum() >= 3
        else 0.5 * (params.fill_min + params.fill_max) * np.pi / 4 * mid * mid
    )
    long_side, short_side = np.maximum(cw, ch), np.minimum(cw, ch)
    merged = (
        ~single
        & ~at_border
        & (area >= 1.5 * ref_area)
        & (area <= 4.5 * ref_area)
        & (long_side >= 1.3 * lo)
        & (long_side <= 2.3 * hi)
        & (short_side >= 0.8 * lo)
        & (area / (cw * ch) <= params.fill_max)
    )
    # A piece of a washer at the edge: its uncut side (or both, if the cut is shallow) is washer-sized.
    border_piece = (
        at_border
        & ~single
        & (long_side >= 0.8 * lo)
        & (long_side <= 1.1 * hi)
        & (short_side >= 0.2 * lo)
        & (area >= 0.1 * ref_area)
        & (area <= 1.3 * ref_area)
    )

    i_single = np.flatnonzero(single)
    centers0 = np.stack([table["x_center"][i_single], table["y_center"][i_single]], 1)
    radii0 = (cw[i_single] + ch[i_single]) / 4.0
    lap("filter")
    centers, radii, holes, fit_ok = _fit_circles(src, float(thr), centers0, radii0)
    lap("centre_fit")
    hole_of = dict(zip(i_single.tolist(), holes.tolist(), strict=True))

    reasons: list[list[str]] = [[] for _ in range(len(i_single))]
    # The fitted disc (with the feature margin) must lie inside the image, else it is not seen whole.
    rb = radii * params.border_radius_scale + 0.5
    out = (
        (centers[:, 0] - rb < 0)
        | (centers[:, 1] - rb < 0)
        | (centers[:, 0] + rb > w - 1)
        | (centers[:, 1] + rb > h - 1)
        | (at_border[i_single] & ~fit_ok)  # no circle to judge by: the box says it reaches the edge
    )
    touch = _touching(centers, radii, params.touch_margin_px)
    lap("touching")
    blocked = _clearance_blocked(raw_mask, centers, radii, params.clearance_px, params.clearance_min_area_px)
    lap("clearance")
    # Python bools, not numpy scalars, in the per-washer loop.
    for why, is_out, is_touch, is_blocked in zip(
        reasons, out.tolist(), touch.tolist(), blocked.tolist(), strict=True
    ):
        if is_out:
            why.append("border")
        if is_touch:
            why.append("touching")
        if is_blocked:
            why.append("clearance")

    # Python lists, not numpy scalars, for the per-washer records (indexing a structured array per field and
    # washer cost more than the rest of this stage).
    cols = {name: table[name].tolist() for name in ("left", "top", "width", "height", "area")}
    x_c, y_c, half_long = table["x_center"].tolist(), table["y_center"].tolist(), (long_side / 2).tolist()
    rows: list[tuple] = [
        (comp, x, y, r, tuple(why))
        for comp, (x, y), r, why in zip(
            i_single.tolist(), centers.tolist(), radii.tolist(), reasons, strict=True
        )
    ]
    rows += [
        (comp, x_c[comp], y_c[comp], half_long[comp], ("touching",))
        for comp in np.flatnonzero(merged).tolist()
    ]
    rows += [
        (comp, x_c[comp], y_c[comp], half_long[comp], ("border",))
        for comp in np.flatnonzero(border_piece).tolist()
    ]
    rows.sort(key=lambda r: (r[2], r[1], r[0]))
    left, top, width, height, area_px = (cols[k] for k in ("left", "top", "width", "height", "area"))
    washers = tuple(
        frozen_records(
            Washer,
            _WASHER_FIELDS,
            (
                (
                    i,
                    left[c],
                    top[c],
                    width[c],
                    height[c],
                    area_px[c],
                    x,
                    y,
                    r,
                    not why,
                    why,
                    c + 1,
                    hole_of.get(c, math.nan),
                )
                for i, (c, x, y, r, why) in enumerate(rows)
            ),
        )
    )
    clusters = find_clusters(table, params, ref_area, single | border_piece, merged, at_border)
    lap("result")
    return Identification(float(thr), washers, len(table), table, (h, w), clusters)


def _no_lap(name: str) -> None:
    return None


def match_points(
    centers_xy: np.ndarray, points_xy: np.ndarray, max_dist_px: float
) -> tuple[np.ndarray, np.ndarray]:
    """Greedy nearest matching of detections to points (e.g. truth). Returns (det_index, point_index) arrays
    of matched pairs closer than ``max_dist_px``; each detection and each point is used at most once."""
    c = np.asarray(centers_xy, np.float64).reshape(-1, 2)
    p = np.asarray(points_xy, np.float64).reshape(-1, 2)
    if len(c) == 0 or len(p) == 0:
        return np.zeros(0, int), np.zeros(0, int)
    d = np.hypot(c[:, None, 0] - p[None, :, 0], c[:, None, 1] - p[None, :, 1])
    order = np.argsort(d, axis=None)
    used_c, used_p = np.zeros(len(c), bool), np.zeros(len(p), bool)
    ci, pi = [], []
    for flat in order:
        i, j = divmod(int(flat), len(p))
        if d[i, j] > max_dist_px:
            break
        if used_c[i] or used_p[j]:
            continue
        used_c[i] = used_p[j] = True
        ci.append(i)
        pi.append(j)
    return np.array(ci, int), np.array(pi, int)


def nominal_ring_fill(od_mm: float, id_mm: float) -> float:
    """Fill ratio ``area / (pi/4 w h)`` of an ideal flat ring (a guide for ``fill_min``/``fill_max``)."""
    return 1.0 - (id_mm / od_mm) ** 2 if od_mm > 0 else math.nan
