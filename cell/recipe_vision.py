"""Recipe fields -> the vision's parameter objects, one section at a time. Only :mod:`cell.plan` calls these:
everything else reads the compiled plan, so each value has one source."""

from __future__ import annotations

from typing import Any

from cell.errors import InputError
from vision.features import FeatureParams, tooth_band_for_pitch
from vision.identify import IdentifyParams
from vision.polar import PolarParams
from vision.teeth import InspectParams, ToothNominal


def where(recipe: Any) -> str:
    """The recipe's file (or name) for error messages."""
    return str(getattr(recipe, "source", None) or getattr(recipe, "name", "recipe"))


def identify_params(
    recipe: Any, px_per_mm: float | None, size_px: tuple[float, float] | None = None
) -> IdentifyParams | None:
    """The feeder identification of ``recipe`` (a ``cell.recipe.Recipe``) at the feeder camera's scale.

    The size window is ``size_px`` if given, else the recipe's ``vision.feeder.size_px``, else
    ``od_mm * px_per_mm * (1 -/+ size_tol_frac)``; None when there is neither a window nor a scale.
    Clearance needs ``px_per_mm``."""
    fv = recipe.vision.feeder
    if size_px is None and fv.size_px is not None:
        size_px = (float(fv.size_px[0]), float(fv.size_px[1]))
    if size_px is None:
        if px_per_mm is None:
            return None
        d = recipe.geometry.od_mm * px_per_mm
        size_px = (d * (1 - fv.size_tol_frac), d * (1 + fv.size_tol_frac))
    return IdentifyParams(
        size_px=size_px,
        max_aspect_dev=float(fv.max_aspect_dev),
        fill_min=float(fv.fill_min),
        fill_max=float(fv.fill_max),
        clearance_px=float(fv.clearance_mm) * px_per_mm if px_per_mm else 0.0,
        px_per_mm=px_per_mm,
    )


def feature_params(recipe: Any, principal_point_xy_px: tuple[float, float] | None) -> FeatureParams:
    """The orientation features: the recipe's polar grid, the tooth band of its pitch, the phase terms aligned
    to the feeder calibration's principal point (off without one); the polar grid is scaled by the hole
    radius, the tip/hole ratio learned in training."""
    pol = recipe.vision.feeder.polar
    n_angles = int(pol.n_angles)
    return FeatureParams.for_camera(
        principal_point_xy_px,
        n_angles=n_angles,
        n_pixels=int(pol.n_pixels),
        l_ignored_frac=float(pol.l_ignored_frac),
        tooth_band=tooth_band_for_pitch(float(recipe.geometry.pitch_deg), n_angles=n_angles),
    )


def inspect_params(recipe: Any, px_per_mm: float | None) -> InspectParams:
    """The close-up inspection at the inspection camera's scale ``px_per_mm`` (None: uncalibrated, the size
    window must then be the recipe's ``vision.inspection.size_px``)."""
    vi = recipe.vision.inspection
    if vi.size_px is not None:
        size_px = (float(vi.size_px[0]), float(vi.size_px[1]))
    elif px_per_mm is not None:
        size_px = tuple(float(v) for v in vi.size_window_px(float(recipe.geometry.od_mm), px_per_mm))
    else:
        size_px = InspectParams().size_px
    try:
        return InspectParams(
            size_px=size_px,
            polar=PolarParams(int(vi.polar.n_angles), int(vi.polar.n_pixels), float(vi.polar.l_ignored_frac)),
            px_per_mm=px_per_mm,
        )
    except ValueError as exc:
        raise InputError(where(recipe), f"vision.inspection: {exc}") from None


def tooth_nominal(recipe: Any, px_per_mm: float | None) -> ToothNominal:
    """The nominal teeth. The length is the recipe's ``tooth_length_mm``, which the recipe defines as the
    radial root-to-tip length, i.e. what the camera sees; width and length are checked only with a scale."""
    g = recipe.geometry
    return ToothNominal(
        tooth_count=int(g.tooth_count),
        pitch_deg=float(g.pitch_deg),
        notch_positions_deg=tuple(float(n) for n in g.notch_positions_deg),
        tooth_width_mm=float(g.tooth_width_mm) if px_per_mm is not None else None,
        tooth_width_tol_mm=float(g.tooth_width_tol_mm),
        tooth_length_mm=float(g.tooth_length_mm) if px_per_mm is not None else None,
        tooth_length_tol_mm=float(g.tooth_length_tol_mm),
        pitch_tol_deg=float(g.pitch_tol_deg),
    )
