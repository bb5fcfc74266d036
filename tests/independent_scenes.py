"""Feeder scenes from a renderer that shares nothing with ``sim_adapters.render``: a test set built to
break orientation features that lean on that renderer's physics.

What differs from the project's renderer, on purpose:

* the lamp is overhead, on the camera axis, and the camera's principal point is *not* the image centre:
  there is no parallax and no lamp-relative shading, so phase features aligned to the image centre (or
  to the washer's own light gradient) carry no orientation;
* each washer has its own gain (0.8..1.25, its steel's reflectivity), and each image its own blur and
  noise, so brightness and sharpness say nothing about the orientation;
* the orientation cue is a sub-pixel radial brightness effect confined to the edges: a correct washer's
  hole edge has a bright bevel 0.4 px wide (catching the overhead lamp), an incorrect washer's tooth tips
  have one instead. Reading it needs the polar grid placed to a fraction of a pixel, while the stamped
  tooth tips scatter by 0.25 px from part to part (the punched hole does not).

Geometry (px at the image plane): hole radius 17.5, tooth roots 21.75, tips 25 (the ka-real proportions
id/od = 0.7 at 2.5 px/mm); 15 teeth on a 20 deg pitch with 3 notches. Supersampled 4 x 4 per pixel.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

PX_PER_MM = 2.5
R_HOLE, R_ROOT, R_TIP = 17.5, 21.75, 25.0
POSITIONS, NOTCHES = 18, (3, 9, 15)  # notch positions on the 20 deg grid (60, 180, 300 deg)
TOOTH_HALF_DEG = 5.5
BEVEL_PX = 0.4
PRINCIPAL_POINT = (612.0, 301.0)  # off the image centre (511.5, 383.5)
SIZE_RC = (768, 1024)


@dataclass(frozen=True)
class Pose:
    x_px: float
    y_px: float
    correct: bool


@dataclass(frozen=True)
class Washer:
    pose: Pose
    pickable: bool = True  # placed clear of each other and of the border


@dataclass(frozen=True)
class Truth:
    """Duck-types the project renderer's truth (``washers[i].pose.{x_px, y_px, correct}``)."""

    washers: tuple[Washer, ...]


def _washer_patch(
    dx: float, dy: float, rot_deg: float, correct: bool, r_tip: float, ss: int = 4
) -> tuple[np.ndarray, np.ndarray]:
    """Coverage (0..1) and bevel fraction of one washer on a (2*R+3)^2 patch; (dx, dy) = sub-pixel offset
    of the centre from the patch centre, ``r_tip`` this washer's tip radius."""
    half = int(np.ceil(R_TIP)) + 2
    n = 2 * half + 1
    o = (np.arange(n * ss) + 0.5) / ss - 0.5 - half
    x, y = np.meshgrid(o - dx, o - dy)
    r = np.hypot(x, y)
    a = (np.degrees(np.arctan2(y, x)) - rot_deg) % 360.0
    pitch = 360.0 / POSITIONS
    k = np.round(a / pitch).astype(int) % POSITIONS
    off = np.abs(((a - k * pitch) + 180.0) % 360.0 - 180.0)
    is_tooth_pos = ~np.isin(k, NOTCHES)
    ring = (r >= R_HOLE) & (r < R_ROOT)
    tooth = (r >= R_ROOT - 0.01) & (r < r_tip) & is_tooth_pos & (off <= TOOTH_HALF_DEG)
    metal = ring | tooth
    bevel = metal & (r < R_HOLE + BEVEL_PX) if correct else tooth & (r > r_tip - BEVEL_PX)
    cov = metal.reshape(n, ss, n, ss).mean(axis=(1, 3))
    bev = bevel.reshape(n, ss, n, ss).mean(axis=(1, 3))
    return cov, bev


def render_scene(seed: int, n_washers: int, orientation: bool | None = None) -> tuple[np.ndarray, Truth]:
    """One 1024x768 Mono8 frame and its truth. ``orientation``: True / False for an image of one class (as
    the paper trains), None for a random orientation per washer."""
    rng = np.random.default_rng(seed)
    h, w = SIZE_RC
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    # Overhead lamp over the principal point: cos^3-like fall-off with the distance from it.
    d2 = ((xx - PRINCIPAL_POINT[0]) ** 2 + (yy - PRINCIPAL_POINT[1]) ** 2) / (1400.0**2)
    lamp = (1.0 / (1.0 + d2) ** 1.5).astype(np.float32)
    plate = 215.0 * lamp
    metal_level = 45.0
    img = plate.copy()
    margin = R_TIP + 4
    placed: list[tuple[float, float]] = []
    poses = []
    tries = 0
    while len(placed) < n_washers and tries < 20000:
        tries += 1
        cx, cy = rng.uniform(margin, w - margin), rng.uniform(margin, h - margin)
        if any((cx - px) ** 2 + (cy - py) ** 2 < (2 * R_TIP + 14) ** 2 for px, py in placed):
            continue
        placed.append((cx, cy))
        correct = bool(rng.random() < 0.5) if orientation is None else bool(orientation)
        gain = rng.uniform(0.8, 1.25)
        ix, iy = int(round(cx)), int(round(cy))
        # Stamped tooth tips scatter from part to part (sd 0.25 px); the punched hole does not.
        r_tip = R_TIP + rng.normal(0.0, 0.25)
        cov, bev = _washer_patch(cx - ix, cy - iy, rng.uniform(0, 360), correct, r_tip)
        half = cov.shape[0] // 2
        sl = np.s_[iy - half : iy + half + 1, ix - half : ix + half + 1]
        base = plate[sl]
        steel = metal_level * gain * lamp[sl]
        # The bevel reflects the overhead lamp: a third of the way from the steel's grey to the plate's.
        bright = steel + 0.33 * (base - steel)
        img[sl] = base * (1 - cov) + steel * (cov - bev) + bright * bev
        poses.append(Pose(float(cx), float(cy), correct))
    blur = rng.uniform(0.7, 0.8)
    img = cv2.GaussianBlur(img, (0, 0), blur)
    img = img + rng.normal(0.0, rng.uniform(1.5, 2.5), img.shape).astype(np.float32)
    out = np.clip(np.round(img), 0, 255).astype(np.uint8)
    return out, Truth(tuple(Washer(p) for p in poses))
