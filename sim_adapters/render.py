"""Seeded synthetic images of star washers: the feeder camera and the close-up inspection camera.

Physical model (small, but physical: the two orientations differ only through it)
------------------------------------------------------------------------------
* Frames. Surface (feeder plate or inspection fixture) is the plane z = 0, in mm. The origin is the point
  under the optical centre, x along the image columns, y along the rows (down), z up towards the camera,
  which is a pinhole at (0, 0, ``camera_height_mm``) looking straight down. ``px_per_mm`` is the scale on
  the plane z = 0 and the principal point is the image centre. A point at height z projects with the
  magnification H / (H - z) about the principal point, so raised features grow and shift away from the
  image centre (parallax).
* Part. A flat ring (hole ``id_mm``, outer ``root_d_mm``, thickness ``thickness_mm``) with teeth: each tooth
  is a flat facet (rounded tab, ``tooth_width_mm`` x ``tooth_length_mm``) hinged at the ring edge and tilted
  by ``bend_deg`` out of the ring plane. Correct side up: the ring lies on the surface and the teeth rise
  towards the camera (facet normals lean in, towards the hole). Wrong side up: the part stands on its tooth
  tips, the ring is lifted by ``tooth_length * sin(bend)`` and the teeth fall away from the camera (normals
  lean out). Edges are rounded over ``Metal.rim_mm`` (normals turn outwards by up to ``Metal.bevel_deg``),
  which gives the darker rims seen in the close-up.
* Shading. Metal: ambient * kd + Lambertian + Blinn-Phong from a point lamp at ``Lighting.lamp_xyz_mm``
  (inverse-square falloff, ``lamp_gain`` = grey level of a white diffuse patch under the optical centre),
  plus a mirror term ``Metal.k_env * Lighting.surround`` for the bright surroundings (strong for reflections
  at mid elevations, dark when the reflection looks straight back at the lens or down at the part): the
  flat ring stays dark, tilted teeth turn grey. Each washer carries an albedo factor (batch colour).
  Surface: ``backlight`` (the diffuser, blocked where a part lies) + Lambertian ``surface_albedo`` under
  ambient and lamp light, minus the lamp's shadows of raised points (cast along the ray from the lamp,
  penumbra from ``lamp_size_mm``). Then lens falloff ``gradient``, optional Gaussian blur, Gaussian noise
  (random quantiles of a 256-entry table) and rounding with saturation to Mono8.
* What tells the orientations apart, then, is physics only: which teeth catch the lamp (the far side from
  the lamp when the teeth lean in, the near side when they lean out), the ring's height (parallax, and
  its shadow under a front lamp), and the small silhouette changes that follow. It depends on where the
  part lies relative to the lamp. On raw 50 x 25 polar features a random forest / AdaBoost reaches about
  0.95 cross-validated accuracy under the backlit preset, as in the paper.

Speed: parts are rasterised analytically (signed distances, anti-aliased edges) in small vectorised
batches, on the annulus of pixels that can show a part only. The rasterised part (coverage, normals,
heights) is cached on everything but the lighting, so re-rendering a scene where most parts stayed put
costs only shading, shadows, compositing and noise (see :func:`bench_render`).

Angle convention: image coordinates, 0 deg = +x (columns), increasing towards +y (down the rows), i.e.
clockwise on screen. ``WasherPose.rotation_deg`` turns the part in that sense: a tooth at part angle ``a``
appears at image angle ``a + rotation_deg``. Pixel coordinates: (x_px, y_px) = (column, row) with pixel
centres at integers.

Determinism: everything random comes from the ``rng`` (``numpy.random.Generator``) passed in, or from the
seed of :func:`random_feeder_scene`; the same seed gives identical bytes.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass

import cv2
import numpy as np

from sim_adapters.washer_model import (
    ToothDefect,
    ToothSpec,
    WasherGeometry,
    angle_diff_deg,
    tooth_specs,
    wrap_deg,
)

__all__ = [
    "CloseupTruth",
    "FeederTruth",
    "Lighting",
    "Metal",
    "ToothDefect",
    "WasherGeometry",
    "WasherPose",
    "WasherTruth",
    "bench_render",
    "clear_caches",
    "default_geometry",
    "random_feeder_scene",
    "render_closeup",
    "render_feeder",
    "symmetry_deg",
]


# --------------------------------------------------------------------------------------------- data


def default_geometry() -> WasherGeometry:
    """The washer of the real inspection image: OD 16.4 mm, 15 teeth on a 20 deg pitch, notches at
    60/180/300 deg, teeth bent 30 deg."""
    return WasherGeometry.kartridge()


@dataclass(frozen=True)
class WasherPose:
    """One washer on the feeder, in image pixels (centre = where the hole centre of the ring plane projects).

    ``rotation_deg``: in-plane rotation, image convention (see module doc). ``correct``: True when the teeth
    point towards the camera (the pickable side up). ``albedo``: reflectivity factor of this part (batch
    colour variation), 1.0 = nominal.
    """

    x_px: float
    y_px: float
    rotation_deg: float
    correct: bool
    defects: tuple[ToothDefect, ...] = ()
    albedo: float = 1.0


@dataclass(frozen=True)
class Lighting:
    """Scene lighting; grey levels are 0..255 Mono8 units, positions in mm in the surface frame.

    backlight: radiance of the diffuser where no part is (0 = backlight off).
    lamp_xyz_mm: point lamp (front light) position; z > 0 is above the surface.
    lamp_gain: grey level a white diffuse patch under the optical centre gets from the lamp.
    ambient: diffuse light from all around (grey level on a white diffuse patch).
    gradient: lens falloff: relative brightness loss at the image corners (0.1 = 10 % darker).
    noise_sigma: Gaussian sensor noise, grey levels. blur_sigma_px: optical blur (0 = none).
    surface_albedo: diffuse reflectance of the surface for lamp and ambient light.
    surround: grey level of the surroundings (walls, fixture, lit plate) as steel mirrors them at
    mid-elevation reflection angles; what makes tilted teeth look grey against a dark flat ring.
    lamp_size_mm: diameter of the lamp's emitting area; sets the shadow penumbra (0 = 1 px).
    """

    backlight: float
    lamp_xyz_mm: tuple[float, float, float]
    lamp_gain: float
    ambient: float
    gradient: float = 0.0
    noise_sigma: float = 0.0
    blur_sigma_px: float = 0.0
    surface_albedo: float = 0.5
    surround: float = 0.0
    lamp_size_mm: float = 0.0

    def __post_init__(self) -> None:
        if self.lamp_xyz_mm[2] <= 0:
            raise ValueError(f"Lighting: lamp must be above the surface (z > 0), got {self.lamp_xyz_mm}")
        for name in (
            "backlight",
            "lamp_gain",
            "ambient",
            "noise_sigma",
            "blur_sigma_px",
            "surface_albedo",
            "surround",
            "lamp_size_mm",
        ):
            if getattr(self, name) < 0:
                raise ValueError(f"Lighting: {name} must be >= 0, got {getattr(self, name)}")
        if not 0 <= self.gradient < 1:
            raise ValueError(f"Lighting: gradient must be in [0, 1), got {self.gradient}")

    @classmethod
    def backlit(cls) -> Lighting:
        """Backlight on, a front lamp to one side: dark parts on a bright plate (like sw_on_feeder.png:
        plate ~225..235, ring ~40, glints on the teeth up to ~140)."""
        return cls(
            backlight=205.0,
            lamp_xyz_mm=(-450.0, -150.0, 400.0),
            lamp_gain=80.0,
            ambient=200.0,
            gradient=0.06,
            noise_sigma=2.5,
            blur_sigma_px=0.6,
            surface_albedo=0.1,
            surround=45.0,
        )

    @classmethod
    def frontlit_grey(cls) -> Lighting:
        """Backlight off, room light plus a low lamp to one side: dark parts (~20..60) on a grey plate
        (~95), like pyadept test.png."""
        return cls(
            backlight=0.0,
            lamp_xyz_mm=(-900.0, -300.0, 800.0),
            lamp_gain=60.0,
            ambient=120.0,
            gradient=0.05,
            noise_sigma=2.0,
            blur_sigma_px=0.6,
            surface_albedo=0.65,
            surround=12.0,
        )

    @classmethod
    def closeup(cls) -> Lighting:
        """Inspection rig (like sw_closeup.png): white fixture (~130) under mostly diffuse light, the
        surroundings mirrored by the tilted teeth (grey, ~65..75, darker rims), the flat ring dark
        (~35); the lamp beside the lens is weak, so its shadows only dim the fixture next to the part."""
        return cls(
            backlight=0.0,
            lamp_xyz_mm=(40.0, -60.0, 160.0),
            lamp_gain=12.0,
            ambient=150.0,
            gradient=0.10,
            noise_sigma=3.0,
            blur_sigma_px=1.2,
            surface_albedo=0.8,
            surround=80.0,
            lamp_size_mm=60.0,
        )


@dataclass(frozen=True)
class Metal:
    """Reflectance of the washer steel. kd: diffuse albedo; ks, shininess: Blinn-Phong lobe; k_env: mirror
    reflection of the bright surroundings; rim_mm / bevel_deg: edge rounding (width, max normal turn)."""

    kd: float = 0.15
    ks: float = 0.9
    shininess: float = 40.0
    k_env: float = 0.6
    rim_mm: float = 0.22
    bevel_deg: float = 55.0


@dataclass(frozen=True)
class WasherTruth:
    """Ground truth for one washer. bbox = (left, top, width, height) in pixels of the rendered silhouette
    (coverage >= 0.5) clipped to the frame; radius_px = outer (tooth tip) radius as projected."""

    pose: WasherPose
    bbox: tuple[int, int, int, int]
    radius_px: float
    border_cut: bool
    touching: bool
    pickable: bool


@dataclass(frozen=True)
class FeederTruth:
    washers: tuple[WasherTruth, ...]
    px_per_mm: float
    lighting: Lighting
    seed: int | None
    debris: tuple[tuple[float, float, float], ...] = ()  # (x_px, y_px, size_px)
    camera_height_mm: float = 500.0


@dataclass(frozen=True)
class CloseupTruth:
    """Ground truth of a close-up. ``teeth``: one dict per present tooth with ``angle_deg`` (image angle
    of the tooth centre line at mid-length), ``width_deg`` (angular width at mid-length, from the centre),
    ``length_px`` (projected root-to-tip length), ``position_deg`` (nominal part-frame position),
    ``defect`` (kind or None). ``notches_deg``: image angles of the flat notches."""

    center_xy_px: tuple[float, float]
    px_per_mm: float
    rotation_deg: float
    teeth: tuple[dict, ...]
    notches_deg: tuple[float, ...]
    defects: tuple[ToothDefect, ...]
    tooth_count: int
    ring_radius_px: float = 0.0
    hole_radius_px: float = 0.0
    tip_radius_px: float = 0.0
    correct: bool = True


# ------------------------------------------------------------------------------------ part surface


@dataclass(frozen=True)
class _Part:
    """What decides a part's outline, independent of where it is (hashable, used as a cache key)."""

    geometry: WasherGeometry
    specs: tuple[ToothSpec, ...]
    correct: bool


