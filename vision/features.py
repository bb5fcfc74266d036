"""Orientation features of washers on the feeder, from their polar images (paper, section IV-C/D).

Why not the paper's raw flattened polar image: a washer's teeth are bent to one side, and what separates
"teeth up" from "teeth down" in a top view is how the tilted tooth facets catch the lamp. A tooth bent
towards the camera tilts its facet towards the washer centre, a tooth bent away tilts it outwards, so the
bright side of the tooth band is on the side *away from* or *towards* the lamp. In raw pixel coordinates
that pattern turns with the washer's position relative to the lamp, and the teeth themselves sit at a
random in-plane rotation, so a classifier on raw pixels has to learn every combination (and the prototype's
one-class-per-image data let it learn exposure instead).

What we compute instead (``kind="harmonics"``, the default):

1. ``unwrap_many`` of every washer: ``n_angles`` rays x ``n_pixels`` radial samples from
   ``l_ignored_frac * R`` to ``R = radius_scale * radius_px`` (bilinear, bounds checked).
2. Per-washer intensity normalisation: subtract the polar image's mean and divide by its standard
   deviation, so lamp fall-off, exposure and part-to-part reflectivity do not matter.
3. Alignment: the angular axis is re-referenced so that angle 0 points from the reference point (the
   image's optical centre, or a configured lamp position in pixels) to the washer. This is an exact
   fractional rotation done in the Fourier domain along the angle axis (phase factor ``exp(i k phi)``).
4. Per radial ring (column of P): the mean, the standard deviation, and the real and imaginary parts of
   the angular harmonics ``k = 1 .. n_harmonics`` in the aligned frame. Harmonic 1 in that frame is
   exactly "bright towards / away from the optical centre" (parallax of the raised ring or the raised
   teeth) and its sign flips with the orientation; the teeth's random in-plane rotation only affects
   harmonics near the tooth count, which we leave out of the phase features and summarise by their
   magnitude (``tooth_band_magnitudes``: rotation invariant).
5. Lamp-invariant phase features (``n_invariant_harmonics``): the lamp's direction seen from a washer is
   unknown and varies over the plate, but *which side of the tooth band is bright relative to the side the
   shadow falls on* is what flips with the orientation. So the harmonics ``m = 1 .. n_invariant_harmonics``
   of every ring are also given in the washer's own frame, rotated by ``m`` times the phase of the summed
   harmonic 1 over all rings (the direction of the washer's overall light-dark gradient). Measured on
   unseen lamp positions and sizes this halves the missed and unknown washers; used *alone* (without the
   optical-centre frame) it loses the parallax cue and F falls to about 0.85.

The angular harmonics are one small real matrix product (a DFT restricted to the harmonics used), on the
angle-major polar stack of all washers of a frame (``vision.polar.unwrap_stack``): no FFT of the whole
polar image, no per-washer loop.

``kind="raw_aligned"`` gives the normalised, aligned polar image flattened (paper layout, rows = angles),
and ``kind="raw"`` the paper's original: the un-normalised polar image flattened, not aligned. They are kept
to compare against (``cell vision train`` can print all three).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from functools import lru_cache

import numpy as np

from vision.errors import VisionInputError
from vision.polar import PolarParams, unwrap_stack

FEATURE_KINDS = ("harmonics", "raw_aligned", "raw")
ALIGN_MODES = ("optical_centre", "lamp", "none")
SCALE_MODES = ("hole", "tip")
#: How each washer's polar image is normalised before the features (recorded in the model metadata).
NORMALISATION = "per-washer z-score of the polar image (removes lamp fall-off, exposure and part gain)"


@dataclass(frozen=True)
class FeatureParams:
    """Parameters of the orientation features (persisted with every model and compared on load).

    ``radius_scale``: polar outer radius as a multiple of the washer's tip radius (a little beyond the tips
    catches the tooth shadows). ``scale_by``: what the tip radius is taken from: "hole" (the fitted hole
    radius x ``tip_hole_ratio``; the hole edge is a clean circle, its radius has an sd of ~0.02 px while the
    fitted tip radius scatters by ~0.24 px and shifts with the orientation, which moves every radial sample
    by more than the cue is wide) or "tip" (the fitted tip radius; models made before the hole radius). A
    washer without a hole radius falls back to its tip radius (``feature_radii`` says which).
    ``tip_hole_ratio``: None until training learns it (median tip / hole radius of the training washers) or
    a recipe sets it (od_mm / id_mm).
    ``align``: "optical_centre" (the camera's principal point ``principal_point_xy_px`` from the
    calibration; models saved before it existed used the image centre), "lamp" (``lamp_xy_px``), or
    "none". The default assumes no camera: no phase terms (``n_harmonics = n_invariant_harmonics = 0``);
    :meth:`for_camera` turns them on where a calibration gives the principal point.
    ``n_harmonics``: low angular harmonics kept with their phase; ``tooth_band``: (first, last) harmonic
    whose magnitudes are summed as the rotation-invariant tooth-band feature (set it around the number of
    tooth positions, e.g. 18 for a 20 deg pitch). ``n_invariant_harmonics``: harmonics also given in the
    washer's own light-gradient frame (module doc, step 5); 0 gives the earlier feature layout.
    """

    kind: str = "harmonics"
    n_angles: int = 64
    n_pixels: int = 12
    l_ignored_frac: float = 0.5
    radius_scale: float = 1.05
    align: str = "none"
    lamp_xy_px: tuple[float, float] | None = None
    n_harmonics: int = 0
    tooth_band: tuple[int, int] = (14, 22)
    n_invariant_harmonics: int = 0
    scale_by: str = "hole"
    tip_hole_ratio: float | None = None
    principal_point_xy_px: tuple[float, float] | None = None

    def __post_init__(self) -> None:
        if self.kind not in FEATURE_KINDS:
            raise VisionInputError(f"feature kind = {self.kind!r}: must be one of {', '.join(FEATURE_KINDS)}")
        if self.align not in ALIGN_MODES:
            raise VisionInputError(f"feature align = {self.align!r}: must be one of {', '.join(ALIGN_MODES)}")
        if self.align == "lamp" and self.lamp_xy_px is None:
            raise VisionInputError("feature align = 'lamp' needs lamp_xy_px")
        for name in ("lamp_xy_px", "principal_point_xy_px"):
            v = getattr(self, name)
            if v is not None:
                object.__setattr__(self, name, (float(v[0]), float(v[1])))
        if self.scale_by not in SCALE_MODES:
            raise VisionInputError(
                f"feature scale_by = {self.scale_by!r}: must be one of {', '.join(SCALE_MODES)}"
            )
        if self.tip_hole_ratio is not None:
            object.__setattr__(self, "tip_hole_ratio", float(self.tip_hole_ratio))
            if not (1.05 <= self.tip_hole_ratio <= 5.0):
                raise VisionInputError(
                    f"feature tip_hole_ratio = {self.tip_hole_ratio}: must be in [1.05, 5]"
                )
        if not (1.0 <= self.radius_scale <= 2.0):
            raise VisionInputError(f"feature radius_scale = {self.radius_scale}: must be in [1, 2]")
        nyq = self.n_angles // 2
        if not (0 <= self.n_harmonics < nyq):
            raise VisionInputError(f"n_harmonics = {self.n_harmonics}: must be < n_angles / 2 = {nyq}")
        if not (0 <= self.n_invariant_harmonics < nyq):
            raise VisionInputError(
                f"n_invariant_harmonics = {self.n_invariant_harmonics}: must be < n_angles / 2 = {nyq}"
            )
        lo, hi = (int(v) for v in self.tooth_band)
        object.__setattr__(self, "tooth_band", (lo, hi))
        if not (0 < lo <= hi <= nyq):
            raise VisionInputError(f"tooth_band = {self.tooth_band}: need 0 < first <= last <= {nyq}")
        self.polar()  # validates n_angles, n_pixels, l_ignored_frac

    @classmethod
    def for_camera(cls, principal_point_xy_px: tuple[float, float] | None, **kw) -> FeatureParams:
        """Features for a camera: with a principal point (from the calibration's intrinsics) the phase
        terms are aligned to it (harmonics 1..2 in the optical-centre frame and in the washer's own light
        frame, which carry the parallax and shading cues); without one they are off, since any other
        reference point is a guess that turns them into noise."""
        if principal_point_xy_px is None:
            return cls(**{"align": "none", "n_harmonics": 0, "n_invariant_harmonics": 0, **kw})
        return cls(
            **{
                "align": "optical_centre",
                "principal_point_xy_px": principal_point_xy_px,
                "n_harmonics": 2,
                "n_invariant_harmonics": 2,
                **kw,
            }
        )

    def polar(self) -> PolarParams:
        return PolarParams(self.n_angles, self.n_pixels, self.l_ignored_frac)

    @property
    def n_features(self) -> int:
        if self.kind == "harmonics":
            return self.n_pixels * (2 + 2 * self.n_harmonics + 2 * self.n_invariant_harmonics + 1)
        return self.n_angles * self.n_pixels

    def to_dict(self) -> dict:
        d = asdict(self)
        d["lamp_xy_px"] = list(self.lamp_xy_px) if self.lamp_xy_px is not None else None
        pp = self.principal_point_xy_px
        d["principal_point_xy_px"] = list(pp) if pp is not None else None
        d["tooth_band"] = list(self.tooth_band)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> FeatureParams:
        known = {k: d[k] for k in cls.__dataclass_fields__ if k in d}
        for name in ("lamp_xy_px", "principal_point_xy_px"):
            if known.get(name) is not None:
                known[name] = tuple(known[name])
        if "tooth_band" in known:
            known["tooth_band"] = tuple(known["tooth_band"])
        # Models saved before the lamp-invariant features existed were trained without them; those saved
        # before the hole radius were scaled by the tip radius, and aligned to the image centre by default.
        known.setdefault("n_invariant_harmonics", 0)
        known.setdefault("scale_by", "tip")
        known.setdefault("align", "optical_centre")
        known.setdefault("n_harmonics", 2)
        return cls(**known)


def reference_angles_rad(
    centers_xy: np.ndarray, image_shape: tuple[int, int], params: FeatureParams
) -> np.ndarray:
    """Angle (image convention, radians) of the direction reference point -> washer, for each washer."""
    c = np.asarray(centers_xy, np.float64).reshape(-1, 2)
    if params.align == "none":
        return np.zeros(len(c))
    if params.align == "lamp":
        ref = np.asarray(params.lamp_xy_px, np.float64)
    elif params.principal_point_xy_px is not None:
        ref = np.asarray(params.principal_point_xy_px, np.float64)
    else:  # models saved before the principal point was recorded: the image centre
        h, w = image_shape[:2]
        ref = np.array([(w - 1) / 2.0, (h - 1) / 2.0])
    return np.arctan2(c[:, 1] - ref[1], c[:, 0] - ref[0])


@lru_cache(maxsize=16)
def _dft_matrices(n_angles: int, ks: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray]:
    """cos and sin matrices (n_angles, len(ks)), float32, of the DFT restricted to harmonics ``ks``,
    scaled by 1 / n_angles (so harmonic 0 is the mean)."""
    a = np.arange(n_angles, dtype=np.float64)[:, None] * np.asarray(ks, np.float64)[None, :]
    ang = 2.0 * np.pi * a / n_angles
    c = (np.cos(ang) / n_angles).astype(np.float32)
    sn = (np.sin(ang) / n_angles).astype(np.float32)
    c.flags.writeable = sn.flags.writeable = False
    return c, sn


def feature_radii(
    tip_radii_px: np.ndarray, hole_radii_px: np.ndarray, params: FeatureParams
) -> tuple[np.ndarray, np.ndarray]:
    """The tip radius each washer's polar grid is scaled by, and whether it came from the hole (n,) bool.

    ``scale_by="hole"``: hole radius x ``tip_hole_ratio`` where the hole was fitted, else the fitted tip
    radius (the fallback is reported, never silent). ``scale_by="tip"``: the fitted tip radius."""
    tip = np.asarray(tip_radii_px, np.float64).reshape(-1)
    hole = np.asarray(hole_radii_px, np.float64).reshape(-1)
    if params.scale_by == "tip":
        return tip, np.zeros(len(tip), bool)
    if params.tip_hole_ratio is None:
        raise VisionInputError(
            "feature scale_by = 'hole' needs tip_hole_ratio (learned in training or from a recipe)"
        )
    from_hole = np.isfinite(hole) & (hole > 0)
    return np.where(from_hole, hole * params.tip_hole_ratio, tip), from_hole


def polar_features(
    image: np.ndarray, centers_xy: np.ndarray, radii_px: np.ndarray, params: FeatureParams
) -> tuple[np.ndarray, np.ndarray]:
    """Feature matrix (n, params.n_features) float32 and a validity mask (n,) bool.

    Rows of washers whose polar disc leaves the image are NaN and ``valid`` is False for them. All washers
    of the frame are unwrapped in one ``unwrap_stack`` call and reduced with array operations.
    """
    if image.ndim != 2:
        raise VisionInputError(f"polar_features: expected a 2-D grey image, got shape {image.shape}")
    centers = np.asarray(centers_xy, np.float64).reshape(-1, 2)
    radii = np.asarray(radii_px, np.float64).reshape(-1)
    if len(centers) != len(radii):
        raise VisionInputError(f"polar_features: {len(centers)} centres but {len(radii)} radii")
    n = len(centers)
    if n == 0:
        return np.zeros((0, params.n_features), np.float32), np.zeros(0, bool)
    if not np.all(radii > 0):
        raise VisionInputError("polar_features: every radius_px must be > 0")
    stack, valid = unwrap_stack(image, centers, radii * params.radius_scale, params.polar())  # (A, n, P)
    if params.kind == "raw":
        feats = np.ascontiguousarray(stack.transpose(1, 0, 2)).reshape(n, -1)
    elif params.kind == "raw_aligned":
        feats = _raw_aligned(stack, centers, image.shape, params)
    else:
        feats = _harmonics(stack, centers, image.shape, params)
    feats = feats.astype(np.float32, copy=False)
    feats[~valid] = np.nan
    return feats, valid


def _harmonics(
    stack: np.ndarray, centers: np.ndarray, image_shape: tuple[int, ...], params: FeatureParams
) -> np.ndarray:
    """The ``kind="harmonics"`` features (module doc) from an angle-major stack (A, n, P)."""
    n_a, n, n_p = stack.shape
    n_h, n_inv = params.n_harmonics, params.n_invariant_harmonics
    lo, hi = params.tooth_band
    n_low = max(n_h, n_inv)
    ks = (0, *range(1, n_low + 1), *range(lo, hi + 1))
    cos_m, sin_m = _dft_matrices(n_a, ks)
    flat = stack.reshape(n_a, n * n_p)
    # Harmonic k of ring (i, j): sum_a p[a, i, j] exp(-2 pi i k a / A) / A.
    re = (flat.T @ cos_m).reshape(n, n_p, len(ks))
    im = -(flat.T @ sin_m).reshape(n, n_p, len(ks))
    sq_mean = np.einsum("aj,aj->j", flat, flat).reshape(n, n_p) / n_a  # ring means of p^2
    ring_mean_raw = re[:, :, 0]
    # Per-washer normalisation (step 2) applied afterwards: the DFT is linear.
    mean = ring_mean_raw.mean(axis=1)
    var = np.maximum(sq_mean.mean(axis=1) - mean * mean, 1e-12)
    inv_std = 1.0 / np.maximum(np.sqrt(var), 1e-6)
    ring_mean = (ring_mean_raw - mean[:, None]) * inv_std[:, None]
    ring_std = np.sqrt(np.maximum(sq_mean - ring_mean_raw * ring_mean_raw, 0.0)) * inv_std[:, None]
    c_low = (re[:, :, 1 : n_low + 1] + 1j * im[:, :, 1 : n_low + 1]) * inv_std[:, None, None]  # (n, P, K)
    parts = [ring_mean, ring_std]
    if n_h:
        # (Aligning each washer to its own brightest direction *instead* was tried: F fell to 0.6-0.9.)
        phi = reference_angles_rad(centers, image_shape, params)
        k = np.arange(1, n_h + 1)
        low = c_low[:, :, :n_h] * np.exp(1j * k[None, None, :] * phi[:, None, None])
        low = low.transpose(0, 2, 1)  # (n, K, P): harmonic-major, as in the persisted layout
        parts += [low.real.reshape(n, -1), low.imag.reshape(n, -1)]
    if n_inv:
        ref = c_low[:, :, 0].sum(axis=1)  # summed harmonic 1: the washer's light gradient
        u = np.conj(ref) / np.maximum(np.abs(ref), 1e-9)
        for m in range(1, n_inv + 1):
            cm = c_low[:, :, m - 1] * (u**m)[:, None]
            parts += [cm.real, cm.imag]
    band = hypot32(re[:, :, n_low + 1 :], im[:, :, n_low + 1 :]).sum(axis=2) * inv_std[:, None]
    parts.append(band)  # rotation invariant
    return np.concatenate(parts, axis=1)


def hypot32(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """``np.hypot`` of finite float32 arrays, as glibc computes it (since 2.35): the square root of
    ``x^2 + y^2`` in double, rounded to float. Both squares are exact in double, so these are the same float
    bits as ``np.hypot`` there, vectorised instead of one libm call per element: the tooth-band line of a
    120-washer frame went from 1.12 to 0.70 M instructions (``tests/test_vision_fast_path.py`` compares
    the two; another libm may round differently, that test would say so)."""
    x64 = x.astype(np.float64)
    y64 = y.astype(np.float64)
    x64 *= x64
    y64 *= y64
    x64 += y64
    return np.sqrt(x64, out=x64).astype(np.float32)


def _raw_aligned(
    stack: np.ndarray, centers: np.ndarray, image_shape: tuple[int, ...], params: FeatureParams
) -> np.ndarray:
    """The normalised polar image rotated to the reference frame, flattened (rows = angles)."""
    p = stack.transpose(1, 0, 2)  # (n, A, P)
    n = len(p)
    flat = p.reshape(n, -1)
    mean = flat.mean(axis=1)
    std = np.sqrt(np.maximum((flat * flat).mean(axis=1) - mean * mean, 1e-12))
    z = (p - mean[:, None, None]) / np.maximum(std, 1e-6)[:, None, None]
    spec = np.fft.rfft(z, axis=1)
    k = np.arange(spec.shape[1])
    phi = reference_angles_rad(centers, image_shape, params)
    spec = spec * np.exp(1j * k[None, :, None] * phi[:, None, None])
    return np.fft.irfft(spec, n=params.n_angles, axis=1).reshape(n, -1)


def tooth_band_for_pitch(pitch_deg: float, half_width: int = 4, n_angles: int = 64) -> tuple[int, int]:
    """A tooth band (first, last harmonic) centred on the number of tooth positions ``360 / pitch_deg``."""
    k = int(round(360.0 / pitch_deg)) if pitch_deg > 0 else 18
    nyq = n_angles // 2
    lo = max(1, k - half_width)
    return (min(lo, nyq), min(nyq, k + half_width))


def describe(params: FeatureParams) -> str:
    """One line for tables and logs."""
    extra = f", lamp {params.lamp_xy_px}" if params.align == "lamp" else ""
    if params.align == "optical_centre" and params.principal_point_xy_px is not None:
        extra = ", principal point ({:.1f}, {:.1f}) px".format(*params.principal_point_xy_px)
    if params.scale_by == "hole":
        ratio = f"{params.tip_hole_ratio:.3f}" if params.tip_hole_ratio else "?"
        r_tip = f"r_hole x {ratio}"
    else:
        r_tip = "r_tip"
    return (
        f"{params.kind} features, {params.n_angles} angles x {params.n_pixels} radii from "
        f"{params.l_ignored_frac:.2f} R to R = {params.radius_scale:.2f} {r_tip}, align {params.align}{extra}, "
        f"{params.n_features} values"
    )
