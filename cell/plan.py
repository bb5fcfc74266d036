"""The compiled recipe plan: every parameter the vision, the feeder strategy, the inspection and the runner
read, compiled once per session from the recipe, the cell config and the feeder calibration.

Each value has one source, named in the field's comment:

* the feeder camera's scale and principal point come from the calibration;
* the inspection camera's scale comes from the cell config (``calibration.inspection_px_per_mm``): it is a
  property of the rig (camera, lens, the taught inspection pose), not of the part, so a recipe never sets it;
* everything else comes from the recipe, with the derived values (size windows from ``od_mm`` and the
  scale, the tooth band from the pitch, the pick height with half the sheet thickness) computed here only.

Offline commands (``cell vision ...``, ``cell recipe qualify``) compile a plan from the recipe and the scales
given on their command line (:func:`compile_plan`); a cell compiles it from its config (:func:`plan_for_cell`).
``cell recipe show NAME --plan`` prints it.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from typing import Any

from cell.core.strategy import Action, FeederStrategy, StrategyRow
from cell.errors import InputError
from cell.recipe import Geometry, Recipe
from cell.recipe_vision import feature_params, identify_params, inspect_params, tooth_nominal, where
from vision.features import FeatureParams
from vision.identify import IdentifyParams
from vision.teeth import InspectParams, ToothNominal


@dataclass(frozen=True)
class RecipePlan:
    recipe_name: str
    recipe_digest: str  # recipe: the whole recipe, stored per part in the trace
    vision_digest: str  # recipe: geometry + vision, what an orientation model records and checks
    geometry: Geometry  # recipe: the nominal part (the simulated cell renders it)
    # feeder vision
    feeder_px_per_mm: float | None  # calibration (None offline without --px-per-mm)
    principal_point_xy_px: tuple[float, float] | None  # calibration (None: phase features off)
    identify: IdentifyParams | None  # recipe vision.feeder at feeder_px_per_mm (None: no window, no scale)
    features: FeatureParams  # recipe vision.feeder.polar + geometry.pitch_deg, aligned to the principal point
    min_confidence: float  # recipe vision.orientation.min_confidence
    tool_ypr_deg: tuple[float, float, float]  # cell config poses.tool_ypr_deg (picking orientation)
    # inspection
    inspection_px_per_mm: float | None  # cell config calibration.inspection_px_per_mm
    inspect: InspectParams  # recipe vision.inspection at inspection_px_per_mm
    nominal: ToothNominal  # recipe geometry
    unchecked: tuple[str, ...]  # measurements that need inspection_px_per_mm when it is missing
    # feeder strategy
    strategy: tuple[StrategyRow, ...]  # recipe feeder.strategy
    motions: tuple[tuple[Action, int, int], ...]  # recipe feeder motions: (action, reps, speed)
    max_flips_without_pick: int  # recipe feeder
    max_failed_picks: int
    max_vision_retries: int
    max_empty_dispenses: int
    # robot and pallet
    speed_pct: int  # recipe robot
    approach_dz_mm: float
    pick_dz_mm: float  # recipe robot.pick_dz_mm + geometry.thickness_mm / 2: gripper above the feeder plane
    grip_with_open: bool  # recipe robot.grip_with == "open"
    settle_s: float  # recipe robot.settle_s: wait after the gripper closes on a part, before lifting it
    pallet_rows: int  # recipe pallet
    pallet_cols: int
    pallet_pitch_x_mm: float
    pallet_pitch_y_mm: float
    reject_capacity: int

    source: str = ""  # the recipe file, for error messages

    def feeder_identify(self) -> IdentifyParams:
        """``identify``, or ``InputError`` when the plan has no feeder size window (offline, no scale)."""
        if self.identify is None:
            raise InputError(
                self.source, "vision.feeder.size_px is not set: pass --size-px MIN MAX or --px-per-mm"
            )
        return self.identify

    def feeder_strategy(self) -> FeederStrategy:
        return FeederStrategy(self.strategy, {a: (reps, speed) for a, reps, speed in self.motions})

    def to_dict(self) -> dict[str, Any]:
        """Plain data (JSON types) of every field."""
        out: dict[str, Any] = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.name == "source":
                continue
            if f.name == "geometry":
                v = v.model_dump(mode="json")
            elif f.name == "strategy":
                v = [row.text() for row in v]
            elif f.name == "motions":
                v = {a.value: {"reps": reps, "speed": speed} for a, reps, speed in v}
            elif dataclasses.is_dataclass(v):
                v = dataclasses.asdict(v)
            out[f.name] = v
        return json.loads(json.dumps(out))  # tuples -> lists

    def format(self) -> str:
        """The plan as indented text, one value a line, grouped as in the dataclass."""
        lines: list[str] = []

        def emit(key: str, value: Any, indent: int) -> None:
            pad = "  " * indent
            if isinstance(value, dict):
                lines.append(f"{pad}{key}:")
                for k, v in value.items():
                    emit(k, v, indent + 1)
            elif isinstance(value, list) and value and isinstance(value[0], str) and key == "strategy":
                lines.append(f"{pad}{key}:")
                lines.extend(f"{pad}  {i:>2}  {row}" for i, row in enumerate(value))
            else:
                lines.append(f"{pad}{key}: {json.dumps(value)}")

        for k, v in self.to_dict().items():
            emit(k, v, 0)
        return "\n".join(lines)


def compile_plan(
    recipe: Recipe,
    *,
    feeder_px_per_mm: float | None,
    principal_point_xy_px: tuple[float, float] | None,
    inspection_px_per_mm: float | None,
    tool_ypr_deg: tuple[float, float, float] = (0.0, 180.0, 0.0),
    feeder_size_px: tuple[float, float] | None = None,
) -> RecipePlan:
    """The plan of ``recipe`` for a camera set-up given value by value (``feeder_size_px`` overrides the
    recipe's feeder size window, as ``--size-px`` does). Raises ``InputError`` naming the recipe field."""
    f, r, p, g = recipe.feeder, recipe.robot, recipe.pallet, recipe.geometry
    return RecipePlan(
        recipe_name=recipe.name,
        recipe_digest=recipe.digest,
        vision_digest=recipe.vision_digest,
        geometry=g,
        feeder_px_per_mm=feeder_px_per_mm,
        principal_point_xy_px=principal_point_xy_px,
        identify=identify_params(recipe, feeder_px_per_mm, feeder_size_px),
        features=feature_params(recipe, principal_point_xy_px),
        min_confidence=float(recipe.vision.orientation.min_confidence),
        tool_ypr_deg=tuple(float(v) for v in tool_ypr_deg),
        inspection_px_per_mm=inspection_px_per_mm,
        inspect=inspect_params(recipe, inspection_px_per_mm),
        nominal=tooth_nominal(recipe, inspection_px_per_mm),
        unchecked=() if inspection_px_per_mm is not None else ("width", "length"),
        strategy=tuple(f.strategy),
        motions=tuple((a, reps, speed) for a, (reps, speed) in f.motion_params().items()),
        max_flips_without_pick=f.max_flips_without_pick,
        max_failed_picks=f.max_failed_picks,
        max_vision_retries=f.max_vision_retries,
        max_empty_dispenses=f.max_empty_dispenses,
        speed_pct=r.speed_pct,
        approach_dz_mm=r.approach_dz_mm,
        pick_dz_mm=r.pick_dz_mm + g.thickness_mm / 2,
        grip_with_open=r.grip_with == "open",
        settle_s=float(r.settle_s),
        pallet_rows=p.rows,
        pallet_cols=p.cols,
        pallet_pitch_x_mm=p.pitch_x_mm,
        pallet_pitch_y_mm=p.pitch_y_mm,
        reject_capacity=p.reject_capacity,
        source=where(recipe),
    )


def plan_for_cell(recipe: Recipe, cfg: Any, calibration: Any) -> RecipePlan:
    """The plan of ``recipe`` on the cell of ``cfg`` (a ``cell.config.CellConfig``) with its feeder
    ``calibration`` (a ``vision.calibration.Calibration``)."""
    return compile_plan(
        recipe,
        feeder_px_per_mm=calibration.px_per_mm,
        principal_point_xy_px=calibration.principal_point_xy_px,
        inspection_px_per_mm=cfg.calibration.inspection_px_per_mm,
        tool_ypr_deg=tuple(cfg.poses.tool_ypr_deg),
    )