@dataclass(frozen=True)
class _Pixels:
    """What the camera sees of parts on pixel grids, as flat arrays over covered pixels only.

    ``flat``: index into the (n_parts, rows, cols) grids; ``alpha``: coverage (0, 1]; ``n*``: unit normal;
    ``z_mm``: height of the surface point; ``tooth``: index into the part's specs, -1 = ring.
    """

    flat: np.ndarray
    alpha: np.ndarray
    nx: np.ndarray
    ny: np.ndarray
    nz: np.ndarray
    z_mm: np.ndarray
    tooth: np.ndarray


def _rounded_box_sdf(u, v, cu, hu, hv, rc):
    """Signed distance to a rectangle centred at (cu, 0) with half-sizes (hu, hv) and corner radius rc."""
    du = np.abs(u - cu) - (hu - rc)
    dv = np.abs(v) - (hv - rc)
    outside = np.sqrt(np.square(np.maximum(du, 0.0)) + np.square(np.maximum(dv, 0.0)))
    return outside + np.minimum(np.maximum(du, dv), 0.0) - rc


_TOOTH_EXT_MM = 0.35  # a tooth reaches this far under the ring so the union has no seam at the root


def _tooth_table(geometry: WasherGeometry, specs: tuple[ToothSpec, ...]):
    """Per pitch position: present, in-plane length mm, width mm, skew rad, index into ``specs``."""
    n_pos = geometry.n_positions
    present = np.zeros(n_pos, bool)
    length = np.zeros(n_pos, np.float32)
    width = np.ones(n_pos, np.float32)
    skew = np.zeros(n_pos, np.float32)
    index = np.full(n_pos, -1, np.int32)
    for j, s in enumerate(specs):
        k = round(s.position_deg / geometry.pitch_deg) % n_pos
        present[k] = True
        length[k], width[k], skew[k], index[k] = s.length_mm, s.width_mm, math.radians(s.skew_deg), j
    return present, length, width, skew, index


def _rasterise(
    qx: np.ndarray,
    qy: np.ndarray,
    parts: list[_Part],
    rotation_deg: np.ndarray,
    parallax_px_per_mm: np.ndarray,
    px_per_mm: float,
    camera_height_mm: float,
    metal: Metal,
) -> _Pixels:
    """Rasterise n parts of one geometry analytically (signed distances, so edges are anti-aliased).

    qx: (n, 1, C) and qy: (n, R, 1) pixel offsets from each part centre (px). rotation_deg: (n,).
    parallax_px_per_mm: (n, 2), image shift per mm of height at each part = px_per_mm * (X, Y) / H with
    (X, Y) the part centre in mm from the optical axis. Work is done on the annulus of pixels that can
    show the part only; the grids must leave 2 px around it.
    """
    geometry = parts[0].geometry
    n = len(parts)
    rows, cols = qy.shape[1], qx.shape[2]
    plane = rows * cols
    f32 = np.float32
    b = math.radians(geometry.bend_deg)
    sb, cb = f32(math.sin(b)), f32(math.cos(b))
    sigma = np.array([1.0 if p.correct else -1.0 for p in parts], f32)
    t = geometry.thickness_mm
    z_ring = np.where(sigma > 0, t, t + geometry.tooth_rise_mm).astype(f32)
    k_px = (px_per_mm * camera_height_mm / (camera_height_mm - z_ring)).astype(
        f32
    )  # px per mm at ring height
    rot = np.radians(np.asarray(rotation_deg, float))
    parx, pary = parallax_px_per_mm[:, 0].astype(f32), parallax_px_per_mm[:, 1].astype(f32)
    r_o, r_h = geometry.root_d_mm / 2, geometry.id_mm / 2
    n_pos = geometry.n_positions
    pitch = math.radians(geometry.pitch_deg)

    # Per-position tooth tables (n, n_pos): present, length, width, skew, index into the specs.
    rows_by_specs: dict[int, tuple] = {}  # keyed by identity: parts of one batch share their specs tuples
    for p in parts:
        if id(p.specs) not in rows_by_specs:
            rows_by_specs[id(p.specs)] = _tooth_table(geometry, p.specs)
    tables = [rows_by_specs[id(p.specs)] for p in parts]
    present = np.stack([tb_[0] for tb_ in tables])
    t_len, t_wid, t_skew = (np.stack([tb_[j] for tb_ in tables]) for j in (1, 2, 3))
    t_idx = np.stack([tb_[4] for tb_ in tables])
    max_len = float(t_len.max()) if present.any() else 0.0

    # Annulus of candidate pixels (2 px margin so edge gradients below see real distances).
    c_x = (parx * z_ring).reshape(n, 1, 1)
    c_y = (pary * z_ring).reshape(n, 1, 1)
    kk = k_px.reshape(n, 1, 1)
    r2 = np.square((qx - c_x) / kk) + np.square((qy - c_y) / kk)
    lo = max(r_h - 2.5 / px_per_mm, 0.0)
    hi = r_o + max_len + 2.5 / px_per_mm + 0.1
    idx = np.flatnonzero((r2 > f32(lo * lo)) & (r2 < f32(hi * hi))).astype(np.int32)
    w = idx // np.int32(plane)
    rem = idx - w * np.int32(plane)
    yy = rem // np.int32(cols)
    xx = rem - yy * np.int32(cols)
    qxc = np.take(qx.reshape(-1), w * np.int32(cols) + xx)
    qyc = np.take(qy.reshape(-1), w * np.int32(rows) + yy)
    # Per-part scalars per pixel (gathers cost more than arithmetic here: keep them few).
    per_part = [np.asarray(a, f32) for a in (k_px, z_ring, sigma, parx, pary, np.cos(rot), np.sin(rot))]
    # One part (a close-up): its scalars broadcast, the same float32 arithmetic without the gathers.
    spread = (lambda a, i: a[0]) if n == 1 else np.take  # noqa: E731
    at = (lambda a, i: a) if n == 1 else (lambda a, i: a[i])  # noqa: E731
    kp, zr, sg, pxw, pyw, cr, sr = (spread(a, w) for a in per_part)

    # Ring, flat at z_ring: back-project onto the ring plane, then turn into the part frame.
    rx = (qxc - pxw * zr) / kp
    ry = (qyc - pyw * zr) / kp
    ux = cr * rx + sr * ry
    uy = cr * ry - sr * rx
    r = np.sqrt(ux * ux + uy * uy)
    sd = np.maximum(r - f32(r_o), f32(r_h) - r)
    notch_depth = 0.12 * geometry.od_mm / 16.4
    for n_deg in geometry.notch_positions_deg:
        a = math.radians(n_deg)
        sd = np.maximum(sd, ux * f32(math.cos(a)) + uy * f32(math.sin(a)) - f32(r_o - notch_depth))
    sd *= kp  # now px

    # Teeth, only where they can be: each pixel is tested against the tooth of its nearest position.
    tb = np.flatnonzero(r > f32(r_o - _TOOTH_EXT_MM - 0.2))
    k = np.rint(np.arctan2(uy[tb], ux[tb]) / f32(pitch)).astype(np.int32) % n_pos
    wk = w[tb] * np.int32(n_pos) + k  # flat index into the (n, n_pos) tables
    keep = present.reshape(-1)[wk]
    tb, k, wk = tb[keep], k[keep], wk[keep]
    wt = w[tb]
    kpt, zrt, sgt, pxt, pyt, crt, srt = (spread(a, wt) for a in per_part)
    # Root direction (angle k*pitch + rotation) and tooth axis (+ skew) by angle addition from tables.
    ck = np.take(np.cos(np.arange(n_pos) * pitch).astype(f32), k)
    sk = np.take(np.sin(np.arange(n_pos) * pitch).astype(f32), k)
    c0, s0 = ck * crt - sk * srt, sk * crt + ck * srt
    if t_skew.any():
        cs = np.take(np.cos(t_skew).reshape(-1), wk)
        ss = np.take(np.sin(t_skew).reshape(-1), wk)
        ax, ay = c0 * cs - s0 * ss, s0 * cs + c0 * ss
    else:
        ax, ay = c0, s0
    # Projection of a tooth point (s along the bent tooth from its root, v across it), linear in (s, v):
    # q = k_px * (R + s*cos(b)*a + v*perp(a)) + parallax * (z_ring + sigma*s*sin(b)); solved for (s, v).
    root_r = f32(r_o - 0.02)
    q0x = qxc[tb] - kpt * root_r * c0 - pxt * zrt
    q0y = qyc[tb] - kpt * root_r * s0 - pyt * zrt
    a_x = kpt * cb * ax + sgt * sb * pxt
    a_y = kpt * cb * ay + sgt * sb * pyt
    b_x, b_y = -kpt * ay, kpt * ax
    inv_det = 1.0 / (a_x * b_y - a_y * b_x)
    s_mm = (q0x * b_y - q0y * b_x) * inv_det
    v_mm = (a_x * q0y - a_y * q0x) * inv_det
    length, width = t_len.reshape(-1)[wk], t_wid.reshape(-1)[wk]
    hu = f32(0.5) * (length * cb + f32(_TOOTH_EXT_MM))
    # Tip corners rounded by 0.42 of the width, never more than the half-sizes (short teeth stay boxes).
    rc = np.minimum(f32(0.42) * width, np.minimum(hu, f32(0.5) * width))
    sd_t = _rounded_box_sdf(s_mm * cb, v_mm, hu - f32(_TOOTH_EXT_MM), hu, f32(0.5) * width, rc)
    sd_t *= kpt
    on_tooth = sd_t < sd[tb]
    sd[tb] = np.minimum(sd[tb], sd_t)

    # Covered pixels, their normals and heights.
    cov = np.flatnonzero(sd < 0.5)
    sdc = sd[cov]
    alpha = np.clip(f32(0.5) - sdc, 0.0, 1.0)
    nx = np.zeros(cov.size, f32)
    ny = np.zeros(cov.size, f32)
    nz = np.ones(cov.size, f32)
    z = zr[cov].copy() if n > 1 else np.full(cov.size, zr, f32)
    tooth = np.full(cov.size, -1, np.int32)
    slot = np.full(idx.size, -1, np.int64)  # annulus pixel -> its index among the tooth candidates
    slot[tb] = np.arange(tb.size)
    tc = slot[cov]
    tp = np.flatnonzero(tc >= 0)
    tc = tc[tp]
    keep = on_tooth[tc]
    tp, hit = tp[keep], tc[keep]
    nx[tp] = -at(sgt, hit) * sb * ax[hit]
    ny[tp] = -at(sgt, hit) * sb * ay[hit]
    nz[tp] = cb
    z[tp] = at(zrt, hit) + at(sgt, hit) * np.clip(s_mm[hit], 0.0, None) * sb
    tooth[tp] = t_idx.reshape(-1)[wk[hit]]

    # Rounded edges: the normal turns towards the outward edge direction within rim_mm of the outline.
    # Edge direction = gradient of the signed distance, by central differences on the grid.
    grid = np.full(n * plane, 1e3, f32)
    grid[idx] = sd
    gi = idx[cov]
    gx = grid[np.minimum(gi + 1, grid.size - 1)] - grid[np.maximum(gi - 1, 0)]
    gy = grid[np.minimum(gi + cols, grid.size - 1)] - grid[np.maximum(gi - cols, 0)]
    rim_px = np.maximum(f32(metal.rim_mm) * at(kp, cov), f32(1e-3))
    weight = np.clip(1.0 - np.clip(-sdc, 0.0, None) / rim_px, 0.0, 1.0)
    tilt = np.tan(f32(math.radians(metal.bevel_deg)) * weight) / (np.sqrt(gx * gx + gy * gy) + f32(1e-6))
    nx += tilt * gx
    ny += tilt * gy
    inv = 1.0 / np.sqrt(nx * nx + ny * ny + nz * nz)
    return _Pixels(gi, alpha, nx * inv, ny * inv, nz * inv, z, tooth)


