"""Washer recipes: one YAML file per washer size, validated into a frozen pydantic model.

A recipe says what the part looks like (``geometry``), how the vision finds, orients and inspects it
(``vision``), how the feeder moves and decides (``feeder``, with the decision table of
:mod:`cell.core.strategy`), how the robot picks (``robot``) and where good parts go (``pallet``).

Conventions: lengths in mm, angles in degrees, times in s, robot speed in percent; units are in the
field names. Angles on the washer are measured from the washer's reference direction (image +x in the
inspection camera), tooth and notch centres sit on the grid ``k * pitch_deg``.

Every bad value is refused with :class:`cell.errors.RecipeError` whose ``where`` is the file and whose
message names the field path, the bad value and what is allowed. The recipe's :attr:`Recipe.digest`
(sha256 of the canonical JSON of the validated model) is what the trace DB stores per part: comments,
key order and spelling of equal values (``0`` vs ``"==0"``) do not change it.
"""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path
from typing import Annotated, Any, Literal

import yaml
from pydantic import (
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    PrivateAttr,
    ValidationError,
    model_validator,
)

from cell.core.strategy import DEFAULT_TABLE, REPS_MAX, Action, StrategyRow, check_table
from cell.errors import RecipeError
from cell.schema_errors import cross_error, format_validation_error, number_only
from inputs.files import read_text_limited
from inputs.yaml_text import MAX_RECIPE_BYTES, load_yaml_text

SCHEMA_VERSION = 1
Num = Annotated[float, BeforeValidator(number_only)]
Int = Annotated[int, BeforeValidator(number_only)]
#: Shipped recipes: ``<repo>/recipes``.
RECIPES_DIR = Path(__file__).resolve().parents[1] / "recipes"


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, populate_by_name=True)


class Geometry(_Section):
    """Nominal washer geometry and the inspection tolerances."""

    od_mm: Num = Field(
        ge=5, le=40, description="outer diameter at the tooth tips in mm; the KArtridge family spans 15..26.5"
    )
    id_mm: Num = Field(gt=0, le=40, description="inner (hole) diameter in mm")
    root_d_mm: Num = Field(gt=0, le=40, description="ring diameter at the tooth roots in mm")
    thickness_mm: Num = Field(gt=0, le=5, description="sheet thickness in mm")
    tooth_count: Int = Field(ge=1, le=120, description="number of teeth")
    pitch_deg: Num = Field(gt=0, le=180, description="angle between neighbouring tooth positions in degrees")
    notch_positions_deg: tuple[Num, ...] = Field(
        default=(), description="centres of the toothless notches in degrees, on the pitch grid, 0 <= a < 360"
    )
    tooth_width_mm: Num = Field(
        ge=1.0, le=3.0, description="tooth width at mid-length in mm; the family spans 1.4..2.11"
    )
    tooth_width_tol_mm: Num = Field(gt=0, le=1, description="allowed tooth width deviation in mm")
    tooth_length_mm: Num = Field(gt=0, le=10, description="radial tooth length from root to tip in mm")
    tooth_length_tol_mm: Num = Field(gt=0, le=2, description="allowed tooth length deviation in mm")
    pitch_tol_deg: Num = Field(
        gt=0, le=10, description="allowed deviation of a tooth centre from its grid angle"
    )
    bend_deg: Num = Field(ge=0, le=60, description="bend of the teeth out of the ring plane in degrees")

    @property
    def positions(self) -> int:
        """Tooth + notch positions around the washer (360 / pitch)."""
        return round(360.0 / self.pitch_deg)

    @model_validator(mode="after")
    def _consistent(self) -> Geometry:
        if not self.id_mm < self.root_d_mm:
            raise cross_error("id_mm", self.id_mm, f"must be < root_d_mm ({self.root_d_mm})")
        if not self.root_d_mm < self.od_mm:
            raise cross_error("root_d_mm", self.root_d_mm, f"must be < od_mm ({self.od_mm})")
        expected_len = (self.od_mm - self.root_d_mm) / 2
        if abs(self.tooth_length_mm - expected_len) > self.tooth_length_tol_mm + 1e-9:
            raise cross_error(
                "tooth_length_mm",
                self.tooth_length_mm,
                f"must be (od_mm - root_d_mm) / 2 = {expected_len:.3f} within tooth_length_tol_mm "
                f"({self.tooth_length_tol_mm})",
            )
        if abs(360.0 / self.pitch_deg - self.positions) > 1e-6:
            raise cross_error("pitch_deg", self.pitch_deg, "must divide 360 into a whole number of positions")
        if self.tooth_count + len(self.notch_positions_deg) != self.positions:
            raise cross_error(
                "tooth_count",
                self.tooth_count,
                f"tooth_count + {len(self.notch_positions_deg)} notches must be 360 / pitch_deg = {self.positions}",
            )
        for i, a in enumerate(self.notch_positions_deg):
            if not 0 <= a < 360:
                raise cross_error(f"notch_positions_deg.{i}", a, "must be in 0 <= a < 360")
            k = a / self.pitch_deg
            if abs(k - round(k)) > 1e-6:
                raise cross_error(
                    f"notch_positions_deg.{i}",
                    a,
                    f"must be on the pitch grid (a multiple of {self.pitch_deg} deg)",
                )
        if len(set(self.notch_positions_deg)) != len(self.notch_positions_deg):
            raise cross_error(
                "notch_positions_deg", list(self.notch_positions_deg), "has duplicate positions"
            )
        # A tooth must leave a gap to its neighbour on the root circle.
        arc_mm = math.pi * self.root_d_mm * self.pitch_deg / 360.0
        if self.tooth_width_mm + self.tooth_width_tol_mm >= arc_mm:
            raise cross_error(
                "tooth_width_mm",
                self.tooth_width_mm,
                f"tooth_width_mm + tooth_width_tol_mm must be < the pitch arc at the root circle ({arc_mm:.3f} mm)",
            )
        if self.tooth_width_tol_mm >= self.tooth_width_mm:
            raise cross_error("tooth_width_tol_mm", self.tooth_width_tol_mm, "must be < tooth_width_mm")
        return self


