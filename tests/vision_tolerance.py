"""How close a faster vision path must stay to the version it replaced (issue 9, speed), where it is not the
same bits: the same decisions, numbers within these tolerances. Used by tests/test_vision_fast_path.py."""

from __future__ import annotations

import math

#: Pixel quantities (centres, radii, tooth lengths and widths).
TOL_PX = 0.02
#: Angles (tooth extents and centres, lean, notches, rotation).
TOL_DEG = 0.05
#: Millimetre measurements.
TOL_MM = 0.005


def _near(a, b, tol: float) -> bool:
    if a is None or b is None:
        return a is b
    if math.isnan(a) or math.isnan(b):
        return math.isnan(a) and math.isnan(b)
    return abs(a - b) <= tol


def _near_deg(a, b, tol: float = TOL_DEG) -> bool:
    if a is None or b is None:
        return a is b
    return abs((a - b + 180.0) % 360.0 - 180.0) <= tol


def inspection_differences(fast, slow) -> list[str]:
    """What differs beyond tolerance between two ``vision.teeth.Inspection`` results (empty: close)."""
    out = []
    for name in ("tooth_count", "verdict", "j_last", "j_right", "j_right_paper"):
        if getattr(fast, name) != getattr(slow, name):
            out.append(f"{name}: {getattr(fast, name)} != {getattr(slow, name)}")
    if [d.kind for d in fast.defects] != [d.kind for d in slow.defects]:
        out.append(f"defects: {fast.defects} != {slow.defects}")
    for da, db in zip(fast.defects, slow.defects, strict=False):
        if not _near_deg(da.position_deg, db.position_deg):
            out.append(f"defect position: {da} != {db}")
    if len(fast.notches_deg) != len(slow.notches_deg) or not all(
        _near_deg(a, b) for a, b in zip(fast.notches_deg, slow.notches_deg, strict=False)
    ):
        out.append(f"notches: {fast.notches_deg} != {slow.notches_deg}")
    for name in ("pitch_deg", "grid_phase_deg", "rotation_deg"):
        if not _near_deg(getattr(fast, name), getattr(slow, name)):
            out.append(f"{name}: {getattr(fast, name)} != {getattr(slow, name)}")
    for name in ("radius_px", "hole_radius_px", "root_radius_px", "tip_radius_px"):
        if not _near(getattr(fast, name), getattr(slow, name), TOL_PX):
            out.append(f"{name}: {getattr(fast, name)} != {getattr(slow, name)}")
    for a, b in zip(fast.center_xy_px, slow.center_xy_px, strict=True):
        if not _near(a, b, TOL_PX):
            out.append(f"center_xy_px: {fast.center_xy_px} != {slow.center_xy_px}")
    for i, (ta, tb) in enumerate(zip(fast.teeth, slow.teeth, strict=False)):
        for name in ("start_deg", "stop_deg", "width_deg", "center_deg", "lean_deg"):
            if not _near_deg(getattr(ta, name), getattr(tb, name)):
                out.append(f"tooth {i} {name}: {getattr(ta, name)} != {getattr(tb, name)}")
        for name in ("length_px", "width_px", "tip_radius_px"):
            if not _near(getattr(ta, name), getattr(tb, name), TOL_PX):
                out.append(f"tooth {i} {name}: {getattr(ta, name)} != {getattr(tb, name)}")
        for name in ("width_mm", "length_mm"):
            if not _near(getattr(ta, name), getattr(tb, name), TOL_MM):
                out.append(f"tooth {i} {name}: {getattr(ta, name)} != {getattr(tb, name)}")
        if ta.area_px != tb.area_px:
            out.append(f"tooth {i} area_px: {ta.area_px} != {tb.area_px}")
    return out


def identification_differences(fast, slow) -> list[str]:
    """What differs beyond tolerance between two ``vision.identify.Identification`` results (empty: close):
    the same washers in the same order with the same pickable flags and reasons, centres and radii (tip
    and hole) within ``TOL_PX``, the same clusters."""
    out = []
    if len(fast.washers) != len(slow.washers):
        return [f"{len(fast.washers)} washers != {len(slow.washers)}"]
    for i, (a, b) in enumerate(zip(fast.washers, slow.washers, strict=True)):
        if (a.pickable, a.reasons) != (b.pickable, b.reasons):
            out.append(f"washer {i}: pickable {a.pickable} {a.reasons} != {b.pickable} {b.reasons}")
        for name in ("x_px", "y_px", "radius_px", "hole_radius_px"):
            if not _near(getattr(a, name), getattr(b, name), TOL_PX):
                out.append(f"washer {i} {name}: {getattr(a, name)} != {getattr(b, name)}")
    if [(c.kind, c.est_washers) for c in fast.clusters] != [(c.kind, c.est_washers) for c in slow.clusters]:
        out.append(f"clusters: {fast.clusters} != {slow.clusters}")
    return out
