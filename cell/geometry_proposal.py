"""A recipe's geometry proposed from one close-up of a sample part: the inspection measures it without a nominal
(:func:`vision.teeth.inspect_closeup`), this turns the measurement into ``geometry`` values with tolerances.

Measured: tip, root and hole diameters, tooth count, the pitch (snapped to a divisor of 360), the notch
positions (on the pitch grid, in the image's angle convention, as ``ka-real`` has them), tooth width and length.
Not seen from above, kept from the recipe it starts from: ``thickness_mm`` and ``bend_deg``. The tolerances
are :data:`TOLERANCES`, starting points for the engineer to accept or edit; the recipe's rules then judge the
whole (a proposal that breaks one is shown with the rule at its field, not saved).
"""

from __future__ import annotations

import math
import statistics
from dataclasses import dataclass
from typing import Any

from vision.teeth import Inspection

#: Tolerance proposed per measured value: max(fraction of the nominal, floor), in the value's unit.
TOLERANCES = {
    "tooth_width_tol_mm": (0.12, 0.1),
    "tooth_length_tol_mm": (0.15, 0.1),
    "pitch_tol_deg": (0.075, 1.0),
}


@dataclass(frozen=True)
class Proposal:
    """``geometry``: the proposed values by YAML key; ``measured``: what the image gave (for the page)."""

    geometry: dict[str, Any]
    measured: dict[str, Any]


def _tol(key: str, nominal: float) -> float:
    frac, floor = TOLERANCES[key]
    return round(max(frac * nominal, floor), 2)


def propose_geometry(inspection: Inspection, px_per_mm: float, base: dict[str, Any]) -> Proposal:
    """The geometry of the washer in ``inspection`` (a close-up at ``px_per_mm``); ``base``: the geometry it
    replaces, for what a close-up cannot show."""
    if not px_per_mm > 0:
        raise ValueError(f"px_per_mm = {px_per_mm}: must be > 0")
    mm = 1.0 / px_per_mm
    od = round(2 * inspection.tip_radius_px * mm, 2)
    root = round(2 * inspection.root_radius_px * mm, 2)
    hole = round(2 * inspection.hole_radius_px * mm, 2)
    positions = max(1, round(360.0 / inspection.pitch_deg)) if inspection.pitch_deg > 0 else 0
    pitch = round(360.0 / positions, 6) if positions else base["pitch_deg"]
    notches = sorted(
        {round((n - inspection.grid_phase_deg) / pitch) * pitch % 360.0 for n in inspection.notches_deg}
    )
    widths = [t.width_mm for t in inspection.teeth if t.width_mm is not None]
    width = round(statistics.median(widths), 2) if widths else base["tooth_width_mm"]
    length = round((od - root) / 2, 2)
    geometry = dict(base) | {
        "od_mm": od,
        "id_mm": hole,
        "root_d_mm": root,
        "tooth_count": inspection.tooth_count,
        "pitch_deg": pitch,
        "notch_positions_deg": [int(a) if float(a).is_integer() else round(a, 3) for a in notches],
        "tooth_width_mm": width,
        "tooth_width_tol_mm": _tol("tooth_width_tol_mm", width),
        "tooth_length_mm": length,
        "tooth_length_tol_mm": _tol("tooth_length_tol_mm", length),
        "pitch_tol_deg": _tol("pitch_tol_deg", pitch),
    }
    measured = {
        "tip_d_mm": od,
        "root_d_mm": root,
        "hole_d_mm": hole,
        "teeth": inspection.tooth_count,
        "notches_deg": [round(n, 1) for n in inspection.notches_deg],
        "pitch_deg": round(inspection.pitch_deg, 2),
        "tooth_width_mm": width,
        "tooth_width_spread_mm": round(statistics.pstdev(widths), 3) if len(widths) > 1 else 0.0,
        "px_per_mm": px_per_mm,
        "tooth_arc_mm": round(math.pi * root * pitch / 360.0, 3),
    }
    return Proposal(geometry, measured)