class Polar(_Section):
    """Polar resampling of a washer: ``n_angles`` rays, ``n_pixels`` samples from ``l_ignored_frac * r``
    out to the radius ``r`` (teeth included)."""

    n_angles: Int = Field(ge=8, le=1440, description="number of rays")
    n_pixels: Int = Field(ge=4, le=400, description="samples along each ray")
    l_ignored_frac: Num = Field(ge=0, lt=1, description="inner part of each ray skipped, as a fraction of r")


def _check_window(window: tuple[Num, Num] | None, field: str) -> None:
    if window is not None and not 0 < window[0] < window[1]:
        raise cross_error(field, list(window), "must be [min, max] with 0 < min < max (pixels)")


def _window(
    window: tuple[Num, Num] | None, tol_frac: float, od_mm: float, px_per_mm: float
) -> tuple[float, float]:
    if window is not None:
        return window
    if px_per_mm <= 0:
        raise ValueError(f"px_per_mm = {px_per_mm}: must be > 0")
    od_px = od_mm * px_per_mm
    return od_px * (1 - tol_frac), od_px * (1 + tol_frac)


class FeederVision(_Section):
    """Finding washers on the feeder image."""

    size_px: tuple[Num, Num] | None = Field(
        default=None, description="[min, max] bounding-box side in px; if absent derived from od_mm and px/mm"
    )
    size_tol_frac: Num = Field(
        default=0.15, gt=0, lt=0.5, description="size window = od_mm * px/mm * (1 -/+ size_tol_frac)"
    )
    max_aspect_dev: Num = Field(default=0.2, gt=0, le=1, description="allowed |w/h - 1| of a blob")
    fill_min: Num = Field(
        default=0.2, ge=0, le=1, description="min blob area / bounding-box area (ring fill)"
    )
    fill_max: Num = Field(
        default=0.9, ge=0, le=1, description="max blob area / bounding-box area (ring fill)"
    )
    clearance_mm: Num = Field(
        default=3.0, ge=0, le=30, description="free space needed around a part for the gripper fingers, mm"
    )
    polar: Polar = Field(default=Polar(n_angles=50, n_pixels=25, l_ignored_frac=0.0))

    @model_validator(mode="after")
    def _check(self) -> FeederVision:
        _check_window(self.size_px, "size_px")
        if not self.fill_min < self.fill_max:
            raise cross_error("fill_min", self.fill_min, f"must be < fill_max ({self.fill_max})")
        return self

    def size_window_px(self, od_mm: float, px_per_mm: float) -> tuple[float, float]:
        """[min, max] blob side in px: ``size_px`` if given, else from the calibration's px/mm."""
        return _window(self.size_px, self.size_tol_frac, od_mm, px_per_mm)


