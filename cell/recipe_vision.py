"""The vision parameters of a recipe: one translation from recipe fields to the vision's parameter objects,
used by the command line and by the running cell alike."""

from __future__ import annotations

from typing import Any

from cell.errors import InputError
from vision.features import FeatureParams, tooth_band_for_pitch
from vision.identify import IdentifyParams
from vision.polar import PolarParams
from vision.teeth import InspectParams, ToothNominal


def params_from_recipe(
    recipe: Any,
    px_per_mm: float | None = None,
    size_px: tuple[float, float] | None = None,
    *,
    principal_point_xy_px: tuple[float, float] | None = None,
) -> tuple[IdentifyParams, FeatureParams, float]:
    """(IdentifyParams, FeatureParams, min_confidence) of a recipe (``cell.recipe.Recipe``).

    The size window is ``size_px`` if given, else the recipe's ``vision.feeder.size_px``, else
    ``od_mm * px_per_mm * (1 -/+ size_tol_frac)``; clearance needs ``px_per_mm``. The orientation
    features' phase terms are aligned to ``principal_point_xy_px`` (the feeder calibration's), and off
    without one; the polar grid is scaled by the hole radius, the tip/hole ratio learned in training.
    """
    fv = recipe.vision.feeder
    where = str(getattr(recipe, "source", None) or getattr(recipe, "name", "recipe"))
    if size_px is None and fv.size_px is not None:
        size_px = (float(fv.size_px[0]), float(fv.size_px[1]))
    if size_px is None:
        if px_per_mm is None:
            raise InputError(where, "vision.feeder.size_px is not set: pass --size-px MIN MAX or --px-per-mm")
        d = recipe.geometry.od_mm * px_per_mm
        size_px = (d * (1 - fv.size_tol_frac), d * (1 + fv.size_tol_frac))
    ip = IdentifyParams(
        size_px=size_px,
        max_aspect_dev=float(fv.max_aspect_dev),
        fill_min=float(fv.fill_min),
        fill_max=float(fv.fill_max),
        clearance_px=float(fv.clearance_mm) * px_per_mm if px_per_mm else 0.0,
        px_per_mm=px_per_mm,
    )
    pol = fv.polar
    n_angles = int(pol.n_angles)
    fp = FeatureParams.for_camera(
        principal_point_xy_px,
        n_angles=n_angles,
        n_pixels=int(pol.n_pixels),
        l_ignored_frac=float(pol.l_ignored_frac),
        tooth_band=tooth_band_for_pitch(float(recipe.geometry.pitch_deg), n_angles=n_angles),
    )
    return ip, fp, float(recipe.vision.orientation.min_confidence)


def inspect_params_from_recipe(
    recipe: Any, px_per_mm: float | None = None
) -> tuple[InspectParams, ToothNominal, list[str]]:
    """(InspectParams, ToothNominal, unchecked) from a ``cell.recipe.Recipe``.

    The scale is ``px_per_mm`` if given, else ``vision.inspection.px_per_mm``; without one the width and
    length checks cannot be made and are listed in ``unchecked``. The nominal tooth length is the recipe's
    ``tooth_length_mm``, which the recipe defines as the radial root-to-tip length, i.e. what the camera sees.
    """
    g = recipe.geometry
    vi = recipe.vision.inspection
    where = str(getattr(recipe, "source", None) or getattr(recipe, "name", "recipe"))
    scale = (
        px_per_mm if px_per_mm is not None else (float(vi.px_per_mm) if vi.px_per_mm is not None else None)
    )
    if vi.size_px is not None:
        size_px = (float(vi.size_px[0]), float(vi.size_px[1]))
    elif scale is not None:
        size_px = tuple(float(v) for v in vi.size_window_px(float(g.od_mm), scale))
    else:
        size_px = InspectParams().size_px
    try:
        params = InspectParams(
            size_px=size_px,
            polar=PolarParams(int(vi.polar.n_angles), int(vi.polar.n_pixels), float(vi.polar.l_ignored_frac)),
            px_per_mm=scale,
        )
    except ValueError as exc:
        raise InputError(where, f"vision.inspection: {exc}") from None
    unchecked = [] if scale is not None else ["width", "length"]
    nominal = ToothNominal(
        tooth_count=int(g.tooth_count),
        pitch_deg=float(g.pitch_deg),
        notch_positions_deg=tuple(float(n) for n in g.notch_positions_deg),
        tooth_width_mm=float(g.tooth_width_mm) if scale is not None else None,
        tooth_width_tol_mm=float(g.tooth_width_tol_mm),
        tooth_length_mm=float(g.tooth_length_mm) if scale is not None else None,
        tooth_length_tol_mm=float(g.tooth_length_tol_mm),
        pitch_tol_deg=float(g.pitch_tol_deg),
    )
    return params, nominal, unchecked