def _shade_metal(nx, ny, nz, x_mm, y_mm, z_mm, lighting: Lighting, camera_height_mm: float, metal: Metal):
    """Grey level (before lens falloff) of steel surface points with unit normals n at (x, y, z) mm."""
    f32 = np.float32
    lx, ly, lz = (f32(v) for v in lighting.lamp_xyz_mm)
    dx, dy, dz = lx - x_mm, ly - y_mm, lz - z_mm
    d2 = dx * dx + dy * dy + dz * dz
    inv_d = 1.0 / np.sqrt(d2)
    lux, luy, luz = dx * inv_d, dy * inv_d, dz * inv_d
    falloff = (lx * lx + ly * ly + lz * lz) / d2
    vx, vy, vz = -x_mm, -y_mm, f32(camera_height_mm) - z_mm
    inv_v = 1.0 / np.sqrt(vx * vx + vy * vy + vz * vz)
    vx, vy, vz = vx * inv_v, vy * inv_v, vz * inv_v
    ndl = np.clip(nx * lux + ny * luy + nz * luz, 0.0, None)
    hx, hy, hz = lux + vx, luy + vy, luz + vz
    ndh = np.clip((nx * hx + ny * hy + nz * hz) / np.sqrt(hx * hx + hy * hy + hz * hz), 0.0, None)
    spec = np.where(ndl > 0, ndh ** f32(metal.shininess), f32(0.0))
    # Mirror direction of the view ray: its elevation decides what the steel reflects of the room
    # (bright fixtures and walls at mid elevations, the dark lens straight up, the dark part below).
    rz = 2.0 * (nx * vx + ny * vy + nz * vz) * nz - vz
    env = np.clip(4.0 * rz * (1.0 - rz), 0.0, 1.0)
    lamp = f32(lighting.lamp_gain) * falloff * (f32(metal.kd) * ndl + f32(metal.ks) * spec)
    amb = f32(lighting.ambient * metal.kd) + f32(lighting.surround * metal.k_env) * env
    return (lamp + amb).astype(f32)


@functools.lru_cache(maxsize=8)
def _surface_maps(lighting: Lighting, size_rc: tuple[int, int], px_per_mm: float):
    """(backlight + ambient on the surface, lamp on the surface, lens falloff) images, float32, read-only."""
    rows, cols = size_rc
    cy, cx = (rows - 1) / 2.0, (cols - 1) / 2.0
    y = ((np.arange(rows) - cy) / px_per_mm)[:, None]
    x = ((np.arange(cols) - cx) / px_per_mm)[None, :]
    lx, ly, lz = lighting.lamp_xyz_mm
    d2 = (lx - x) ** 2 + (ly - y) ** 2 + lz * lz
    lamp = (
        lighting.surface_albedo * lighting.lamp_gain * (lx * lx + ly * ly + lz * lz) / d2 * lz / np.sqrt(d2)
    )
    base = np.full((rows, cols), lighting.backlight + lighting.surface_albedo * lighting.ambient)
    lens = 1.0 - lighting.gradient * (x * x + y * y) * px_per_mm**2 / (cx * cx + cy * cy)
    out = tuple(np.ascontiguousarray(a, np.float32) for a in (base, lamp, lens))
    for a in out:
        a.setflags(write=False)
    return out


def _normal_lut() -> np.ndarray:
    """The 256 quantiles of a unit Gaussian at (i + 0.5) / 256 (tails cut at about 2.9 sigma)."""
    from statistics import NormalDist

    nd = NormalDist()
    return np.array([nd.inv_cdf((i + 0.5) / 256) for i in range(256)], np.float32)


_NORMAL_LUT = _normal_lut()


@functools.lru_cache(maxsize=4)
def _noise_field(shape: tuple[int, int], sigma: float) -> np.ndarray:
    """Gaussian sensor noise (float32, read-only) on twice a frame's rows and columns, drawn once from a
    fixed seed as random quantiles of a 256-entry table (indistinguishable from ``standard_normal`` after
    rounding to grey levels)."""
    rows, cols = shape
    u = np.random.default_rng(0x5E450).integers(0, 256, (2 * rows, 2 * cols), dtype=np.uint8)
    field = cv2.LUT(u, _NORMAL_LUT * np.float32(sigma))
    field.setflags(write=False)
    return field


def _gaussian_noise(rng: np.random.Generator, shape: tuple[int, int], sigma: float) -> np.ndarray:
    """A frame's sensor noise (float32 view): the window of the noise field at an offset drawn from ``rng``.
    Within a frame the pixels are independent; two frames share a pattern only as shifted by a random
    offset, which no single-frame vision can tell from fresh noise. Drawing it fresh cost more than the
    rest of a close-up (1.4 M samples a frame, several ms)."""
    rows, cols = shape
    field = _noise_field((rows, cols), float(sigma))
    r0, c0 = (int(v) for v in rng.integers(0, (rows + 1, cols + 1)))
    return field[r0 : r0 + rows, c0 : c0 + cols]


def _lanes(c0: int, c1: int, cols: int) -> tuple[int, int]:
    """Columns [c0, c1) widened to whole groups of 8 from column 0 (within the frame): OpenCV's blur
    computes a row in SIMD lanes of 8 and the last few columns one by one, rounded otherwise (by an ulp),
    so a window blurred apart equals the whole frame's blur only where its lanes fall as the frame's do."""
    return max(0, c0) // 8 * 8, min(cols, -(-c1 // 8) * 8)