class OrientationVision(_Section):
    """Front/back classification of each washer on the feeder."""

    min_confidence: Num = Field(
        default=0.8,
        ge=0.5,
        le=1,
        description="below this classifier probability a washer counts as unknown, for a model trained where "
        "its threshold could not be tuned on held-out images (`cell vision train` tunes each model's own)",
    )
    model: str | None = Field(
        default=None, description="classifier file; relative paths are relative to the recipe file"
    )


class InspectionVision(_Section):
    """Close-range tooth inspection."""

    size_px: tuple[Num, Num] | None = Field(default=None, description="[min, max] bounding-box side in px")
    size_tol_frac: Num = Field(default=0.15, gt=0, lt=0.5, description="size window tolerance around od")
    polar: Polar = Field(default=Polar(n_angles=360, n_pixels=60, l_ignored_frac=0.667))

    @model_validator(mode="before")
    @classmethod
    def _no_scale(cls, data: Any) -> Any:
        # The camera scale is the rig's (cell config), not the part's: one source, so a recipe cannot set it.
        if isinstance(data, dict) and "px_per_mm" in data:
            raise cross_error(
                "px_per_mm",
                data["px_per_mm"],
                "is the inspection rig's scale: set calibration.inspection_px_per_mm in the cell config "
                "(offline: --px-per-mm)",
            )
        return data

    @model_validator(mode="after")
    def _check(self) -> InspectionVision:
        _check_window(self.size_px, "size_px")
        return self

    def size_window_px(self, od_mm: float, px_per_mm: float) -> tuple[float, float]:
        """[min, max] blob side in px: ``size_px`` if given, else from the inspection camera's px/mm."""
        return _window(self.size_px, self.size_tol_frac, od_mm, px_per_mm)


class Vision(_Section):
    feeder: FeederVision = Field(default_factory=FeederVision)
    orientation: OrientationVision = Field(default_factory=OrientationVision)
    inspection: InspectionVision = Field(default_factory=InspectionVision)


class Motion(_Section):
    """Repetitions and speed of one Anyfeed motion."""

    reps: Int = Field(ge=1, le=10, description="repetitions, 1..10")
    speed: Int = Field(ge=1, le=10, description="Anyfeed speed, 1..10")


class PurgeMotion(Motion):
    reps: Int = Field(ge=1, le=REPS_MAX[Action.PURGE], description="repetitions, 1..127")


class Feeder(_Section):
    """Anyfeed motion parameters, the decision table and the retry budgets."""

    dispense: Motion
    flip: Motion
    feed_forward: Motion = Field(alias="feed-forward")
    feed_backward: Motion = Field(alias="feed-backward")
    flip_forward: Motion = Field(alias="flip-forward")
    flip_backward: Motion = Field(alias="flip-backward")
    purge: PurgeMotion
    strategy: tuple[StrategyRow, ...] = Field(
        default=tuple(StrategyRow.model_validate(r) for r in DEFAULT_TABLE),
        description="decision table, first matching row wins, last row is the default",
    )
    max_flips_without_pick: Int = Field(
        default=10, ge=1, le=100, description="flips in a row before an alarm"
    )
    max_failed_picks: Int = Field(default=3, ge=1, le=20, description="failed picks in a row before an alarm")
    max_vision_retries: Int = Field(default=2, ge=0, le=10, description="re-grabs after a vision failure")
    max_empty_dispenses: Int = Field(
        default=3,
        ge=1,
        le=20,
        description="dispenses that bring no part before the hopper counts as empty (starved)",
    )

    @model_validator(mode="after")
    def _check(self) -> Feeder:
        check_table(self.strategy)
        return self

    def motion(self, action: Action) -> Motion:
        if action is Action.PICK:
            raise ValueError("pick is not a feeder motion")
        return getattr(self, action.value.replace("-", "_"))

    def motion_params(self) -> dict[Action, tuple[int, int]]:
        """(reps, speed) per feeder motion, for :class:`cell.core.strategy.FeederStrategy`."""
        return {a: (self.motion(a).reps, self.motion(a).speed) for a in Action if a is not Action.PICK}


