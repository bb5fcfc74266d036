"""Close-up teeth inspection of a star washer (paper, section IV-E, Algorithm 1).

Pipeline
--------
1. **Segment** on a subsampled copy (``InspectParams.downscale``): Otsu, inverted (the washer is darker than
   the fixture), connected components; among those whose bounding box lies in ``size_px``, ring-like ones
   (centroid in a hole) inside the frame first, then the largest, then the most central.
2. **Centre** by a least-squares (Kasa) circle fit to the edge of the hole (the steepest bright-to-dark
   step), found at full resolution along 240 rays cast from the component centroid; outliers beyond 3
   robust sigmas are dropped and the fit repeated. The hole is a clean circle, unlike the toothed
   silhouette, so the fit is not pulled by teeth or notches. Without a visible hole the centroid is used.
   The tip radius comes from where the ray-to-ray grey-level activity of the teeth band dies out.
3. **Unwrap** (``vision.polar.unwrap``) around that centre out to ``R = tip radius * (1 + tip_margin_frac)``, so
   every tooth ends inside the polar image ``P`` (``n_angles`` rows, ``n_pixels`` columns from
   ``l_ignored = l_ignored_frac * R`` to ``R``).
4. ``P_B = P < Otsu(P)`` (1 = washer) for the ring, cleaned along the angle axis with wrap-around: a closing
   fills zero gaps narrower than ``clean_deg`` and an opening drops one-sided specks of the same size. The
   prototype's strict all-ones test broke on one such pixel at a notch.
5. ``j_last`` = the last column of the ring block whose fraction of ones is >= ``j_last_min_frac``
   (99.5 % by default, i.e. at most 3 of 720 angles may be 0): the tolerant version of the paper's
   "last column with all ones".
6. The teeth band (columns beyond ``j_last``), each ray scaled to a common fixture level, is cut twice
   (``teeth_threshold``): at the histogram valley just above the metal, which keeps the soft shadows of
   raised teeth and the fixture's shading out, and at Otsu, which also takes teeth whose lit faces are
   brighter than that valley. Regions enclosed by dark rims are filled first (``_fill_enclosed``).
7. ``j_right`` by Algorithm 1 (``algorithm1_j_right``, kept faithful and reported as ``j_right_paper``) and by
   a robust variant (``robust_j_right``) that is what the teeth are cut at.
8. Connected components of ``P_R = P_B[:, j_right:]`` of the valley cut, plus any Otsu-cut component the
   valley cut mostly missed; components touching row 0 and the last row are merged (a tooth straddling
   0/360 deg is one tooth). Each gives start/stop angle, angular width, radial length (root circle to tip),
   arc width at mid-length from sub-row edge crossings, and its angle.
9. **Notches and verdict**: a pitch grid is fitted to the tooth angles together with a small centre
   correction (``_centre_from_grid``); empty grid positions are the notches. With a ``ToothNominal`` the
   rotation that best aligns the measured empty positions with the nominal notches is chosen, and each
   departure is named (``Defect``): missing, extra (in a notch or doubled), bent (off the grid by more than
   ``pitch_tol_deg`` or leaning more than ``max_lean_deg`` about its root), narrow/wide, short/long.

Conventions
-----------
Angles are degrees in image coordinates: 0 = +x (columns), increasing towards +y (rows), i.e. clockwise on
screen, folded into [0, 360). Radii and lengths are pixels of the input image unless the name ends in ``_mm``;
mm values need ``InspectParams.px_per_mm`` (the close-up camera's scale at the fixture).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from vision import kernels
from vision.components import component_table
from vision.errors import VisionInputError
from vision.polar import PolarImage, PolarParams, RayOutsideImage, unwrap
from vision.stages import Stages


class NoWasherFound(VisionInputError):
    """No component of washer size in the close-up."""


DEFECT_KINDS = ("missing", "short", "long", "narrow", "wide", "bent", "extra", "count")


@dataclass(frozen=True)
class InspectParams:
    """Parameters of ``inspect_closeup``.

    ``size_px``: (min, max) side of the washer's bounding box in full-resolution px (the paper used 500..600
    at 1360x1024). ``polar``: the fine polar image; its ``l_ignored_frac`` is relative to the unwrap radius.
    ``px_per_mm``: scale at the fixture, ``None`` when uncalibrated (mm fields are then ``None``).
    ``downscale``: integer factor of the copy used for segmentation (accuracy comes from the full-resolution
    steps after it). ``tip_margin_frac``: unwrap radius beyond the measured tip radius. ``clean_deg``: angular
    size of the cleaning closing/opening. ``j_last_min_frac``: fraction of ones a column needs to count as
    "all washer". ``min_tooth_area_frac``: components smaller than this fraction of the median tooth are specks.
    """

    size_px: tuple[float, float] = (200.0, 1000.0)
    polar: PolarParams = field(
        default_factory=lambda: PolarParams(n_angles=720, n_pixels=128, l_ignored_frac=0.6)
    )
    px_per_mm: float | None = None
    downscale: int = 4
    tip_margin_frac: float = 0.06
    clean_deg: float = 1.0
    j_last_min_frac: float = 0.995
    min_tooth_area_frac: float = 0.15

    def __post_init__(self) -> None:
        lo, hi = self.size_px
        if not (0 < lo < hi):
            raise VisionInputError(f"InspectParams.size_px = {self.size_px}: need 0 < min < max")
        if self.px_per_mm is not None and not self.px_per_mm > 0:
            raise VisionInputError(f"InspectParams.px_per_mm = {self.px_per_mm}: must be > 0")
        if not (1 <= self.downscale <= 16):
            raise VisionInputError(f"InspectParams.downscale = {self.downscale}: must be 1..16")
        if not (0.0 <= self.tip_margin_frac <= 0.5):
            raise VisionInputError(
                f"InspectParams.tip_margin_frac = {self.tip_margin_frac}: must be in [0, 0.5]"
            )
        if not (0.5 <= self.j_last_min_frac <= 1.0):
            raise VisionInputError(
                f"InspectParams.j_last_min_frac = {self.j_last_min_frac}: must be in [0.5, 1]"
            )
        if self.polar.n_angles < 180:
            raise VisionInputError(f"InspectParams.polar.n_angles = {self.polar.n_angles}: teeth need >= 180")


@dataclass(frozen=True)
class ToothNominal:
    """Nominal teeth of a part, from the recipe.

    Positions (``notch_positions_deg``) are in the part frame: the inspection finds the part's rotation.
    Width is given in mm (arc width at mid-length, needs ``px_per_mm``) or deg (angular extent); length is the
    radial length seen from above (tip radius - root radius, i.e. ``(od_mm - root_d_mm) / 2`` for bent teeth),
    in mm or px. Each ``None`` skips that check. ``pitch_tol_deg``: allowed offset of a tooth from its grid
    position; ``max_lean_deg``: allowed in-plane skew of a tooth's axis (a bent tooth leans).
    """

    tooth_count: int
    pitch_deg: float
    notch_positions_deg: tuple[float, ...] = ()
    tooth_width_mm: float | None = None
    tooth_width_tol_mm: float = 0.2
    tooth_width_deg: float | None = None
    tooth_width_tol_deg: float = 1.5
    tooth_length_mm: float | None = None
    tooth_length_tol_mm: float = 0.2
    tooth_length_px: float | None = None
    tooth_length_tol_px: float = 6.0
    pitch_tol_deg: float = 2.0
    max_lean_deg: float = 10.0

    def __post_init__(self) -> None:
        if not self.pitch_deg > 0:
            raise VisionInputError(f"ToothNominal.pitch_deg = {self.pitch_deg}: must be > 0")
        n_pos = 360.0 / self.pitch_deg
        if abs(n_pos - round(n_pos)) > 1e-6:
            raise VisionInputError(f"ToothNominal.pitch_deg = {self.pitch_deg}: must divide 360")
        for n in self.notch_positions_deg:
            k = (n % 360.0) / self.pitch_deg
            if abs(k - round(k)) > 1e-6:
                raise VisionInputError(
                    f"ToothNominal.notch_positions_deg: {n} is not on the {self.pitch_deg} deg pitch"
                )
        if self.tooth_count != round(n_pos) - len(
            {round((n % 360.0) / self.pitch_deg) for n in self.notch_positions_deg}
        ):
            raise VisionInputError(
                f"ToothNominal.tooth_count = {self.tooth_count}: does not match {round(n_pos)} pitch positions "
                f"minus {len(self.notch_positions_deg)} notches"
            )

    @property
    def n_positions(self) -> int:
        return round(360.0 / self.pitch_deg)


@dataclass(frozen=True)
class Tooth:
    """One tooth. ``start_deg``/``stop_deg``: angular extent in ``P_R`` (paper's theta_start/theta_stop; stop may
    exceed 360 for a tooth straddling 0 deg), ``width_deg = stop - start``; ``center_deg``: angular centre at
    the tooth's base (a bent tooth pivots there); ``length_px``: root circle to tip; ``width_px``: arc width at
    mid-length (median over the middle half of the tooth); ``lean_deg``: in-plane skew of the tooth's axis,
    positive towards increasing angle; ``tip_radius_px``: outermost radius of the tooth."""

    start_deg: float
    stop_deg: float
    width_deg: float
    length_px: float
    width_mm: float | None
    length_mm: float | None
    center_deg: float
    width_px: float = 0.0
    lean_deg: float = 0.0
    tip_radius_px: float = 0.0
    area_px: int = 0


@dataclass(frozen=True)
class Defect:
    """A departure from the nominal part: ``kind`` in ``DEFECT_KINDS``, at image angle ``position_deg``."""

    kind: str
    position_deg: float
    detail: str


@dataclass(frozen=True, eq=False)
class PolarView:
    """The fine polar image and its binary ``P_B`` (bool, 1 = washer), for overlays and debugging."""

    polar: PolarImage
    binary: np.ndarray
    threshold: float


@dataclass(frozen=True, eq=False)
class Inspection:
    """Result of ``inspect_closeup``. ``verdict`` is ``None`` without a nominal, else "ok" or "defect".

    ``j_last``/``j_right``/``j_right_paper`` are column indices of the polar image (``view.polar``);
    ``root_radius_px``: median outer radius of the ring between teeth; ``grid_phase_deg``: image angle of a pitch
    grid position; ``rotation_deg``: image angle of the part's 0 deg position (needs a nominal with notches).
    """

    tooth_count: int
    teeth: tuple[Tooth, ...]
    notches_deg: tuple[float, ...]
    center_xy_px: tuple[float, float]
    radius_px: float
    j_last: int
    j_right: int
    verdict: str | None
    defects: tuple[Defect, ...]
    polar: PolarImage | None = None
    j_right_paper: int = -1
    hole_radius_px: float = 0.0
    root_radius_px: float = 0.0
    tip_radius_px: float = 0.0
    pitch_deg: float = 0.0
    grid_phase_deg: float = 0.0
    rotation_deg: float | None = None
    px_per_mm: float | None = None
    view: PolarView | None = None

    def to_dict(self) -> dict:
        """JSON-ready summary (the CLI's ``--json`` output)."""

        def r(x: float | None, nd: int = 3) -> float | None:
            return None if x is None else round(float(x), nd)

        return {
            "tooth_count": self.tooth_count,
            "teeth": [
                {
                    "start_deg": r(t.start_deg),
                    "stop_deg": r(t.stop_deg),
                    "width_deg": r(t.width_deg),
                    "center_deg": r(t.center_deg),
                    "length_px": r(t.length_px),
                    "width_px": r(t.width_px),
                    "lean_deg": r(t.lean_deg),
                    "width_mm": r(t.width_mm, 4),
                    "length_mm": r(t.length_mm, 4),
                }
                for t in self.teeth
            ],
            "notches": [r(n) for n in self.notches_deg],
            "center_xy_px": [r(self.center_xy_px[0]), r(self.center_xy_px[1])],
            "radius_px": r(self.radius_px),
            "root_radius_px": r(self.root_radius_px),
            "tip_radius_px": r(self.tip_radius_px),
            "j_last": self.j_last,
            "j_right": self.j_right,
            "j_right_paper": self.j_right_paper,
            "pitch_deg": r(self.pitch_deg),
            "rotation_deg": r(self.rotation_deg),
            "verdict": self.verdict,
            "defects": [
                {"kind": d.kind, "position_deg": r(d.position_deg), "detail": d.detail} for d in self.defects
            ],
        }


# --------------------------------------------------------------------------------------------------------------
# small helpers


def wrap360(a: np.ndarray | float) -> np.ndarray | float:
    return np.mod(a, 360.0)


def angle_diff(a: np.ndarray | float, b: np.ndarray | float) -> np.ndarray | float:
    """Signed smallest difference a - b in [-180, 180)."""
    return np.mod(np.asarray(a) - np.asarray(b) + 180.0, 360.0) - 180.0


def _otsu(values: np.ndarray) -> float:
    v = np.clip(values, 0, 255).astype(np.uint8)
    t, _ = cv2.threshold(v.reshape(-1, 1), 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
    return float(t)


def _median(values) -> float:
    """``np.median`` of a 1-D sequence (the same value, as a float) without its per-call overhead, which
    dominated the per-tooth measurements: sort, then the middle value or the mean of the two middle values
    in the array's own precision (integers in float64, as numpy does)."""
    a = np.asarray(values).ravel()
    if a.dtype.kind in "iub":
        a = a.astype(np.float64)
    n = a.size
    if n == 0:
        return math.nan
    srt = np.sort(a)
    if srt[-1] != srt[-1]:  # NaN sorts last; np.median is NaN then
        return math.nan
    m = n // 2
    return float(srt[m]) if n % 2 else float((srt[m - 1] + srt[m]) / 2)


def _median_sorted(srt: np.ndarray) -> float:
    """:func:`_median` of values already sorted (float64, no NaN)."""
    n = srt.size
    if n == 0:
        return math.nan
    m = n // 2
    return float(srt[m]) if n % 2 else float((srt[m - 1] + srt[m]) / 2)


def _percentile_sorted(srt: np.ndarray, q: float) -> float:
    """``np.percentile(values, 100 * q)`` (its default, linear method) of float64 values already sorted, the
    same float: index ``(n - 1) * q``, and numpy's interpolation, which from the upper neighbour
    subtracts where the weight is >= 0.5. Without numpy's per-call machinery, which cost more than the
    rest of the ring edge's estimate."""
    n = srt.size
    at = (n - 1) * q
    if at >= n - 1:
        return float(srt[-1])
    lo = math.floor(at)
    t = at - lo
    a, b = float(srt[lo]), float(srt[lo + 1])
    d = b - a
    return b - d * (1 - t) if t >= 0.5 else a + d * t


def fit_circle(xy: np.ndarray, *, iterations: int = 3) -> tuple[float, float, float, np.ndarray]:
    """Least-squares (Kasa) circle fit with outlier rejection at 3 robust sigmas.

    Returns ``(cx, cy, r, inliers)``. Needs at least 3 non-collinear points.
    """
    pts = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    keep = np.ones(len(pts), bool)
    cx = cy = r = float("nan")
    for _ in range(iterations):
        p = pts[keep]
        if len(p) < 3:
            raise VisionInputError(f"circle fit: {len(p)} edge points, need >= 3")
        # Normal equations on points relative to their mean (well conditioned): a 3x3 solve instead of
        # lstsq's SVD, which cost more than the rest of the fit.
        m = p.mean(axis=0)
        q = p - m
        a = np.column_stack([2 * q[:, 0], 2 * q[:, 1], np.ones(len(q))])
        b = (q * q).sum(axis=1)
        sol = np.linalg.solve(a.T @ a, a.T @ b)
        ux, uy = float(sol[0]), float(sol[1])
        r = float(math.sqrt(max(sol[2] + ux * ux + uy * uy, 0.0)))
        cx, cy = ux + float(m[0]), uy + float(m[1])
        res = np.hypot(pts[:, 0] - cx, pts[:, 1] - cy) - r
        mad = _median(np.abs(res[keep] - _median(res[keep]))) * 1.4826
        new_keep = np.abs(res) <= max(3.0 * mad, 0.5)
        if np.array_equal(new_keep, keep):
            break
        keep = new_keep
    return cx, cy, r, keep


def grey_histogram(values: np.ndarray) -> np.ndarray:
    """Counts of ``values`` clipped to 0..255 and truncated to whole levels, float64 (256,)."""
    a = np.asarray(values)
    # float32 (the polar images) is clipped and truncated as it is: the same levels as through float64,
    # which holds every float32 exactly, without the copy
    v = np.clip(a if a.dtype == np.float32 else a.astype(np.float64), 0, 255).astype(np.uint8)
    v = v.reshape(len(v), -1) if v.ndim else v.reshape(1, 1)
    # calcHist counts exactly (float32 holds counts up to 2^24) and needs no int64 copy of the values
    return cv2.calcHist([v], [0], None, [256], [0, 256]).ravel().astype(np.float64)


def otsu_eta(values: np.ndarray | None = None, *, hist: np.ndarray | None = None) -> tuple[float, float]:
    """Otsu threshold of ``values`` (grey levels, 256 bins; or their ``grey_histogram``) and its
    separability ``eta = between-class variance / total variance`` (1 = two spikes, 0.75 = a flat
    histogram)."""
    if hist is None:
        hist = grey_histogram(values)
    total = hist.sum()
    if total == 0:
        return 128.0, 0.0
    p = hist / total
    levels = np.arange(256, dtype=np.float64)
    w0 = np.cumsum(p)
    mu = np.cumsum(p * levels)
    mu_t = mu[-1]
    var_t = float((p * (levels - mu_t) ** 2).sum())
    with np.errstate(divide="ignore", invalid="ignore"):
        between = (mu_t * w0 - mu) ** 2 / (w0 * (1.0 - w0))
    between = np.nan_to_num(between[:-1], nan=0.0, posinf=0.0)
    k = int(np.argmax(between))
    return float(k) + 0.5, float(between[k] / var_t) if var_t > 0 else 0.0


def teeth_threshold(band: np.ndarray, hist: np.ndarray | None = None) -> float:
    """Threshold between the metal and everything else in the (lighting-normalised) teeth band.

    The histogram valley just above the dark (metal) mode, searched below the Otsu threshold: the fixture is
    often not one level but a soft shadow or shading next to the part (the lamp's shadows of raised teeth,
    the real fixture's darkening towards the washer) plus the open fixture further out. Otsu puts the cut
    between "metal + shadow" and "open fixture" and makes teeth fat on their shadow side; the first valley
    separates the sharp-edged metal from the soft shadows. Teeth whose faces are lit brighter than that are
    still found from their dark rims (see ``_fill_enclosed``). ``hist``: the band's ``grey_histogram``,
    when the caller has it.
    """
    if hist is None:
        hist = grey_histogram(band)
    t_otsu, _ = otsu_eta(hist=hist)
    hist = cv2.GaussianBlur(hist.reshape(1, -1), (0, 0), 3.0).ravel()
    hi = int(t_otsu)
    if hi < 3:
        return t_otsu
    peak = int(np.argmax(hist[:hi]))
    if hi - peak < 4:
        return t_otsu
    seg = hist[peak + 2 : hi + 1]
    # The middle of the near-flat bottom, not its noisiest bin.
    floor = seg.min() + 0.1 * (hist[peak] - seg.min())
    low = np.flatnonzero(seg <= floor)
    return float(peak + 2 + 0.5 * (low[0] + low[-1])) + 0.5


def _row_background(values: np.ndarray, outer_cols: int = 4) -> np.ndarray:
    """Fixture level per ray: median of the outermost samples, then a running median over 15 rays."""
    # np.median per ray, as the middle of the sorted few (or the mean of the two middle ones, in the values'
    # own precision, as numpy takes it): numpy's median machinery cost more than the sort
    srt = np.sort(values[:, -outer_cols:], axis=1)
    m = outer_cols // 2
    bg = srt[:, m] if outer_cols % 2 else (srt[:, m - 1] + srt[:, m]) / 2
    padded = np.concatenate([bg[-7:], bg, bg[:7]])
    windows = np.lib.stride_tricks.sliding_window_view(padded, 15)
    return np.maximum(np.partition(windows, 7, axis=1)[:, 7], 1.0)


def _morph_angle(binary: np.ndarray, k_rows: int) -> np.ndarray:
    """Closing then opening along axis 0 (angles) with wrap-around, kernel ``k_rows`` x 1."""
    if k_rows < 2:
        return binary
    pad = k_rows
    b = np.concatenate([binary[-pad:], binary, binary[:pad]])
    # closing, then opening
    b = _lines(b, ((k_rows, 0, True), (k_rows, 0, False), (k_rows, 0, False), (k_rows, 0, True)))
    return b[pad:-pad]


def _window(b: np.ndarray, k: int, axis: int, extreme) -> np.ndarray:
    """Dilation (``np.maximum``) or erosion (``np.minimum``) of a boolean image by a line of ``k`` pixels
    (odd, centred) along ``axis``; the window is clipped at the image edges.

    The same pixels as ``cv2.dilate``/``cv2.erode`` with a ``k`` x 1 kernel and a replicated or the default
    border (an edge pixel already lies in the clipped window, so repeating it changes no maximum or
    minimum), in a few shifted array operations: OpenCV's filter set-up cost more than the filtering on
    these small polar images. The array version of ``vision/_kernels.c``'s ``line_morph`` (:func:`_lines`),
    which inspect uses; ``tests/test_vision_kernels.py`` compares the two."""
    out = b.copy()
    n = b.shape[axis]
    for d in range(1, min(k // 2, n - 1) + 1):
        lo = [slice(None)] * b.ndim
        hi = [slice(None)] * b.ndim
        lo[axis], hi[axis] = slice(d, None), slice(None, -d)
        extreme(out[tuple(lo)], b[tuple(hi)], out=out[tuple(lo)])
        extreme(out[tuple(hi)], b[tuple(lo)], out=out[tuple(hi)])
    return out


def _lines(b: np.ndarray, ops: tuple[tuple[int, int, bool], ...]) -> np.ndarray:
    """The dilations and erosions ``ops`` (``(k, axis, is_max)``: :func:`_window` with ``np.maximum`` or
    ``np.minimum``) of the boolean image ``b``, one after the other, in one compiled call: the shifted array
    operations and their temporaries were a tenth of inspect."""
    src = np.ascontiguousarray(b, dtype=np.bool_)
    out = np.empty_like(src)
    h, w = src.shape
    kernels.line_morph(
        src.view(np.uint8), h, w, tuple((int(k), int(a), int(m)) for k, a, m in ops), out.view(np.uint8)
    )
    return out


# --------------------------------------------------------------------------------------------------------------
# j_last and j_right


def j_last_index(binary: np.ndarray, min_frac: float = 0.995) -> int:
    """Last column of the ring block whose fraction of washer pixels is >= ``min_frac``.

    The ring block is the run of such columns that contains the column with the most ones; with
    ``min_frac = 1`` this is the paper's definition (last all-ones column). Raises when no column qualifies.
    """
    frac = binary.mean(axis=0)
    ok = frac >= min_frac
    if not ok.any():
        raise VisionInputError(
            f"teeth: no polar column is >= {min_frac:.1%} washer (best {frac.max():.1%}): the ring is not closed "
            "(wrong threshold or centre?)"
        )
    j = int(np.argmax(frac))
    if not ok[j]:
        j = int(np.flatnonzero(ok)[0])
    while j + 1 < len(ok) and ok[j + 1]:
        j += 1
    return j


def algorithm1_j_right(binary: np.ndarray, j_last: int) -> int:
    """Algorithm 1 of the paper, as printed (its text is partly garbled; this is the reading used).

    ``P_teeth = P_B[:, j_last+1:]``; ``f`` starts at -1 and becomes, over all rows, the largest column index of
    a row's first 0-pixel (rows without a 0 leave it unchanged); ``j_right = j_last + f``. It assumes the
    polar image ends at the tooth tips (the paper's ``r = h/2``), so rows through a tooth carry no 0; a single
    row that ends late (a rounded tip corner, a notch edge, one noisy pixel) moves ``j_right`` outwards,
    which is why ``robust_j_right`` exists.
    """
    p_teeth = binary[:, j_last + 1 :]
    f = -1
    for i in range(p_teeth.shape[0]):
        row = p_teeth[i]
        for j in range(row.shape[0]):
            if not row[j]:
                if j > f:
                    f = j
                break
    return j_last + f


def algorithm1_j_right_vectorised(binary: np.ndarray, j_last: int) -> int:
    """Same result as ``algorithm1_j_right`` without the Python loops (used in ``inspect_closeup``)."""
    p_teeth = binary[:, j_last + 1 :]
    has_zero = ~p_teeth.all(axis=1)
    if not has_zero.any():
        return j_last - 1
    return j_last + int(np.argmin(p_teeth[has_zero], axis=1).max())


def _fill_enclosed(band: np.ndarray, k_rows: int = 3, k_cols: int = 5) -> np.ndarray:
    """Set to 1 the regions of ``band`` enclosed by washer pixels (not reaching its last column, the
    outside). A tooth whose face is lit brighter than the threshold but outlined by a dark rim (bevelled
    edges turn away from the lamp) is then solid again. The outline is closed first (``k_rows`` x
    ``k_cols``) so a rim broken by a pixel or two still encloses."""
    n = band.shape[0]
    pad = k_rows  # rows wrap around (0 deg follows 360 deg); image borders would bias the closing
    wrapped = np.concatenate([band[-pad:], band, band[:pad]])
    # closing by the k_rows x k_cols rectangle: a rectangle's dilation (erosion) is its rows' then columns'
    closed = _lines(
        wrapped, ((k_rows, 0, True), (k_cols, 1, True), (k_rows, 0, False), (k_cols, 1, False))
    ).view(np.uint8)
    # One extra zero column outside the band joins every outside region; flood it from there.
    padded = np.zeros((closed.shape[0], closed.shape[1] + 1), np.uint8)
    padded[:, :-1] = closed
    mask = np.zeros((padded.shape[0] + 2, padded.shape[1] + 2), np.uint8)
    cv2.floodFill(padded, mask, (padded.shape[1] - 1, 0), 2, flags=4)
    # Everything the outside does not reach is washer (this keeps the closing only where it seals).
    return band | (padded[pad : pad + n, :-1] != 2)


def _first_zero(binary: np.ndarray, start: int) -> np.ndarray:
    """Per row, offset of the first 0 at or after column ``start`` (row length if none)."""
    sub = binary[:, start:]
    has_zero = ~sub.all(axis=1)
    first = np.argmin(sub, axis=1)
    return np.where(has_zero, first, sub.shape[1])


def robust_j_right(binary: np.ndarray, j_last: int) -> tuple[int, float]:
    """Robust ``j_right``: the ring's outer edge from the rows between teeth, plus a margin.

    Per row, the first 0 beyond ``j_last`` is the ring edge (between teeth) or a tooth's tip (through a
    tooth); the two groups are split by Otsu on those positions. The 90th percentile of the between-teeth
    group (so a few rows along tooth flanks and root fillets do not count) plus 15 % of the root-to-tip gap
    (at least 2 columns) is ``j_right``. Returns ``(j_right, root_col)`` where ``root_col`` is the median
    edge column (fractional: the edge lies half a sample before the first 0).
    """
    start = j_last + 1
    first = _first_zero(binary, start).astype(np.float64)
    if first.max() - first.min() < 2:
        raise VisionInputError("teeth: no teeth beyond the ring in the polar image")
    split = _otsu(first * (250.0 / max(first.max(), 1.0))) * max(first.max(), 1.0) / 250.0
    gap = first[first <= split]
    teeth = first[first > split]
    if len(gap) == 0 or len(teeth) == 0:
        raise VisionInputError("teeth: cannot tell teeth from the ring edge in the polar image")
    gap = np.sort(gap)
    root = _median_sorted(gap)
    edge = _percentile_sorted(gap, 0.9)
    tip = _median(teeth)
    margin = max(2.0, 0.15 * (tip - root))
    j_right = int(round(start + edge + margin))
    return min(j_right, binary.shape[1] - 2), start + root - 0.5


# --------------------------------------------------------------------------------------------------------------
# teeth as components of P_R


def _components_wrapped(p_r: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """Connected components (8-connected) of ``p_r`` with rows wrapping around.

    Returns, per component, ``(rows, cols)`` where rows of a component straddling row 0 are unwrapped into a
    contiguous range (they may be negative). Components in order of their smallest label, each component's
    pixels in raster order.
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

    # Across the seam, the last row touches the first one at the same column and one column either side
    # (slices, not np.roll: no copies of the whole row with a wrapped end cleared afterwards).
    top, bottom = labels[0], labels[-1]
    pairs: set[tuple[int, int]] = set()
    for t, b in ((top, bottom), (top[1:], bottom[:-1]), (top[:-1], bottom[1:])):
        both = (t > 0) & (b > 0)
        if both.any():
            pairs.update(zip(t[both].tolist(), b[both].tolist(), strict=True))
    for la, lb in pairs:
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
    # Component boundaries as Python ints: slicing is cheaper than np.split's per-piece bookkeeping.
    bounds = [0, *(np.flatnonzero(roots[1:] != roots[:-1]) + 1).tolist(), len(roots)]
    out = []
    for lo, hi in zip(bounds[:-1], bounds[1:], strict=True):
        if hi <= lo:
            continue
        r_, c_ = rows[lo:hi], cols[lo:hi]
        # The stable sort keeps raster order within a component: its rows are non-decreasing.
        if r_[0] == 0 and r_[-1] == n_rows - 1:
            # Straddles the seam: place the rows of the lower half before row 0.
            present = np.zeros(n_rows, bool)
            present[r_] = True
            empty = np.flatnonzero(~present)
            if len(empty):
                cut = empty[-1]  # rows after the last empty row belong before row 0
                r_ = np.where(r_ > cut, r_ - n_rows, r_)
        out.append((r_, c_))
    return out


def _seam_rows(rows: np.ndarray, n_rows: int) -> np.ndarray:
    """``np.mod(rows, n_rows)`` for the rows of :func:`_components_wrapped` (in ``(-n_rows, n_rows)``: a
    component straddling the seam has rows before row 0), by an addition where one is negative: numpy's
    integer remainder divides every element, which cost more than the gathers it indexes."""
    return rows + n_rows * (rows < 0)


def _measure_teeth(
    pieces: list[tuple[np.ndarray, np.ndarray, int, float]],
    *,
    j_right: int,
    radii: np.ndarray,
    step_px: float,
    deg_per_row: float,
    root_r: float,
    values: np.ndarray,
    binaries: tuple[np.ndarray, ...],
) -> list[dict]:
    """Geometry of each tooth from its pixels in ``P_R``, all teeth at once.

    ``pieces``: per tooth ``(rows, cols, b, thr)``: its pixels (``cols`` relative to ``j_right``), which of
    ``binaries`` (P_B cuts) it was found on and that cut's threshold. ``values``: the (lighting-normalised)
    polar image.

    Per tooth: its angular extent, tip radius and length from its pixels; per column (radius) in the middle
    of its radial extent (clear of the root cut and of the rounded tip), the two side edges at sub-row
    precision, where the grey level crosses the threshold between the outermost washer row and its outside
    neighbour (linear interpolation): one row is 0.5 deg at 720 angles (about 2 px at the root), too coarse
    for widths and offsets alone. Width is the median over those columns of the edge distance (arc length),
    the angle the mean of the edge midpoints.

    Speed (issue 9): the teeth are padded to one (tooth, row, column) block so every step is one array
    operation for all of them; about 40 small numpy calls per tooth were the largest cost of inspect. The
    results equal the one-tooth-at-a-time version up to summation order (tests/test_vision_fast_path.py).
    """
    n_t = len(pieces)
    if n_t == 0:
        return []
    n_ang = values.shape[0]
    sizes = np.array([len(p[0]) for p in pieces])
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    all_r = np.concatenate([p[0] for p in pieces])
    all_c = np.concatenate([p[1] for p in pieces])
    r_lo, r_hi = np.minimum.reduceat(all_r, starts), np.maximum.reduceat(all_r, starts)
    c_lo = j_right + np.minimum.reduceat(all_c, starts)
    c_hi = j_right + np.maximum.reduceat(all_c, starts)  # a component's columns are contiguous
    row_mean = np.add.reduceat(all_r, starts) / sizes
    which = np.array([p[2] for p in pieces])
    thr = np.array([p[3] for p in pieces], np.float64)[:, None]
    tip_r = radii[c_hi] + 0.5 * step_px
    length = tip_r - root_r
    # Row i samples the ray at i * deg_per_row: the extent runs half a row beyond the outer rows.
    start_deg = (r_lo - 0.5) * deg_per_row
    stop_deg = (r_hi + 0.5) * deg_per_row

    n_c = int((c_hi - c_lo).max()) + 1
    cc = c_lo[:, None] + np.arange(n_c)  # (T, C) absolute columns
    valid_c = cc <= c_hi[:, None]
    cc = np.minimum(cc, len(radii) - 1)
    col_r = radii[cc]
    keep = valid_c & (col_r >= (root_r + 0.2 * length)[:, None]) & (col_r <= (root_r + 0.8 * length)[:, None])
    keep |= valid_c & ~keep.any(axis=1)[:, None]
    # Rows of the window: one outside the tooth's extent on each side.
    n_r = int((r_hi - r_lo).max()) + 3
    k = np.arange(n_r)
    win0 = r_lo - 1
    idx = np.mod(win0[:, None] + k, n_ang)  # (T, R)
    interior = (k >= 1) & (k[None, :] <= (r_hi - r_lo + 1)[:, None])  # (T, R)
    # One flat index of the (T, R, C) window into the polar images, taken from each (no stacked copy of
    # the whole cuts: the windows are a few thousand samples of them)
    at = idx[:, :, None] * values.shape[1] + cc[:, None, :]
    patch = values.ravel().take(at)  # (T, R, C)
    inside = binaries[0].ravel().take(at)
    for b in range(1, len(binaries)):
        np.copyto(inside, binaries[b].ravel().take(at), where=(which == b)[:, None, None])
    inside &= interior[:, :, None]
    inside &= keep[:, None, :]
    sel = inside.any(axis=1)  # (T, C): columns measured
    first = np.argmax(inside, axis=1)
    last = n_r - 1 - np.argmax(inside[:, ::-1], axis=1)
    t_i, c_i = np.arange(n_t)[:, None], np.arange(n_c)[None, :]
    p_in_l, p_out_l = patch[t_i, first, c_i], patch[t_i, first - 1, c_i]
    p_in_r, p_out_r = patch[t_i, last, c_i], patch[t_i, np.minimum(last + 1, n_r - 1), c_i]
    f_l = np.clip((p_out_l - thr) / np.maximum(p_out_l - p_in_l, 1e-6), 0.0, 1.0)
    f_r = np.clip((p_out_r - thr) / np.maximum(p_out_r - p_in_r, 1e-6), 0.0, 1.0)
    # Edge positions in rows (row centres at integers): the crossing lies between the two samples.
    left_row = win0[:, None] + (first - 0.5 - (f_l - 0.5))
    right_row = win0[:, None] + (last + 0.5 + (f_r - 0.5))
    w_arc = np.where(sel, np.maximum(right_row - left_row, 0.0) * col_r, np.inf)
    n_sel = sel.sum(axis=1)
    has = n_sel > 0
    srt = np.sort(w_arc, axis=1)
    m = n_sel // 2
    hi_mid = srt[np.arange(n_t), m.clip(0, n_c - 1)]
    lo_mid = srt[np.arange(n_t), (m - 1).clip(0, n_c - 1)]
    med = np.where(n_sel % 2 == 1, hi_mid, (lo_mid + hi_mid) / 2)
    width_px = np.where(has, med * math.radians(deg_per_row), 0.0)
    denom = np.maximum(n_sel, 1)
    mid_rows = (np.where(sel, 0.5 * (left_row + right_row), 0.0).sum(axis=1) / denom) * deg_per_row
    center_deg = np.where(has, mid_rows, row_mean * deg_per_row)
    r_mid = np.where(has, np.where(sel, col_r, 0.0).sum(axis=1) / denom, 0.5 * (root_r + tip_r))
    keys = ("start_deg", "stop_deg", "center_deg", "length_px", "width_px", "r_mid", "tip_r", "area")
    cols = (start_deg, stop_deg, center_deg, length, width_px, r_mid, tip_r, sizes)
    return [dict(zip(keys, vals, strict=True)) for vals in zip(*(c.tolist() for c in cols), strict=True)]


# --------------------------------------------------------------------------------------------------------------
# segmentation and centre


def _segment(img: np.ndarray, params: InspectParams) -> tuple[float, float, float, float]:
    """Coarse washer on a downscaled copy: ``(cx, cy, half_size_px, threshold)`` in full-resolution px."""
    s = params.downscale
    # Plain subsampling: ten times cheaper than INTER_AREA and the coarse washer needs no more.
    small = np.ascontiguousarray(img[s // 2 :: s, s // 2 :: s]) if s > 1 else img
    t, binary = cv2.threshold(small, 0, 255, cv2.THRESH_BINARY_INV + cv2.THRESH_OTSU)
    table = component_table(binary)
    lo, hi = params.size_px[0] / s, params.size_px[1] / s
    w, h = table["width"], table["height"]
    cand = np.flatnonzero((w >= lo) & (w <= hi) & (h >= lo) & (h <= hi))
    if len(cand) == 0:
        seen = (
            f"largest component {int(np.maximum(w, h).max()) * s} px" if len(table) else "no dark component"
        )
        raise NoWasherFound(
            f"close-up: no washer with a bounding box of {params.size_px[0]:g}..{params.size_px[1]:g} px ({seen})"
        )
    cents = np.stack([table["x_center"], table["y_center"]], 1)
    centre = np.array([small.shape[1] / 2, small.shape[0] / 2])
    dist = np.hypot(*(cents[cand] - centre).T)
    area = table["area"][cand].astype(np.float64)
    # A washer is a ring (its centroid falls in the hole) and lies inside the frame; a dark, vignetted
    # corner or a fixture edge is neither. Among those: the largest, then the most central.
    ci = np.clip(np.round(cents[cand]).astype(int), 0, [small.shape[1] - 1, small.shape[0] - 1])
    ring = binary[ci[:, 1], ci[:, 0]] == 0
    left, top = table["left"][cand], table["top"][cand]
    inside = (left > 0) & (top > 0) & (left + w[cand] < small.shape[1]) & (top + h[cand] < small.shape[0])
    best = cand[np.lexsort((dist, -np.round(area / area.max(), 1), ~inside, ~ring))[0]]
    cx, cy = cents[best]
    half = max(w[best], h[best]) / 2
    # Sample (i, j) of the subsampled copy is pixel (s*i + s//2, s*j + s//2).
    return cx * s + s // 2, cy * s + s // 2, half * s, float(t)


def _refine_centre(
    img: np.ndarray, cx: float, cy: float, half: float, thr: float
) -> tuple[float, float, float, float]:
    """Circle fit to the hole edge; returns ``(cx, cy, hole_r, tip_r_upper)`` (full-res px)."""
    r_max = half * 1.25
    n_pix = int(math.ceil(r_max / 2.0))  # 2 px steps; the edge is interpolated between samples
    coarse = PolarParams(n_angles=240, n_pixels=n_pix, l_ignored_frac=0.0)  # 1.5 deg: plenty for a circle fit
    pol = unwrap(img, (cx, cy), r_max, coarse, outside="mask")
    # samples outside the image read as bright fixture (none are, most of the time: then no copy)
    vals = pol.values if pol.valid.all() else np.where(pol.valid, pol.values, 255.0)
    dark = vals < thr
    radii = coarse.radii_px(r_max)
    theta = np.radians(coarse.angles_deg())
    hole_r = 0.0
    if not dark[:, 0].any() and dark.any(axis=1).all():
        # Rays start in the (bright) hole. Its edge is the steepest bright-to-dark step before (or just
        # after) the first dark sample: a gradient, not a threshold, so a ring lit unevenly by the lamp
        # does not move the edge.
        n_rays, n_s = vals.shape
        first = np.argmax(dark, axis=1)
        grad = np.full((n_rays, n_s), np.inf)
        grad[:, 1:-1] = vals[:, 2:] - vals[:, :-2]
        cols = np.arange(n_s)[None, :]
        grad[cols > np.minimum(first + 2, n_s - 2)[:, None]] = np.inf
        grad[:, :2] = np.inf
        k = np.argmin(grad, axis=1)
        rows = np.arange(n_rays)
        g0, g1, g2 = grad[rows, k - 1], grad[rows, k], grad[rows, np.minimum(k + 1, n_s - 1)]
        denom = g0 - 2 * g1 + g2
        ok = np.isfinite(g0) & np.isfinite(g2) & (k >= 2)
        safe = ok & (np.abs(denom) > 1e-9)
        sub = np.zeros(n_rays)
        sub[safe] = 0.5 * (g0[safe] - g2[safe]) / denom[safe]
        r_edge = radii[k] + np.clip(sub, -1.0, 1.0) * (radii[1] - radii[0])
        x = cx + r_edge * np.cos(theta)
        y = cy + r_edge * np.sin(theta)
        if ok.sum() >= 20:
            fx, fy, fr, inl = fit_circle(np.column_stack([x[ok], y[ok]]))
            if inl.mean() > 0.5 and 0 < fr < half:
                cx, cy, hole_r = fx, fy, fr
            else:
                hole_r = _median(r_edge[ok])
    # Tip radius from texture, not from a threshold: through the teeth band the grey level changes from
    # ray to ray (tooth, gap, tooth), beyond the tips only slowly (lighting) or by noise. The tip is where
    # that angular activity falls to a quarter of its peak above the outermost columns' level. This holds
    # for dark teeth on a shaded fixture (the real close-up) and for grey teeth with dark rims alike.
    d_rows = max(1, round(coarse.n_angles * 4.0 / 360.0))
    activity = np.abs(np.roll(vals, d_rows, axis=0) - vals).mean(axis=0)
    n_out = max(3, len(activity) // 10)
    quiet = _median(activity[-n_out:])
    peak = float(activity.max())
    above = np.flatnonzero(activity > quiet + 0.25 * (peak - quiet))
    tip_from_centre = radii[above[-1]] if len(above) else r_max / 1.25
    # Distance from the refined centre: shift by the centre correction along the worst direction.
    tip_upper = float(tip_from_centre + math.hypot(cx - pol.center_xy[0], cy - pol.center_xy[1]))
    return cx, cy, hole_r, tip_upper


def _grid_phase(centers_deg: np.ndarray, pitch_deg: float) -> float:
    """Image angle of a pitch-grid position that best fits the tooth centres (circular mean, inliers only)."""
    z = np.exp(1j * np.radians(centers_deg) * (360.0 / pitch_deg))
    phase = np.angle(z.mean()) * pitch_deg / (2 * math.pi)
    for _ in range(2):
        dev = angle_diff(centers_deg - phase, np.round((centers_deg - phase) / pitch_deg) * pitch_deg)
        inl = np.abs(dev) < pitch_deg / 6
        if inl.sum() == 0:
            break
        phase = phase + _median(dev[inl])
    return float(wrap360(phase)) % pitch_deg


def _centre_from_grid(
    centers_deg: np.ndarray,
    r_px: np.ndarray,
    pitch_deg: float,
    phase_deg: float,
    *,
    max_shift_frac: float = 0.03,
) -> tuple[float, float, np.ndarray] | None:
    """Centre correction ``(dx, dy, angle corrections deg)`` that puts the teeth best on their pitch grid.

    Seen from a centre off by ``d``, a tooth at radius ``r`` appears turned by ``(-dx sin t + dy cos t) / r``
    rad. The hole fit can be off by a pixel or two (shading on the hole's inner wall), which at the teeth
    is a few tenths of a degree, the size of a bent tooth's offset. Solved by least squares together with
    the grid phase, dropping outliers (bent or displaced teeth) at 3 robust sigmas; ``None`` with fewer than
    6 teeth or a shift above ``max_shift_frac`` of the radius (then the hole fit stands).
    """
    if len(centers_deg) < 6:
        return None
    th = np.radians(centers_deg)
    k = np.round(angle_diff(centers_deg, phase_deg) / pitch_deg)
    resid = angle_diff(centers_deg, k * pitch_deg + phase_deg)  # deg, near 0
    deg = 180.0 / math.pi
    a = np.column_stack([np.ones(len(th)), -np.sin(th) / r_px * deg, np.cos(th) / r_px * deg])
    keep = np.ones(len(th), bool)
    sol = np.zeros(3)
    for _ in range(3):
        sol, *_ = np.linalg.lstsq(a[keep], resid[keep], rcond=None)
        res = resid - a @ sol
        mad = 1.4826 * _median(np.abs(res[keep])) + 1e-3
        new_keep = np.abs(res) <= 3.0 * mad
        if new_keep.sum() < 6 or np.array_equal(new_keep, keep):
            break
        keep = new_keep
    dx, dy = float(sol[1]), float(sol[2])
    if math.hypot(dx, dy) > max_shift_frac * _median(r_px):
        return None
    return dx, dy, a[:, 1] * dx + a[:, 2] * dy


def _estimate_pitch(centers_deg: np.ndarray) -> float:
    """Pitch from the spacing of neighbouring teeth, snapped to a divisor of 360."""
    c = np.sort(centers_deg)
    d = np.diff(np.concatenate([c, c[:1] + 360.0]))
    base = _median(d)
    return 360.0 / max(1, round(360.0 / base))


# --------------------------------------------------------------------------------------------------------------
# the inspection


def inspect_closeup(
    image: np.ndarray,
    params: InspectParams | None = None,
    nominal: ToothNominal | None = None,
    *,
    stages: Stages | None = None,
) -> Inspection:
    """Find and measure the teeth of the washer in a close-up (see the module docstring for the method).

    ``image``: 2-D uint8 grey image (washer darker than the fixture). Raises ``VisionInputError`` (or
    ``NoWasherFound``) on bad input, with the reason. ``stages`` collects the time of each stage.
    """
    params = params or InspectParams()
    lap = stages.lap if stages is not None else (lambda name: None)
    if stages is not None:
        stages.start()
    img = np.asarray(image)
    if img.ndim != 2 or img.dtype != np.uint8:
        raise VisionInputError(f"close-up: expected a 2-D uint8 grey image, got {img.dtype} {img.shape}")
    if min(img.shape) < 32:
        raise VisionInputError(f"close-up: image {img.shape[1]}x{img.shape[0]} is too small")

    cx0, cy0, half, thr0 = _segment(img, params)
    lap("segment")
    cx, cy, hole_r, tip_upper = _refine_centre(img, cx0, cy0, half, thr0)
    lap("centre")
    radius = tip_upper * (1.0 + params.tip_margin_frac)
    try:
        pol = unwrap(img, (cx, cy), radius, params.polar)
    except RayOutsideImage as exc:
        raise VisionInputError(f"close-up: washer too close to the image border ({exc})") from exc
    lap("polar")

    thr = _otsu(pol.values)
    n_ang = params.polar.n_angles
    deg_per_row = 360.0 / n_ang
    k_rows = max(3, int(round(params.clean_deg / deg_per_row)) | 1)  # odd: an even kernel shifts the image
    binary = _morph_angle(pol.values < thr, k_rows)
    j_last = j_last_index(binary, params.j_last_min_frac)
    # The teeth band is re-thresholded on its own (teeth vs fixture, without the hole and the dark ring
    # pulling Otsu down; see teeth_threshold), cleaned the same way, and its enclosed highlights filled.
    bg_rows = _row_background(pol.values)
    gain = _median(bg_rows) / bg_rows[:, None]  # flattens lighting that varies around the part
    norm_vals = pol.values * gain
    band_vals = norm_vals[:, j_last + 1 :]  # the same products as the band's own, computed once
    n_ang = params.polar.n_angles
    # Two cuts of the teeth band (see teeth_threshold): at the valley above the metal, which keeps the soft
    # shadows out, and at Otsu, which also takes teeth whose lit faces are brighter than that valley. Each
    # tooth is measured on the first where it is solid there, else on the second.
    band_hist = grey_histogram(band_vals)
    thr_valley = teeth_threshold(band_vals, band_hist)
    thr_otsu = max(otsu_eta(hist=band_hist)[0], thr_valley)
    k_fill = max(3, k_rows | 1)
    # Fill first: the angular opening would erase the thin dark rims that outline a brightly lit tooth.
    band_v = _morph_angle(_fill_enclosed(band_vals < thr_valley, k_rows=k_fill), k_rows)
    band_o = _morph_angle(_fill_enclosed(band_vals < thr_otsu, k_rows=k_fill), k_rows)
    ring_part = binary[:, : j_last + 1]
    binary = np.concatenate([ring_part, band_v], axis=1)
    binary_o = np.concatenate([ring_part, band_o], axis=1)
    thr_teeth = thr_valley
    radii = params.polar.radii_px(radius)
    step = float(radii[1] - radii[0])
    # The ring edge between teeth from the valley cut (shadows next to the root would push it out).
    j_right, root_col = robust_j_right(binary, j_last)
    root_r = float(np.interp(root_col, np.arange(len(radii)), radii))

    # The paper's algorithm on its own terms: polar image ending at the tip radius.
    tip_col = int(np.searchsorted(radii, tip_upper))
    j_right_paper = algorithm1_j_right_vectorised(binary[:, :tip_col], j_last)
    lap("threshold")

    # Teeth of the valley cut; a component of the Otsu cut that is mostly not in the valley cut is a tooth
    # with a bright face, and replaces the rim fragments of it that the valley cut found.
    pieces: dict[int, tuple[np.ndarray, np.ndarray, int, float]] = {}  # rows, cols, cut, threshold
    lab_v = np.zeros((n_ang, binary.shape[1] - j_right), np.int32)  # labels of P_R (columns from j_right)
    comps_v = _components_wrapped(binary[:, j_right:])
    if comps_v:
        # All components painted at once (they do not overlap): label i on the pixels of the i-th.
        sizes_v = [len(r_) for r_, _ in comps_v]
        ids = np.repeat(np.arange(1, len(comps_v) + 1, dtype=np.int32), sizes_v)
        rr = np.concatenate([r_ for r_, _ in comps_v])
        lab_v[_seam_rows(rr, n_ang), np.concatenate([c_ for _, c_ in comps_v])] = ids
    for i, (r_, c_) in enumerate(comps_v, start=1):
        pieces[i] = (r_, c_, 0, thr_valley)
    chosen = binary.copy()
    comps_o = _components_wrapped(binary_o[:, j_right:])
    if comps_o:
        # The share of each Otsu component under the valley cut, all components in one gather.
        sizes_o = np.array([len(r_) for r_, _ in comps_o])
        under_all = lab_v[
            _seam_rows(np.concatenate([r_ for r_, _ in comps_o]), n_ang),
            np.concatenate([c_ for _, c_ in comps_o]),
        ]
        starts_o = np.concatenate([[0], np.cumsum(sizes_o)[:-1]])
        share = np.add.reduceat(under_all > 0, starts_o) / sizes_o
        comps_o = [comp for comp, sh in zip(comps_o, share.tolist(), strict=True) if sh < 0.5]
    for extra, (r_, c_) in enumerate(comps_o, start=1):
        under = lab_v[_seam_rows(r_, n_ang), c_]
        for i in np.unique(under[under > 0]).tolist():
            pieces.pop(i, None)
        # Its tip is the outermost dark rim the valley cut saw, where there is one: the Otsu cut also takes
        # the shadow beyond the tip.
        rim_cols = c_[under > 0]
        if len(rim_cols) and rim_cols.max() > _median(c_):
            keep = c_ <= rim_cols.max() + 1
            r_, c_ = r_[keep], c_[keep]
        pieces[-extra] = (r_, c_, 1, thr_otsu)
        chosen[_seam_rows(r_, n_ang), c_ + j_right] = True
    binary_v, binary = binary, chosen
    measured = _measure_teeth(
        list(pieces.values()),
        j_right=j_right,
        radii=radii,
        step_px=step,
        deg_per_row=deg_per_row,
        root_r=root_r,
        values=norm_vals,
        binaries=(binary_v, binary_o),
    )
    if measured:
        med_area = _median([m["area"] for m in measured])
        measured = [m for m in measured if m["area"] >= params.min_tooth_area_frac * med_area]
    ppm = params.px_per_mm
    measured.sort(key=lambda m: m["center_deg"] % 360.0)
    centers = np.array([m["center_deg"] % 360.0 for m in measured])
    if len(measured) >= 2:
        pitch = nominal.pitch_deg if nominal else _estimate_pitch(centers)
        phase = _grid_phase(centers, pitch)
        shift = _centre_from_grid(centers, np.array([m["r_mid"] for m in measured]), pitch, phase)
        if shift is not None:
            # Angles as seen from the corrected centre; the grid is refitted on them.
            dx, dy, corr_deg = shift
            for m, c in zip(measured, corr_deg, strict=True):
                m["center_deg"] -= c
                m["start_deg"] -= c
                m["stop_deg"] -= c
            cx, cy = cx + dx, cy + dy
            centers = np.array([m["center_deg"] % 360.0 for m in measured])
            phase = _grid_phase(centers, pitch)
    else:
        pitch = nominal.pitch_deg if nominal else 0.0
        phase = float(centers[0] % pitch) if len(measured) == 1 and pitch else 0.0
    # Lever arm of a lean: at least 0.4 of the typical tooth length, so a short tooth's few columns do not
    # turn a small offset into a large lean.
    min_lever = 0.4 * _median([m["length_px"] for m in measured]) if measured else 1.0
    teeth = []
    for m in measured:
        start = m["start_deg"] % 360.0
        # Lean: a tooth pivots about its root on the pitch grid, so its mid-length centre's offset from the
        # grid line, over the radial distance from the root circle, is the skew of its axis.
        lean = 0.0
        if pitch > 0:
            dev = float(angle_diff(m["center_deg"] - phase, round((m["center_deg"] - phase) / pitch) * pitch))
            lever = max(m["r_mid"] - root_r, min_lever, 1e-6)
            lean = math.degrees(math.atan2(math.radians(dev) * m["r_mid"], lever))
        teeth.append(
            Tooth(
                start_deg=start,
                stop_deg=start + (m["stop_deg"] - m["start_deg"]),
                width_deg=m["stop_deg"] - m["start_deg"],
                length_px=m["length_px"],
                width_mm=None if ppm is None else m["width_px"] / ppm,
                length_mm=None if ppm is None else m["length_px"] / ppm,
                center_deg=m["center_deg"] % 360.0,
                width_px=m["width_px"],
                lean_deg=lean,
                tip_radius_px=m["tip_r"],
                area_px=int(m["area"]),
            )
        )
    teeth_t = tuple(teeth)
    tip_r = _median([t.tip_radius_px for t in teeth_t]) if teeth_t else 0.0
    lap("teeth")

    notches: tuple[float, ...] = ()
    verdict: str | None = None
    defects: tuple[Defect, ...] = ()
    rotation: float | None = None
    if pitch > 0 and len(teeth_t) >= 1:
        n_pos = round(360.0 / pitch)
        k_of = (
            np.round(angle_diff(centers, phase) / pitch).astype(int) % n_pos
            if len(centers)
            else np.zeros(0, int)
        )
        occupied = np.bincount(k_of, minlength=n_pos)
        empty = np.flatnonzero(occupied == 0)
        notches = tuple(float(wrap360(phase + k * pitch)) for k in empty)
        if nominal is not None:
            verdict, defects, rotation, notches = _verdict(teeth_t, k_of, phase, nominal, params, step)
    lap("judge")
    return Inspection(
        tooth_count=len(teeth_t),
        teeth=teeth_t,
        notches_deg=notches,
        center_xy_px=(float(cx), float(cy)),
        radius_px=float(radius),
        j_last=int(j_last),
        j_right=int(j_right),
        verdict=verdict,
        defects=defects,
        polar=pol,
        j_right_paper=int(j_right_paper),
        hole_radius_px=float(hole_r),
        root_radius_px=root_r,
        tip_radius_px=tip_r,
        pitch_deg=float(pitch),
        grid_phase_deg=float(phase),
        rotation_deg=rotation,
        px_per_mm=ppm,
        view=PolarView(pol, binary, thr_teeth),
    )


def _verdict(
    teeth: tuple[Tooth, ...],
    k_of: np.ndarray,
    phase: float,
    nominal: ToothNominal,
    params: InspectParams,
    step_px: float,
) -> tuple[str, tuple[Defect, ...], float, tuple[float, ...]]:
    """Compare measured teeth with the nominal part. Returns ``(verdict, defects, rotation_deg, notches_deg)``."""
    pitch = nominal.pitch_deg
    n_pos = nominal.n_positions
    ppm = params.px_per_mm
    if (nominal.tooth_width_mm is not None or nominal.tooth_length_mm is not None) and ppm is None:
        raise VisionInputError("teeth: the nominal gives mm but InspectParams.px_per_mm is not set")
    occupied = np.bincount(k_of, minlength=n_pos)
    empty = set(np.flatnonzero(occupied == 0).tolist())
    nominal_notch = {round((n % 360.0) / pitch) % n_pos for n in nominal.notch_positions_deg}
    # Rotation: grid shift s (image index = part index + s) that best matches the empty positions to the
    # notches; ties (symmetric notch patterns) are equivalent, the lowest s is taken.
    best_s, best_cost = 0, None
    for s in range(n_pos):
        shifted = {(k + s) % n_pos for k in nominal_notch}
        cost = len(shifted ^ empty)
        if best_cost is None or cost < best_cost:
            best_s, best_cost = s, cost
    notch_img = {(k + best_s) % n_pos for k in nominal_notch}
    rotation = float(wrap360(phase + best_s * pitch))
    pos_deg = [float(wrap360(phase + k * pitch)) for k in range(n_pos)]

    defects: list[Defect] = []
    for k in sorted(empty - notch_img):
        defects.append(Defect("missing", pos_deg[k], f"no tooth at the {pos_deg[k]:.1f} deg position"))
    for k in sorted(notch_img):
        for t in (teeth[i] for i in np.flatnonzero(k_of == k)):
            defects.append(
                Defect("extra", t.center_deg, f"tooth at {t.center_deg:.1f} deg sits in a notch position")
            )
    for k in range(n_pos):
        idx = np.flatnonzero(k_of == k)
        if k in notch_img or len(idx) < 2:
            continue
        devs = [abs(float(angle_diff(teeth[i].center_deg, pos_deg[k]))) for i in idx]
        for i in idx[np.argsort(devs)][1:]:
            defects.append(
                Defect("extra", teeth[i].center_deg, f"second tooth at the {pos_deg[k]:.1f} deg position")
            )

    for i, t in enumerate(teeth):
        if int(k_of[i]) in notch_img:
            continue
        where = f"tooth at {t.center_deg:.1f} deg"
        dev = float(angle_diff(t.center_deg, pos_deg[int(k_of[i])]))
        if abs(dev) > nominal.pitch_tol_deg:
            defects.append(
                Defect(
                    "bent",
                    t.center_deg,
                    f"{where}: {dev:+.1f} deg off the pitch grid (tol {nominal.pitch_tol_deg:g})",
                )
            )
        elif abs(t.lean_deg) > nominal.max_lean_deg:
            defects.append(
                Defect(
                    "bent",
                    t.center_deg,
                    f"{where}: axis leans {t.lean_deg:+.1f} deg (max {nominal.max_lean_deg:g})",
                )
            )
        if nominal.tooth_width_mm is not None and t.width_mm is not None:
            d = t.width_mm - nominal.tooth_width_mm
            if abs(d) > nominal.tooth_width_tol_mm:
                kind = "narrow" if d < 0 else "wide"
                defects.append(
                    Defect(
                        kind,
                        t.center_deg,
                        f"{where}: width {t.width_mm:.3f} mm, nominal {nominal.tooth_width_mm:.3f} "
                        f"+/- {nominal.tooth_width_tol_mm:g} mm",
                    )
                )
        elif nominal.tooth_width_deg is not None:
            d = t.width_deg - nominal.tooth_width_deg
            if abs(d) > nominal.tooth_width_tol_deg:
                kind = "narrow" if d < 0 else "wide"
                defects.append(
                    Defect(
                        kind,
                        t.center_deg,
                        f"{where}: width {t.width_deg:.2f} deg, nominal {nominal.tooth_width_deg:.2f} "
                        f"+/- {nominal.tooth_width_tol_deg:g} deg",
                    )
                )
        if nominal.tooth_length_mm is not None and t.length_mm is not None:
            d = t.length_mm - nominal.tooth_length_mm
            if abs(d) > nominal.tooth_length_tol_mm:
                defects.append(
                    Defect(
                        "short" if d < 0 else "long",
                        t.center_deg,
                        f"{where}: length {t.length_mm:.3f} mm, nominal {nominal.tooth_length_mm:.3f} "
                        f"+/- {nominal.tooth_length_tol_mm:g} mm",
                    )
                )
        elif nominal.tooth_length_px is not None:
            d = t.length_px - nominal.tooth_length_px
            if abs(d) > nominal.tooth_length_tol_px:
                defects.append(
                    Defect(
                        "short" if d < 0 else "long",
                        t.center_deg,
                        f"{where}: length {t.length_px:.1f} px, nominal {nominal.tooth_length_px:.1f} "
                        f"+/- {nominal.tooth_length_tol_px:g} px",
                    )
                )
    if len(teeth) != nominal.tooth_count and not any(d.kind in ("missing", "extra") for d in defects):
        defects.append(Defect("count", 0.0, f"{len(teeth)} teeth, nominal {nominal.tooth_count}"))
    defects.sort(key=lambda d: (d.position_deg, d.kind))
    notches = tuple(sorted(pos_deg[k] for k in notch_img if occupied[k] == 0))
    return ("defect" if defects else "ok"), tuple(defects), rotation, notches