def _blur_radius_px(sigma_px: float) -> int:
    """How far OpenCV's Gaussian blur of ``sigma_px`` reaches (its kernel is 2 * round(4 sigma) + 1 wide for
    float images), plus a pixel: a pixel farther than this from a change is not changed by it."""
    return int(round(4.0 * sigma_px)) + 1 if sigma_px > 0 else 0


def _finish(img: np.ndarray, lighting: Lighting, rng: np.random.Generator) -> np.ndarray:
    """Blur, sensor noise, rounding with saturation to Mono8."""
    img = np.ascontiguousarray(img, np.float32)
    if lighting.blur_sigma_px > 0:
        img = cv2.GaussianBlur(img, (0, 0), lighting.blur_sigma_px)
    return _to_mono8(img, lighting, rng)


def _to_mono8(img: np.ndarray, lighting: Lighting, rng: np.random.Generator, windows=()) -> np.ndarray:
    """Sensor noise, rounding with saturation to Mono8. ``windows``: (values, (r0, r1, c0, c1)) that replace
    ``img`` there (the same bytes as pasting them into a copy of ``img`` first, without the copy)."""
    if lighting.noise_sigma > 0:
        noise = _gaussian_noise(rng, img.shape, lighting.noise_sigma)
    else:
        noise = np.zeros_like(img)
    out = cv2.add(img, noise, dtype=cv2.CV_8U)
    for values, (r0, r1, c0, c1) in windows:
        out[r0:r1, c0:c1] = cv2.add(values, noise[r0:r1, c0:c1], dtype=cv2.CV_8U)
    return out


def _shadow_points(rr, cc, x_mm, y_mm, z_mm, lighting: Lighting, px_per_mm: float):
    """Where each covered part pixel's shadow falls on the surface (rows, columns) and the penumbra's blur."""
    lx, ly, lz = lighting.lamp_xyz_mm
    f = z_mm / (lz - z_mm) * px_per_mm
    sc = np.rint(cc + (x_mm - lx) * f).astype(np.int64)
    sr = np.rint(rr + (y_mm - ly) * f).astype(np.int64)
    # Penumbra of a lamp of diameter D at height lz for an occluder at height z: D * z / (lz - z).
    z_typ = float(np.median(z_mm)) if z_mm.size else 0.0
    blur = max(1.0, 0.5 * lighting.lamp_size_mm * z_typ / (lz - z_typ) * px_per_mm)
    return sr, sc, blur


def _lamp_shadow(
    rr, cc, alpha, x_mm, y_mm, z_mm, lighting: Lighting, px_per_mm: float, size_rc, window=None
) -> np.ndarray:
    """Fraction (0..1) of the lamp's light blocked on the surface z = 0: each covered part pixel at height
    z casts its coverage along the ray from the lamp; a 1 px blur stands for the lamp's finite size.

    ``window`` (r0, r1, c0, c1): only that part of the frame, which must hold every shadow point and the
    blur's reach around them; the values there equal the whole frame's."""
    rows, cols = size_rc
    sr, sc, blur = _shadow_points(rr, cc, x_mm, y_mm, z_mm, lighting, px_per_mm)
    ok = (sr >= 0) & (sr < rows) & (sc >= 0) & (sc < cols)
    return _splat_shadow(
        sr[ok], sc[ok], alpha[ok], blur, window if window is not None else (0, rows, 0, cols)
    )


def _splat_shadow(sr, sc, alpha, blur: float, window) -> np.ndarray:
    """The blocked fraction on ``window`` (r0, r1, c0, c1) from shadow points that all lie in it."""
    r0, r1, c0, c1 = window
    h, w = r1 - r0, c1 - c0
    shadow = np.zeros(h * w, np.float32)
    np.add.at(shadow, (sr - r0) * w + (sc - c0), alpha)
    return cv2.GaussianBlur(np.minimum(shadow, 1.0).reshape(h, w), (0, 0), blur)


@functools.lru_cache(maxsize=4)
def _blurred_surface(lighting: Lighting, size_rc: tuple[int, int], px_per_mm: float) -> np.ndarray:
    """The empty fixture after lens falloff and optical blur (float32, read-only): what every close-up is,
    away from its part."""
    base, lamp_lit, lens = _surface_maps(lighting, size_rc, px_per_mm)
    img = np.ascontiguousarray((base + lamp_lit) * lens, np.float32)
    if lighting.blur_sigma_px > 0:
        img = cv2.GaussianBlur(img, (0, 0), lighting.blur_sigma_px)
    img.setflags(write=False)
    return img


# ------------------------------------------------------------------------------------------ feeder


@dataclass(frozen=True)
class _Sprite:
    """One part rasterised at one pose: frame row/column of every covered pixel plus its surface data."""

    rr: np.ndarray
    cc: np.ndarray
    alpha: np.ndarray
    nx: np.ndarray
    ny: np.ndarray
    nz: np.ndarray
    z_mm: np.ndarray
    extent: tuple[int, int, int, int]  # min row, max row, min col, max col of all covered pixels
    solid_bbox: tuple[int, int, int, int]  # (left, top, width, height) of coverage >= 0.5, unclipped

    @classmethod
    def of(cls, rr, cc, alpha, nx, ny, nz, z_mm) -> _Sprite:
        solid = alpha >= 0.5
        rs, cs = rr[solid], cc[solid]
        bbox = (
            (int(cs.min()), int(rs.min()), int(cs.max() - cs.min() + 1), int(rs.max() - rs.min() + 1))
            if rs.size
            else (0, 0, 0, 0)
        )
        return cls(
            rr,
            cc,
            alpha,
            nx,
            ny,
            nz,
            z_mm,
            (int(rr.min()), int(rr.max()), int(cc.min()), int(cc.max())) if rr.size else (0, -1, 0, -1),
            bbox,
        )


# Rasterised parts by pose (LRU, ~25 kB each, so at most ~25 MB); a memo only: results never depend on it.
_SPRITE_CACHE: OrderedDict = OrderedDict()
_SPRITE_CACHE_MAX = 1024


def clear_caches() -> None:
    """Drop the memoised part rasters and surface maps (memory only; images do not change)."""
    _SPRITE_CACHE.clear()
    with _WINDOW_LOCK:
        _WINDOW_MEMO.clear()
    with _CLOSEUP_LOCK:
        _CLOSEUP_MEMO.clear()
    _surface_maps.cache_clear()
    _blurred_surface.cache_clear()
    _noise_field.cache_clear()