class Robot(_Section):
    speed_pct: Int = Field(ge=1, le=100, description="V+ SPEED in percent of monitor speed")
    approach_dz_mm: Num = Field(
        gt=0, le=200, description="approach/depart height above pick and place poses, mm"
    )
    pick_dz_mm: Num = Field(ge=-5, le=50, description="pick height offset above the feeder plane, mm")
    grip_with: Literal["open", "close"] = Field(
        description="'open' grips the inner hole from inside, 'close' grips the rim"
    )
    settle_s: Num = Field(default=0.2, ge=0, le=5, description="wait after the gripper moves, s")


class Pallet(_Section):
    rows: Int = Field(ge=1, le=50, description="pallet rows")
    cols: Int = Field(ge=1, le=50, description="pallet columns")
    pitch_x_mm: Num = Field(gt=0, le=200, description="slot spacing along pallet x, mm")
    pitch_y_mm: Num = Field(gt=0, le=200, description="slot spacing along pallet y, mm")
    reject_capacity: Int = Field(
        ge=1, le=10000, description="parts the reject bin holds before it must be emptied"
    )

    @property
    def slots(self) -> int:
        return self.rows * self.cols


class Recipe(_Section):
    """A validated, immutable washer recipe."""

    schema_version: Literal[1] = Field(description=f"recipe schema version; this cell reads {SCHEMA_VERSION}")
    name: str = Field(
        min_length=1, max_length=64, pattern=r"^[a-z0-9][a-z0-9-]*$", description="lower case, digits and '-'"
    )
    description: str = Field(default="", max_length=2000)
    geometry: Geometry
    vision: Vision = Field(default_factory=Vision)
    feeder: Feeder
    robot: Robot
    pallet: Pallet

    _source: Path | None = PrivateAttr(default=None)

    @model_validator(mode="after")
    def _cross(self) -> Recipe:
        od = self.geometry.od_mm
        for axis in ("x", "y"):
            pitch = getattr(self.pallet, f"pitch_{axis}_mm")
            if pitch < od:
                raise cross_error(
                    f"pallet.pitch_{axis}_mm", pitch, f"must be >= geometry.od_mm ({od}): parts would overlap"
                )
        return self

    @property
    def source(self) -> Path | None:
        """The file this recipe was loaded from, if any."""
        return self._source

    def canonical(self) -> dict[str, Any]:
        """Plain data with the YAML key names: what the digest and :meth:`to_yaml` are made of."""
        return self.model_dump(mode="json", by_alias=True)

    @property
    def digest(self) -> str:
        """sha256 hex of the canonical JSON (sorted keys, no whitespace)."""
        return _sha256_json(self.canonical())

    def vision_canonical(self) -> dict[str, Any]:
        """The part of :meth:`canonical` the vision reads: ``geometry`` and ``vision`` (finding, orientation,
        inspection), without ``vision.orientation.model``, the pointer to the model that carries this digest.
        The feeder motions, the robot and the pallet are left out: changing them needs no retraining."""
        c = self.canonical()
        vision = dict(c["vision"])
        vision["orientation"] = {k: v for k, v in vision["orientation"].items() if k != "model"}
        return {"geometry": c["geometry"], "vision": vision}

    @property
    def vision_digest(self) -> str:
        """sha256 hex of :meth:`vision_canonical`: the recipe digest an orientation model records and checks."""
        return _sha256_json(self.vision_canonical())

    def to_yaml(self) -> str:
        """YAML of the validated recipe (comments of the source file are not kept)."""
        return yaml.safe_dump(self.canonical(), sort_keys=False, allow_unicode=True, width=100)

    def model_path(self) -> Path | None:
        """The orientation classifier file resolved against the recipe's directory."""
        model = self.vision.orientation.model
        if model is None:
            return None
        p = Path(model)
        if not p.is_absolute() and self._source is not None:
            p = self._source.parent / p
        return p


def _sha256_json(data: Any) -> str:
    """sha256 hex of the canonical JSON of ``data`` (sorted keys, no whitespace)."""
    text = json.dumps(data, sort_keys=True, separators=(",", ":"), ensure_ascii=True)
    return hashlib.sha256(text.encode()).hexdigest()


# --- loading -----------------------------------------------------------------------------------------