def _sprites(poses, geometry, px_per_mm, size_rc, camera_height_mm, metal) -> list[_Sprite]:
    """Rasterised parts for ``poses``; cached on everything they depend on except lighting, so a digital
    twin re-rendering a scene where most parts stayed put pays only for shading and compositing."""
    rows, cols = size_rc
    cy, cx = (rows - 1) / 2.0, (cols - 1) / 2.0
    keys = [(p.x_px, p.y_px, p.rotation_deg, p.correct, p.defects, geometry, px_per_mm, size_rc, camera_height_mm, metal)
            for p in poses]  # fmt: skip
    out: list[_Sprite | None] = [_SPRITE_CACHE.get(k) for k in keys]
    miss = [i for i, s in enumerate(out) if s is None]
    z_max = geometry.thickness_mm + geometry.tooth_rise_mm * 1.05
    spec_cache: dict = {}
    for lo in range(0, len(miss), 32):  # small batches keep the temporaries in cache (~32 x 60 x 60 px)
        idx = miss[lo : lo + 32]
        bp = [poses[i] for i in idx]
        par = np.array([((p.x_px - cx) / camera_height_mm, (p.y_px - cy) / camera_height_mm) for p in bp])
        r_px = (geometry.tip_radius_mm + 0.3) * px_per_mm * camera_height_mm / (camera_height_mm - z_max)
        half = math.ceil(r_px + float(np.abs(par).max()) * z_max + 2)
        g = np.arange(2 * half + 1, dtype=np.float32) - half
        fx = np.array([math.floor(p.x_px) for p in bp])
        fy = np.array([math.floor(p.y_px) for p in bp])
        qx = (g[None, None, :] + (fx - np.array([p.x_px for p in bp]))[:, None, None]).astype(np.float32)
        qy = (g[None, :, None] + (fy - np.array([p.y_px for p in bp]))[:, None, None]).astype(np.float32)
        parts = []
        for p in bp:
            if p.defects not in spec_cache:
                spec_cache[p.defects] = tooth_specs(geometry, p.defects)
            parts.append(_Part(geometry, spec_cache[p.defects], p.correct))
        px = _rasterise(
            qx, qy, parts, np.array([p.rotation_deg for p in bp]), par, px_per_mm, camera_height_mm, metal
        )
        side = 2 * half + 1
        w = px.flat // (side * side)
        rem = px.flat - w * side * side
        rr = (rem // side - half + fy[w]).astype(np.int32)
        cc = (rem % side - half + fx[w]).astype(np.int32)
        bounds = np.searchsorted(w, np.arange(len(bp) + 1))
        for j, i in enumerate(idx):
            s = slice(bounds[j], bounds[j + 1])
            sp = _Sprite.of(rr[s], cc[s], px.alpha[s], px.nx[s], px.ny[s], px.nz[s], px.z_mm[s])
            out[i] = sp
            _SPRITE_CACHE[keys[i]] = sp
    for k in keys:
        if k in _SPRITE_CACHE:
            _SPRITE_CACHE.move_to_end(k)
    while len(_SPRITE_CACHE) > _SPRITE_CACHE_MAX:
        _SPRITE_CACHE.popitem(last=False)
    return out  # type: ignore[return-value]


@dataclass(frozen=True)
class _Layer:
    """The parts of one feeder frame, concatenated part after part (part k is ``bounds[k]:bounds[k + 1]``):
    frame row/column, coverage, position in mm on the surface, height, and coverage x radiance."""

    rr: np.ndarray
    cc: np.ndarray
    alpha: np.ndarray
    x_mm: np.ndarray
    y_mm: np.ndarray
    z_mm: np.ndarray
    weighted: np.ndarray
    bounds: np.ndarray


def _composite(img: np.ndarray, flat: np.ndarray, alpha: np.ndarray, weighted: np.ndarray) -> None:
    """Parts over the surface, in place (``flat`` indexes ``img``); coverage adds up (and radiance is
    averaged) where parts overlap. Pixels shared by two parts are written twice with the same value."""
    cover = np.zeros(img.size, np.float32)
    np.add.at(cover, flat, alpha)
    radiance = np.zeros(img.size, np.float32)
    np.add.at(radiance, flat, weighted)
    cov = cover[flat]
    a_hit = np.minimum(cov, 1.0)
    flat_img = img.reshape(-1)
    flat_img[flat] = flat_img[flat] * (1.0 - a_hit) + radiance[flat] / cov * a_hit


def _feeder_whole_frame(layer, lighting, px_per_mm, size_rc, walls_px, debris, geometry, rng):
    """The feeder frame before blur and noise, every step on the whole frame (walls and debris need it),
    and the debris' truth."""
    rows, cols = size_rc
    wt, wb, wl, wr = walls_px
    base, lamp_lit, lens = _surface_maps(lighting, size_rc, px_per_mm)
    img = (base + lamp_lit).astype(np.float32)  # the empty surface
    if layer is not None:
        img -= lamp_lit * _lamp_shadow(
            layer.rr, layer.cc, layer.alpha, layer.x_mm, layer.y_mm, layer.z_mm, lighting, px_per_mm, size_rc
        )
        _composite(img, layer.rr * cols + layer.cc, layer.alpha, layer.weighted)
    if wt or wb or wl or wr:
        # Wall tops: dark diffuse surfaces lit by the room and the lamp, never by the backlight.
        wall = np.float32(0.2 * (lighting.ambient + 0.5 * lighting.lamp_gain))
        img[:wt] = wall
        img[rows - wb :] = wall
        img[:, :wl] = wall
        img[:, cols - wr :] = wall
    debris_truth: list[tuple[float, float, float]] = []
    if debris > 0:
        dmask = np.zeros((rows, cols), np.uint8)
        for _ in range(int(debris)):
            x, y = float(rng.uniform(wl, cols - 1 - wr)), float(rng.uniform(wt, rows - 1 - wb))
            size = float(rng.uniform(1.5, max(2.0, 0.18 * geometry.od_mm * px_per_mm)))
            a1 = max(0.75, size / 2)
            a2 = max(0.75, a1 * float(rng.uniform(0.35, 1.0)))
            cv2.ellipse(dmask, ((x, y), (2 * a1, 2 * a2), float(rng.uniform(0, 180))), 255, -1, cv2.LINE_AA)
            debris_truth.append((x, y, size))
        img *= 1.0 - np.float32(0.75 / 255.0) * dmask
    img *= lens
    return img, debris_truth


def _feeder_windowed(layer, lighting, px_per_mm, size_rc, part_keys=None, frame_key=None) -> list:
    """The feeder frame after blur, before noise, computed where the parts and their shadows change it only
    (bit for bit :func:`_feeder_whole_frame` then the blur, without walls and debris), as windows over the
    blurred empty surface: [(values, (r0, r1, c0, c1))]. Parts closer than the blur's reach share one.
    ``part_keys`` (one per part, with ``frame_key`` all a window depends on): windows are memoised."""
    rows, cols = size_rc
    if layer is None:
        return []
    base, lamp_lit, lens = _surface_maps(lighting, size_rc, px_per_mm)
    sr, sc, sblur = _shadow_points(
        layer.rr, layer.cc, layer.x_mm, layer.y_mm, layer.z_mm, lighting, px_per_mm
    )
    s_reach = _blur_radius_px(sblur) + 1
    reach = _blur_radius_px(lighting.blur_sigma_px)
    starts = layer.bounds[:-1]
    lo_r = np.minimum(np.minimum.reduceat(layer.rr, starts), np.minimum.reduceat(sr, starts)) - s_reach
    hi_r = np.maximum(np.maximum.reduceat(layer.rr, starts), np.maximum.reduceat(sr, starts)) + s_reach + 1
    lo_c = np.minimum(np.minimum.reduceat(layer.cc, starts), np.minimum.reduceat(sc, starts)) - s_reach
    hi_c = np.maximum(np.maximum.reduceat(layer.cc, starts), np.maximum.reduceat(sc, starts)) + s_reach + 1
    # what each part can change, merged with every other box nearer than twice the blur's reach
    clusters = [([k], [int(lo_r[k]), int(hi_r[k]), int(lo_c[k]), int(hi_c[k])]) for k in range(len(starts))]
    gap = 2 * reach + 1
    merged = True
    while merged:
        merged = False
        for i in range(len(clusters)):
            bi = clusters[i][1]
            for j in range(i + 1, len(clusters)):
                bj = clusters[j][1]
                if (
                    bi[0] - gap < bj[1]
                    and bj[0] < bi[1] + gap
                    and bi[2] - gap < bj[3]
                    and bj[2] < bi[3] + gap
                ):
                    members = clusters[i][0] + clusters.pop(j)[0]
                    box = [min(bi[0], bj[0]), max(bi[1], bj[1]), min(bi[2], bj[2]), max(bi[3], bj[3])]
                    clusters[i] = (members, box)
                    merged = True
                    break
            if merged:
                break
    # Per cluster: the changed box C, the shadow's window S (C and one shadow-blur reach: as on the whole
    # frame there), the blur's input W (C and twice its reach) and its output P (C and once its reach).
    # Shadow points and part pixels are added up in atlases (every cluster's window back to back, one
    # add for all, so each pixel sums in the same order as on the whole frame); blurs run per window.
    cl = np.empty(len(starts), np.int64)
    out: list = [None] * len(clusters)
    keys: list = [None] * len(clusters)
    for n, (members, _) in enumerate(clusters):
        cl[members] = n
        if part_keys is not None:  # a cluster's window depends on its parts only (and the penumbra)
            keys[n] = (frame_key, tuple(part_keys[k] for k in sorted(members)), sblur)
            with _WINDOW_LOCK:
                out[n] = _WINDOW_MEMO.get(keys[n])
                if out[n] is not None:
                    _WINDOW_MEMO.move_to_end(keys[n])
    todo = [n for n in range(len(clusters)) if out[n] is None]
    if not todo:
        return out
    wins = {}
    geo = np.zeros((len(clusters), 4), np.int64)  # per cluster: shadow window width, offset; atlas the same
    s_off, w_off = 0, 0
    for n in todo:
        c_r0, c_r1, c_c0, c_c1 = clusters[n][1]
        c = (max(0, c_r0), min(rows, c_r1), max(0, c_c0), min(cols, c_c1))
        sw = (
            max(0, c[0] - s_reach),
            min(rows, c[1] + s_reach),
            *_lanes(c[2] - s_reach, c[3] + s_reach, cols),
        )
        ww = (
            max(0, c[0] - 2 * reach),
            min(rows, c[1] + 2 * reach),
            *_lanes(c[2] - 2 * reach, c[3] + 2 * reach, cols),
        )
        wins[n] = (c, sw, ww, s_off, w_off)
        geo[n] = (
            sw[3] - sw[2],
            s_off - sw[0] * (sw[3] - sw[2]) - sw[2],
            ww[3] - ww[2],
            w_off - ww[0] * (ww[3] - ww[2]) - ww[2],
        )
        s_off += (sw[1] - sw[0]) * (sw[3] - sw[2])
        w_off += (ww[1] - ww[0]) * (ww[3] - ww[2])
    pix = np.repeat(geo[cl], np.diff(layer.bounds), axis=0)  # per pixel of the layer
    mine = np.repeat(np.isin(cl, todo), np.diff(layer.bounds))
    ok = mine & (sr >= 0) & (sr < rows) & (sc >= 0) & (sc < cols)
    blocked = np.zeros(s_off, np.float32)
    np.add.at(blocked, sr[ok] * pix[ok, 0] + sc[ok] + pix[ok, 1], layer.alpha[ok])
    atlas = np.empty(w_off, np.float32)
    for c, sw, ww, so, wo in wins.values():
        h_s, w_s = sw[1] - sw[0], sw[3] - sw[2]
        shadow = cv2.GaussianBlur(
            np.minimum(blocked[so : so + h_s * w_s].reshape(h_s, w_s), 1.0), (0, 0), sblur
        )
        img = atlas[wo : wo + (ww[1] - ww[0]) * (ww[3] - ww[2])].reshape(ww[1] - ww[0], ww[3] - ww[2])
        np.add(base[ww[0] : ww[1], ww[2] : ww[3]], lamp_lit[ww[0] : ww[1], ww[2] : ww[3]], out=img)
        img[c[0] - ww[0] : c[1] - ww[0], c[2] - ww[2] : c[3] - ww[2]] -= (
            lamp_lit[c[0] : c[1], c[2] : c[3]]
            * shadow[c[0] - sw[0] : c[1] - sw[0], c[2] - sw[2] : c[3] - sw[2]]
        )
    _composite(atlas, layer.rr[mine] * pix[mine, 2] + layer.cc[mine] + pix[mine, 3], layer.alpha[mine],
               layer.weighted[mine])  # fmt: skip
    for n, (c, _, ww, _, wo) in wins.items():
        img = atlas[wo : wo + (ww[1] - ww[0]) * (ww[3] - ww[2])].reshape(ww[1] - ww[0], ww[3] - ww[2])
        img = img * lens[ww[0] : ww[1], ww[2] : ww[3]]
        if lighting.blur_sigma_px > 0:
            img = cv2.GaussianBlur(img, (0, 0), lighting.blur_sigma_px)
        p = (max(0, c[0] - reach), min(rows, c[1] + reach), max(0, c[2] - reach), min(cols, c[3] + reach))
        out[n] = (np.ascontiguousarray(img[p[0] - ww[0] : p[1] - ww[0], p[2] - ww[2] : p[3] - ww[2]]), p)
        if keys[n] is not None:
            out[n][0].setflags(write=False)
            with _WINDOW_LOCK:
                _WINDOW_MEMO[keys[n]] = out[n]
                while len(_WINDOW_MEMO) > _WINDOW_MEMO_MAX:
                    _WINDOW_MEMO.popitem(last=False)
    return out


#: Finished feeder windows by the parts in them (LRU, ~30 kB each): a scene where most parts stayed put
#: (after a pick) re-renders only the windows that changed. A lock: twins render in their own threads.
_WINDOW_MEMO: OrderedDict = OrderedDict()
_WINDOW_MEMO_MAX = 512
_WINDOW_LOCK = threading.Lock()


def render_feeder(
    poses,
    geometry: WasherGeometry,
    *,
    px_per_mm: float,
    lighting: Lighting,
    size_rc: tuple[int, int] = (768, 1024),
    rng: np.random.Generator,
    debris: int = 0,
    camera_height_mm: float = 500.0,
    metal: Metal | None = None,
    seed: int | None = None,
    walls_px: tuple[int, int, int, int] = (0, 0, 0, 0),
) -> tuple[np.ndarray, FeederTruth]:
    """Render the feeder camera image of washers at ``poses`` (uint8 Mono8, shape ``size_rc``).

    ``rng`` drives the sensor noise and the ``debris`` specks; the parts themselves are deterministic.
    Parts may be cut by the edge of the visible plate (``border_cut``) or touch each other
    (``touching``; coverage is blended where they overlap). ``walls_px`` = (top, bottom, left, right):
    bands of dark feeder wall along the frame edges (as in the real images); they hide what lies under
    them, and the plate's visible edge is then the wall's edge. ``seed`` is only recorded in the truth.
    """
    metal = metal or Metal()
    rows, cols = int(size_rc[0]), int(size_rc[1])
    if rows < 8 or cols < 8:
        raise ValueError(f"render_feeder: size_rc too small: {size_rc}")
    if px_per_mm <= 0:
        raise ValueError(f"render_feeder: px_per_mm must be > 0, got {px_per_mm}")
    if camera_height_mm <= 10 * geometry.od_mm:
        raise ValueError(f"render_feeder: camera_height_mm {camera_height_mm} is too close to the part")
    wt, wb, wl, wr = (int(v) for v in walls_px)
    if min(wt, wb, wl, wr) < 0 or wt + wb >= rows - 8 or wl + wr >= cols - 8:
        raise ValueError(f"render_feeder: walls_px {walls_px} must be >= 0 and leave a plate in {size_rc}")
    poses = tuple(poses)
    px_per_mm = float(px_per_mm)
    cy, cx = (rows - 1) / 2.0, (cols - 1) / 2.0
    sprites = _sprites(poses, geometry, px_per_mm, (rows, cols), camera_height_mm, metal)

    truths_raw = []
    parts = []
    for i, (pose, sp) in enumerate(zip(poses, sprites, strict=True)):
        r_lo, r_hi, c_lo, c_hi = sp.extent
        if r_lo >= wt and c_lo >= wl and r_hi < rows - wb and c_hi < cols - wr:
            truths_raw.append((pose, sp.solid_bbox, False))
            parts.append((i, slice(None)))
            continue
        inside = (sp.rr >= wt) & (sp.rr < rows - wb) & (sp.cc >= wl) & (sp.cc < cols - wr)
        solid = sp.alpha >= 0.5
        sel = solid & inside
        if np.any(sel):
            r_s, c_s = sp.rr[sel], sp.cc[sel]
            bbox = (
                int(c_s.min()),
                int(r_s.min()),
                int(c_s.max() - c_s.min() + 1),
                int(r_s.max() - r_s.min() + 1),
            )
        else:
            bbox = (0, 0, 0, 0)
        truths_raw.append((pose, bbox, bool(np.any(solid & ~inside))))
        if inside.any():
            parts.append((i, inside))

    layer = None
    if parts:
        cat = lambda name: np.concatenate([getattr(sprites[i], name)[m] for i, m in parts])  # noqa: E731
        rr, cc, a, z = cat("rr"), cat("cc"), cat("alpha"), cat("z_mm")
        alb = np.concatenate([np.full(len(sprites[i].rr[m]), poses[i].albedo, np.float32) for i, m in parts])
        x_mm = ((cc - cx) / px_per_mm).astype(np.float32)
        y_mm = ((rr - cy) / px_per_mm).astype(np.float32)
        shade = _shade_metal(
            cat("nx"), cat("ny"), cat("nz"), x_mm, y_mm, z, lighting, camera_height_mm, metal
        )
        sizes = np.array([len(sprites[i].rr[m]) for i, m in parts])
        layer = _Layer(rr, cc, a, x_mm, y_mm, z, a * shade * alb, np.concatenate([[0], np.cumsum(sizes)]))
    if wt or wb or wl or wr or debris > 0:
        img = _feeder_whole_frame(layer, lighting, px_per_mm, (rows, cols), walls_px, debris, geometry, rng)
        debris_truth = img[1]
        out = _finish(img[0], lighting, rng)
    else:
        debris_truth = []
        surface = _blurred_surface(lighting, (rows, cols), px_per_mm)
        frame_key = (geometry, px_per_mm, (rows, cols), camera_height_mm, metal, lighting)
        windows = _feeder_windowed(
            layer, lighting, px_per_mm, (rows, cols), [poses[i] for i, _ in parts], frame_key
        )
        out = _to_mono8(surface, lighting, rng, windows)
    truths = _feeder_truths(truths_raw, geometry, px_per_mm, camera_height_mm)
    return out, FeederTruth(tuple(truths), px_per_mm, lighting, seed, tuple(debris_truth), camera_height_mm)


def _radius_px(
    pose: WasherPose, geometry: WasherGeometry, px_per_mm: float, camera_height_mm: float
) -> float:
    """Projected tip radius: tips are at z = thickness + rise (correct) or near the surface (wrong side)."""
    z_tip = geometry.thickness_mm + geometry.tooth_rise_mm if pose.correct else geometry.thickness_mm
    return geometry.tip_radius_mm * px_per_mm * camera_height_mm / (camera_height_mm - z_tip)


def _feeder_truths(raw, geometry, px_per_mm, camera_height_mm) -> list[WasherTruth]:
    """Touching = tip circles closer than 1 px (they merge after thresholding); pickable = neither cut
    nor touching."""
    radii = np.array([_radius_px(p, geometry, px_per_mm, camera_height_mm) for p, _, _ in raw])
    xy = np.array([(p.x_px, p.y_px) for p, _, _ in raw]).reshape(-1, 2)
    d = np.hypot(xy[:, None, 0] - xy[None, :, 0], xy[:, None, 1] - xy[None, :, 1])
    close = d <= radii[:, None] + radii[None, :] + 1.0
    np.fill_diagonal(close, False)
    touching = close.any(axis=1)
    return [
        WasherTruth(pose, bbox, float(r), cut, bool(t), not cut and not bool(t))
        for (pose, bbox, cut), r, t in zip(raw, radii, touching, strict=True)
    ]


def _placement_px(geometry: WasherGeometry, px_per_mm: float) -> tuple[float, float]:
    """(radius a washer takes, centre spacing that keeps two apart: 1 px gap at least after blur), px."""
    r = geometry.tip_radius_mm * px_per_mm * 1.01 + 1.0
    return r, 2 * r + 3.0


#: the share of the plate that the washers' keep-apart discs may cover when they are dropped at random one
#: after another: random placement jams near half; at this share every try finds room (4000 draws a washer)
PLACEABLE_FILL = 0.30


def washers_that_fit(geometry: WasherGeometry, px_per_mm: float, size_rc: tuple[int, int]) -> int:
    """How many washers :func:`random_feeder_scene` places apart on a plate of ``size_rc`` with room to spare."""
    _, clear = _placement_px(geometry, px_per_mm)
    return int(PLACEABLE_FILL * size_rc[0] * size_rc[1] / (math.pi * (clear / 2) ** 2))


def random_feeder_scene(
    seed: int,
    n_washers: int,
    geometry: WasherGeometry,
    *,
    px_per_mm: float = 2.9,
    lighting: Lighting | None = None,
    frac_correct: float = 0.5,
    n_touching_pairs: int = 0,
    n_border_cut: int = 0,
    debris: int = 0,
    size_rc: tuple[int, int] = (768, 1024),
    camera_height_mm: float = 500.0,
    albedo_jitter: float = 0.12,
    defect_rate: float = 0.0,
    walls_px: tuple[int, int, int, int] = (0, 0, 0, 0),
) -> tuple[np.ndarray, FeederTruth]:
    """A random feeder image: ``n_washers`` parts, uniformly random rotation, each correct side up with
    probability ``frac_correct``, none overlapping except ``n_touching_pairs`` pairs in contact (counted
    in ``n_washers``) and ``n_border_cut`` parts cut by the edge of the visible plate (also counted).
    Per-part albedo is a batch factor (0.85..1.15) times a per-part jitter (relative sigma
    ``albedo_jitter``); ``defect_rate`` = probability that a part has one random tooth defect.
    ``walls_px``: see :func:`render_feeder`. Raises ValueError when the parts do not fit."""
    if n_washers < 0 or 2 * n_touching_pairs + n_border_cut > n_washers:
        raise ValueError(
            f"random_feeder_scene: n_washers {n_washers} must cover 2*n_touching_pairs + n_border_cut "
            f"({2 * n_touching_pairs + n_border_cut})"
        )
    if not 0.0 <= frac_correct <= 1.0:
        raise ValueError(f"random_feeder_scene: frac_correct must be in [0, 1], got {frac_correct}")
    rng = np.random.default_rng(seed)
    lighting = lighting or Lighting.backlit()
    rows, cols = size_rc
    wt, wb, wl, wr = walls_px
    x0, x1, y0, y1 = wl, cols - 1 - wr, wt, rows - 1 - wb  # visible plate, pixel centres
    r, clear = _placement_px(geometry, px_per_mm)
    centres: list[tuple[float, float]] = []

    def free(x: float, y: float, spacing: float = clear, skip: int = -1) -> bool:
        return all(math.hypot(x - a, y - b) >= spacing for i, (a, b) in enumerate(centres) if i != skip)

    def place(lo_x: float, hi_x: float, lo_y: float, hi_y: float) -> tuple[float, float]:
        for _ in range(4000):
            x, y = float(rng.uniform(lo_x, hi_x)), float(rng.uniform(lo_y, hi_y))
            if free(x, y):
                return x, y
        raise ValueError(
            f"random_feeder_scene: cannot place {n_washers} washers of {2 * r:.0f} px in {size_rc}"
        )

    for _ in range(n_border_cut):
        side = int(rng.integers(4))
        off = float(rng.uniform(-0.55, 0.45)) * r  # centre this far inside the edge
        if side == 0:
            c = place(x0 + r, x1 - r, y0 + off, y0 + off + 1e-6)
        elif side == 1:
            c = place(x0 + r, x1 - r, y1 - off - 1e-6, y1 - off)
        elif side == 2:
            c = place(x0 + off, x0 + off + 1e-6, y0 + r, y1 - r)
        else:
            c = place(x1 - off - 1e-6, x1 - off, y0 + r, y1 - r)
        centres.append(c)
    m = r + 2.0
    for _ in range(n_touching_pairs):
        for _ in range(4000):
            x, y = place(x0 + m, x1 - m, y0 + m, y1 - m)
            ang = float(rng.uniform(0, 2 * math.pi))
            # tip circles overlap by 1..7 %: the teeth meet (or mesh), the rings stay apart
            d = 2 * (r - 1.0) * float(rng.uniform(0.93, 0.99))
            x2, y2 = x + d * math.cos(ang), y + d * math.sin(ang)
            if x0 + m <= x2 <= x1 - m and y0 + m <= y2 <= y1 - m and free(x2, y2):
                centres.extend([(x, y), (x2, y2)])
                break
        else:
            raise ValueError("random_feeder_scene: cannot place a touching pair")
    while len(centres) < n_washers:
        centres.append(place(x0 + m, x1 - m, y0 + m, y1 - m))

    batch = float(rng.uniform(0.85, 1.15))
    poses = []
    for x, y in centres:
        defects: tuple[ToothDefect, ...] = ()
        if defect_rate > 0 and rng.random() < defect_rate:
            pos = float(rng.choice(geometry.positions_deg()))
            defects = (ToothDefect(pos, str(rng.choice(["missing", "short", "narrow", "wide", "bent"]))),)
        poses.append(
            WasherPose(
                x_px=x,
                y_px=y,
                rotation_deg=float(rng.uniform(0, 360)),
                correct=bool(rng.random() < frac_correct),
                defects=defects,
                albedo=float(np.clip(batch * (1 + albedo_jitter * rng.standard_normal()), 0.5, 1.6)),
            )
        )
    return render_feeder(
        poses, geometry, px_per_mm=px_per_mm, lighting=lighting, size_rc=size_rc, rng=rng, debris=debris,
        camera_height_mm=camera_height_mm, seed=seed, walls_px=walls_px,
    )  # fmt: skip


# ----------------------------------------------------------------------------------------- close-up

#: The inspection camera's frame (rows, cols)
CLOSEUP_SIZE_RC = (1024, 1360)


def render_empty_fixture(rng: np.random.Generator, size_rc: tuple[int, int] = CLOSEUP_SIZE_RC) -> np.ndarray:
    """The inspection camera's frame with nothing in the fixture: bright background and sensor noise only."""
    base = np.full(size_rc, 235, np.uint8)
    noise = rng.normal(0, 3, base.shape)
    return np.clip(base + noise, 0, 255).astype(np.uint8)


def render_closeup(
    geometry: WasherGeometry,
    *,
    defects: tuple[ToothDefect, ...] = (),
    px_per_mm: float = 36.0,
    rotation_deg: float = 0.0,
    center_offset_px: tuple[float, float] = (0.0, 0.0),
    lighting: Lighting | None = None,
    rng: np.random.Generator,
    size_rc: tuple[int, int] = CLOSEUP_SIZE_RC,
    correct: bool = True,
    camera_height_mm: float = 150.0,
    metal: Metal | None = None,
    albedo: float = 1.0,
    memo: bool = False,
) -> tuple[np.ndarray, CloseupTruth]:
    """One washer in the inspection fixture, seen from above (uint8 Mono8, ``size_rc``).

    The part centre is the image centre plus ``center_offset_px`` (dx, dy). ``defects`` change the teeth
    (see :class:`ToothDefect`). The fixture is a bright diffuse plate under the part; the hole shows it.

    ``memo``: keep what the part adds to the image (before noise) for the next close-up of the same part in
    the same pose, which then costs the sensor noise only. The part is drawn turned back by whole turns of
    its symmetry (:func:`symmetry_deg`, its defects turned forward as much): the same part in the same
    pose, so that every rotation of a good part is one of 120 / step poses. Worth it for a caller whose
    rotations repeat (whole degrees, say); a memo hit is the very image a miss would give.
    """
    metal = metal or Metal()
    lighting = lighting or Lighting.closeup()
    rows, cols = (int(size_rc[0]), int(size_rc[1]))
    if rows < 8 or cols < 8:
        raise ValueError(f"render_closeup: size_rc too small: {size_rc}")
    if px_per_mm <= 0:
        raise ValueError(f"render_closeup: px_per_mm must be > 0, got {px_per_mm}")
    if camera_height_mm <= 3 * geometry.od_mm:
        raise ValueError(f"render_closeup: camera_height_mm {camera_height_mm} is too close to the part")
    defects = tuple(defects)
    specs = tooth_specs(geometry, defects)
    draw_rot, draw_specs = rotation_deg, specs
    if memo:
        turns = math.floor(rotation_deg / symmetry_deg(geometry))
        draw_rot = rotation_deg - turns * symmetry_deg(geometry)
        turned = tuple(
            dataclasses.replace(d, position_deg=wrap_deg(d.position_deg + turns * symmetry_deg(geometry)))
            for d in defects
        )
        draw_specs = tooth_specs(geometry, turned)
    cy, cx = (rows - 1) / 2.0, (cols - 1) / 2.0
    x_c, y_c = cx + float(center_offset_px[0]), cy + float(center_offset_px[1])
    par = np.array([[(x_c - cx) / camera_height_mm, (y_c - cy) / camera_height_mm]])
    z_max = geometry.thickness_mm + geometry.tooth_rise_mm * 1.05
    r_px = (geometry.tip_radius_mm + 0.3) * px_per_mm * camera_height_mm / (camera_height_mm - z_max)
    half = math.ceil(r_px + float(np.hypot(*par[0])) * z_max + 3)
    x0, y0 = math.floor(x_c) - half, math.floor(y_c) - half
    c0, c1 = max(0, x0), min(cols, x0 + 2 * half + 1)
    r0, r1 = max(0, y0), min(rows, y0 + 2 * half + 1)
    if not (c1 > c0 and r1 > r0):  # the part lies outside the frame: the empty fixture
        out = _to_mono8(_blurred_surface(lighting, (rows, cols), float(px_per_mm)), lighting, rng)
    else:
        out = _closeup_composite(
            geometry, draw_specs, correct, draw_rot, (x_c, y_c), par, (r0, r1, c0, c1), px_per_mm,
            camera_height_mm, metal, albedo, lighting, (rows, cols), rng, memo,
        )  # fmt: skip
    truth = _closeup_truth(
        geometry, specs, defects, px_per_mm, rotation_deg, (x_c, y_c), correct, camera_height_mm
    )
    return out, truth


def _closeup_composite(
    geometry, specs, correct, rotation_deg, centre, par, part_box, px_per_mm, camera_height_mm, metal, albedo,
    lighting, size_rc, rng, memo=False,
) -> np.ndarray:  # fmt: skip
    """The close-up frame: the part, its shadow and the blur computed on the window they can change only;
    the rest of the frame is the blurred empty fixture (the same values, computed once). ``memo``: the
    window is kept for the next close-up of the same part in the same pose (:func:`render_closeup`)."""
    args = (geometry, specs, correct, rotation_deg, centre, par, part_box, px_per_mm, camera_height_mm, metal,
            albedo, lighting, size_rc)  # fmt: skip
    if memo:
        key = args[:5] + args[6:]  # par follows from the centre
        with _CLOSEUP_LOCK:
            window = _CLOSEUP_MEMO.get(key)
            if window is not None:
                _CLOSEUP_MEMO.move_to_end(key)
        if window is None:
            window = _closeup_window(*args)
            if window is not None:
                window[0].setflags(write=False)
            with _CLOSEUP_LOCK:
                _CLOSEUP_MEMO[key] = window
                while len(_CLOSEUP_MEMO) > _CLOSEUP_MEMO_MAX:
                    _CLOSEUP_MEMO.popitem(last=False)
    else:
        window = _closeup_window(*args)
    surface = _blurred_surface(lighting, size_rc, float(px_per_mm))
    return _to_mono8(surface, lighting, rng, () if window is None else (window,))


def _closeup_window(
    geometry, specs, correct, rotation_deg, centre, par, part_box, px_per_mm, camera_height_mm, metal, albedo,
    lighting, size_rc,
):  # fmt: skip
    """What the part changes in the blurred close-up: (float32 values, their box (r0, r1, c0, c1)), or None
    when no pixel of the part falls in the frame."""
    rows, cols = size_rc
    cy, cx = (rows - 1) / 2.0, (cols - 1) / 2.0
    x_c, y_c = centre
    r0, r1, c0, c1 = part_box
    qx = (np.arange(c0, c1) - x_c).astype(np.float32).reshape(1, 1, -1)
    qy = (np.arange(r0, r1) - y_c).astype(np.float32).reshape(1, -1, 1)
    px = _rasterise(qx, qy, [_Part(geometry, specs, correct)], np.array([rotation_deg]), par, px_per_mm,
                    camera_height_mm, metal)  # fmt: skip
    pw = c1 - c0
    rr, cc = px.flat // pw + r0, px.flat % pw + c0
    x_mm = ((cc - cx) / px_per_mm).astype(np.float32)
    y_mm = ((rr - cy) / px_per_mm).astype(np.float32)
    shade = _shade_metal(px.nx, px.ny, px.nz, x_mm, y_mm, px.z_mm, lighting, camera_height_mm, metal)
    if rr.size == 0:
        return None
    # what the part and its shadow change (sr0..), and around it the blur's reach twice: the inner reach is
    # pasted back, the outer one feeds the blur there with the same pixels as a whole-frame blur
    sr, sc, sblur = _shadow_points(rr, cc, x_mm, y_mm, px.z_mm, lighting, px_per_mm)
    s_reach = _blur_radius_px(sblur) + 1  # the shadow's window: its points and its blur's reach
    sh = (max(0, int(sr.min()) - s_reach), min(rows, int(sr.max()) + s_reach + 1),
          *_lanes(int(sc.min()) - s_reach, int(sc.max()) + s_reach + 1, cols))  # fmt: skip
    reach = _blur_radius_px(lighting.blur_sigma_px)
    ch = (min(r0, sh[0]), max(r1, sh[1]), min(c0, sh[2]), max(c1, sh[3]))
    wr0, wr1 = max(0, ch[0] - 2 * reach), min(rows, ch[1] + 2 * reach)
    wc0, wc1 = _lanes(ch[2] - 2 * reach, ch[3] + 2 * reach, cols)
    base, lamp_lit, lens = (m[wr0:wr1, wc0:wc1] for m in _surface_maps(lighting, size_rc, float(px_per_mm)))
    img = base + lamp_lit
    ok = (sr >= 0) & (sr < rows) & (sc >= 0) & (sc < cols)
    s_img = (slice(sh[0] - wr0, sh[1] - wr0), slice(sh[2] - wc0, sh[3] - wc0))
    img[s_img] -= lamp_lit[s_img] * _splat_shadow(sr[ok], sc[ok], px.alpha[ok], sblur, sh)
    flat = (rr - wr0) * (wc1 - wc0) + (cc - wc0)
    f_img = img.reshape(-1)
    f_img[flat] = f_img[flat] * (1.0 - px.alpha) + shade * np.float32(albedo) * px.alpha
    img = np.ascontiguousarray(img * lens, np.float32)
    if lighting.blur_sigma_px > 0:
        img = cv2.GaussianBlur(img, (0, 0), lighting.blur_sigma_px)
    ir0, ir1 = max(0, ch[0] - reach), min(rows, ch[1] + reach)
    ic0, ic1 = max(0, ch[2] - reach), min(cols, ch[3] + reach)
    return np.ascontiguousarray(img[ir0 - wr0 : ir1 - wr0, ic0 - wc0 : ic1 - wc0]), (ir0, ir1, ic0, ic1)


#: Close-up windows by part and pose (LRU, ~1.5 MB each at 29.5 px/mm), for ``render_closeup(memo=True)``;
#: a lock because twins render close-ups in their own threads.
_CLOSEUP_MEMO: OrderedDict = OrderedDict()
_CLOSEUP_MEMO_MAX = 64
_CLOSEUP_LOCK = threading.Lock()


def symmetry_deg(geometry: WasherGeometry) -> float:
    """The smallest rotation (deg) that maps a good part onto itself: its notches repeat with it (120 for
    three notches 120 deg apart, the pitch when there are none)."""
    n_pos = geometry.n_positions
    notches = {round(wrap_deg(n) / geometry.pitch_deg) % n_pos for n in geometry.notch_positions_deg}
    for k in range(1, n_pos + 1):
        if n_pos % k == 0 and {(j + k) % n_pos for j in notches} == notches:
            return k * geometry.pitch_deg
    return 360.0


def _closeup_truth(geometry, specs, defects, px_per_mm, rotation_deg, center, correct, camera_height_mm):
    b = math.radians(geometry.bend_deg)
    z_ring = geometry.thickness_mm if correct else geometry.thickness_mm + geometry.tooth_rise_mm
    k = px_per_mm * camera_height_mm / (camera_height_mm - z_ring)
    r_o = geometry.root_d_mm / 2
    teeth = []
    for s in specs:
        phi0 = math.radians(s.position_deg + rotation_deg)
        phi = phi0 + math.radians(s.skew_deg)
        mid = 0.5 * s.length_mm * math.cos(b)
        mx = r_o * math.cos(phi0) + mid * math.cos(phi)
        my = r_o * math.sin(phi0) + mid * math.sin(phi)
        rm = math.hypot(mx, my)
        teeth.append(
            {
                "angle_deg": wrap_deg(math.degrees(math.atan2(my, mx))),
                "width_deg": math.degrees(2 * math.atan2(s.width_mm / 2, rm)),
                "length_px": s.length_mm * math.cos(b) * k,
                "position_deg": s.position_deg,
                "defect": s.defect,
            }
        )
    notches = tuple(
        wrap_deg(n + rotation_deg)
        for n in geometry.notch_positions_deg
        if not any(s.defect == "extra" and abs(angle_diff_deg(s.position_deg, n)) < 1e-6 for s in specs)
    )
    return CloseupTruth(
        center_xy_px=(float(center[0]), float(center[1])),
        px_per_mm=float(px_per_mm),
        rotation_deg=float(rotation_deg),
        teeth=tuple(teeth),
        notches_deg=notches,
        defects=tuple(defects),
        tooth_count=len(teeth),
        ring_radius_px=r_o * k,
        hole_radius_px=geometry.id_mm / 2 * k,
        tip_radius_px=(r_o + geometry.tooth_length_mm * math.cos(b)) * k,
        correct=correct,
    )


# ------------------------------------------------------------------------------------------- bench


def bench_render(n_washers: int = 120, repeats: int = 7, seed: int = 0) -> dict[str, float]:
    """Time the renderers, best of ``repeats`` in ms of wall clock and of process CPU time: a 1024 x 768
    feeder frame with ``n_washers`` parts from a cold sprite cache (every part new) and warm (the same
    parts again: shading, shadows, compositing, noise), and a 1360 x 1024 close-up. Prints and returns."""
    g = WasherGeometry.kartridge()
    rng = np.random.default_rng(seed)
    _, truth = random_feeder_scene(seed, n_washers, g, px_per_mm=2.9)
    poses = [w.pose for w in truth.washers]
    light = Lighting.backlit()
    times: dict[str, list[tuple[float, float]]] = {"feeder_cold": [], "feeder_warm": [], "closeup": []}

    def timed(name, fn):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        times[name].append((time.perf_counter() - t0, time.process_time() - c0))

    for i in range(repeats):
        moved = [dataclasses.replace(p, x_px=p.x_px + 0.001 * (i + 1)) for p in poses]  # defeat the cache
        timed("feeder_cold", lambda m=moved: render_feeder(m, g, px_per_mm=2.9, lighting=light, rng=rng))
        timed("feeder_warm", lambda m=moved: render_feeder(m, g, px_per_mm=2.9, lighting=light, rng=rng))
        timed("closeup", lambda i=i: render_closeup(g, rng=rng, rotation_deg=7.0 * i))
    res: dict[str, float] = {}
    for name, tt in times.items():
        res[f"{name}_ms"] = 1000 * min(t for t, _ in tt)
        res[f"{name}_cpu_ms"] = 1000 * min(c for _, c in tt)
    print(f"n_washers={n_washers} " + " ".join(f"{k}={v:.1f}" for k, v in res.items()))
    return res


if __name__ == "__main__":
    bench_render()