def parse_yaml(text: str, where: str) -> dict[str, Any]:
    """YAML text -> mapping, or RecipeError with ``where`` = ``file:line:col`` for syntax errors and the
    limits of :mod:`inputs.yaml_text` (depth, aliases, duplicate keys)."""
    data = load_yaml_text(text, where, RecipeError)
    if data is None:
        raise RecipeError(where, "empty file: a recipe is a mapping with schema_version, name, geometry, ...")
    if not isinstance(data, dict):
        raise RecipeError(where, f"top level must be a mapping of sections, got {type(data).__name__}")
    return data


def validate_recipe(data: dict[str, Any], where: str) -> Recipe:
    """Validate plain data, mapping pydantic errors to one RecipeError line."""
    try:
        return Recipe.model_validate(data)
    except ValidationError as exc:
        raise RecipeError(where, format_validation_error(exc, Recipe)) from None


def resolve(path_or_name: str | Path, recipes_dir: Path | None = None) -> Path:
    """A path (has a directory part or a .yaml/.yml suffix) as is; a bare name -> ``recipes/<name>.yaml``."""
    p = Path(path_or_name)
    if p.suffix in (".yaml", ".yml") or len(p.parts) > 1:
        return p
    base = recipes_dir or RECIPES_DIR
    candidate = base / f"{p.name}.yaml"
    if not candidate.is_file():
        names = ", ".join(list_recipes(base)) or "none"
        raise RecipeError(str(path_or_name), f"no recipe named {p.name!r} in {base} (available: {names})")
    return candidate


def list_recipes(recipes_dir: Path | None = None) -> list[str]:
    base = recipes_dir or RECIPES_DIR
    return sorted(p.stem for p in base.glob("*.yaml")) if base.is_dir() else []


def load_recipe(path_or_name: str | Path, *, recipes_dir: Path | None = None) -> Recipe:
    """Load and validate a recipe file or a shipped recipe by name."""
    path = resolve(path_or_name, recipes_dir)
    where = str(path)
    text = read_text_limited(path, MAX_RECIPE_BYTES, RecipeError, "a recipe")
    recipe = validate_recipe(parse_yaml(text, where), where)
    recipe._source = path
    return recipe


def _set_path(data: Any, path: list[str], value: Any, spec: str) -> None:
    node = data
    for i, key in enumerate(path[:-1]):
        here = ".".join(path[: i + 1])
        if isinstance(node, list):
            if not (key.isdigit() and int(key) < len(node)):
                raise RecipeError("--set", f"{spec}: no item {here!r} (indexes 0..{len(node) - 1})")
            node = node[int(key)]
        elif key not in node:
            raise RecipeError("--set", f"{spec}: no section {here!r}")
        elif isinstance(node[key], dict | list):
            node = node[key]
        else:
            raise RecipeError("--set", f"{spec}: {here!r} is a value, not a section")
    last = path[-1]
    if isinstance(node, list):
        if not (last.isdigit() and int(last) < len(node)):
            raise RecipeError("--set", f"{spec}: {'.'.join(path)!r}: index out of range 0..{len(node) - 1}")
        node[int(last)] = value
    else:
        node[last] = value  # an unknown key is refused by validation, with the allowed keys


def derive_recipe(base: Recipe, sets: list[str]) -> Recipe:
    """A new recipe from ``base`` with ``key.path=value`` changes (values parsed as YAML), re-validated.

    List items are addressed by index (``feeder.strategy.0.then=flip``)."""
    data = base.canonical()
    for spec in sets:
        key, sep, raw = spec.partition("=")
        key = key.strip()
        if not sep or not key:
            raise RecipeError("--set", f"{spec!r}: expected key.path=value")
        path = key.split(".")
        if any(not p for p in path):
            raise RecipeError("--set", f"{spec!r}: empty part in key path")

        def refused(_where: str, message: str, spec=spec) -> RecipeError:
            return RecipeError("--set", f"{spec!r}: value is not valid YAML ({message})")

        # the one YAML reader (inputs.yaml_text), with its limits, for a value typed on the command line too
        value = load_yaml_text(raw, "--set", refused) if raw.strip() else ""
        _set_path(data, path, value, spec)
    where = f"{base.source or base.name} with --set " + " ".join(sets)
    recipe = validate_recipe(data, where)
    recipe._source = base.source
    return recipe
