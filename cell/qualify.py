"""Recipe qualification: run a recipe over folders of sample images and judge each image against its labels,
like a feeder vendor's test mode. ``cell recipe qualify`` prints the table; :mod:`cell.report.qualify_page`
writes the HTML with the overlays.

Per feeder image: washers found, pickable, orientation counts of the pickable washers (with ``--model``),
each compared with its label where the labels CSV gives one. Per close-up: tooth count, notches and verdict against the labels, and
each measurement's margin to its tolerance (worst tooth; negative = out of tolerance).

Labels CSVs (one row per image, ``image`` is the file name in the folder; a blank cell is not checked):

* feeder: ``image,washers[,pickable][,correct][,incorrect][,px_per_mm]``
* close-up: ``image,teeth[,notches][,verdict][,px_per_mm]`` (``verdict``: ok | defect)

``px_per_mm`` is that image's camera scale (sample images are often taken at different scales); otherwise the
command line's. An image passes when every labelled value matches; without labels, a feeder image passes
when washers are found and a close-up when it can be inspected. With labels, every image needs a row and every
row an image.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cell.errors import InputError
from cell.plan import RecipePlan, compile_plan
from cell.recipe import Recipe
from inputs.csv_table import choice, number, read_csv
from vision.errors import VisionInputError
from vision.identify import Identification, identify
from vision.imageio import read_gray
from vision.teeth import Inspection, angle_diff, inspect_closeup

IMAGE_SUFFIXES = (".png", ".tif", ".tiff", ".bmp", ".jpg", ".jpeg", ".pgm")
FEEDER_COLUMNS = ("washers", "pickable", "correct", "incorrect")
CLOSEUP_COLUMNS = ("teeth", "notches", "verdict")
VERDICTS = ("ok", "defect")


@dataclass(frozen=True)
class Check:
    """One labelled value: what was measured, what the label says, whether they agree."""

    name: str
    measured: Any
    expected: Any

    @property
    def ok(self) -> bool:
        return self.expected is None or self.measured == self.expected


@dataclass(frozen=True)
class Margin:
    """A measurement against its tolerance, worst tooth: ``margin = tol - max |measured - nominal|``."""

    name: str
    unit: str
    worst_deviation: float
    tolerance: float

    @property
    def margin(self) -> float:
        return self.tolerance - self.worst_deviation


@dataclass(frozen=True, eq=False)
class ImageResult:
    kind: str  # "feeder" | "closeup"
    image: str  # file name
    path: Path
    checks: tuple[Check, ...]
    margins: tuple[Margin, ...] = ()
    error: str | None = None  # the image could not be read or measured
    px_per_mm: float | None = None
    identification: Identification | None = None
    orientations: tuple = ()
    inspection: Inspection | None = None
    pixels: np.ndarray | None = field(default=None, repr=False)

    @property
    def failures(self) -> list[str]:
        if self.error is not None:
            return [self.error]
        return [f"{c.name} {c.measured} (label {c.expected})" for c in self.checks if not c.ok]

    @property
    def passed(self) -> bool:
        return not self.failures

    def value(self, name: str) -> Any:
        return next((c.measured for c in self.checks if c.name == name), None)

    def to_dict(self) -> dict:
        return {
            "kind": self.kind,
            "image": self.image,
            "passed": self.passed,
            "failures": self.failures,
            "px_per_mm": self.px_per_mm,
            "checks": [
                {"name": c.name, "measured": c.measured, "label": c.expected, "ok": c.ok} for c in self.checks
            ],
            "margins": [
                {
                    "name": m.name,
                    "unit": m.unit,
                    "worst_deviation": round(m.worst_deviation, 4),
                    "tolerance": m.tolerance,
                    "margin": round(m.margin, 4),
                }
                for m in self.margins
            ],
        }


@dataclass(frozen=True, eq=False)
class Qualification:
    recipe_name: str
    vision_digest: str
    model: str | None
    results: tuple[ImageResult, ...]

    @property
    def passed(self) -> bool:
        return all(r.passed for r in self.results)

    @property
    def failed(self) -> list[ImageResult]:
        return [r for r in self.results if not r.passed]

    def to_dict(self) -> dict:
        return {
            "recipe": self.recipe_name,
            "vision_digest": self.vision_digest,
            "model": self.model,
            "passed": self.passed,
            "images": [r.to_dict() for r in self.results],
        }

    def format_table(self) -> str:
        lines = [
            f"recipe {self.recipe_name} (vision sha256:{self.vision_digest[:12]}), model {self.model or '-'}"
        ]
        feeder = [r for r in self.results if r.kind == "feeder"]
        if feeder:
            lines.append(
                f"{'feeder image':<36} {'washers':>8} {'pickable':>9} {'correct':>8} {'incorrect':>10} {'unknown':>8}  result"
            )
            for r in feeder:
                cells = [_cell(r, n) for n in (*FEEDER_COLUMNS, "unknown")]
                lines.append(
                    f"{r.image:<36} {cells[0]:>8} {cells[1]:>9} {cells[2]:>8} {cells[3]:>10} {cells[4]:>8}  {_verdict(r)}"
                )
        closeups = [r for r in self.results if r.kind == "closeup"]
        if closeups:
            lines.append(
                f"{'close-up image':<36} {'teeth':>7} {'notches':>8} {'verdict':>8}  margins (worst tooth)  result"
            )
            for r in closeups:
                margins = ", ".join(f"{m.name} {m.margin:+.3f} {m.unit}" for m in r.margins) or "-"
                lines.append(
                    f"{r.image:<36} {_cell(r, 'teeth'):>7} {_cell(r, 'notches'):>8} {_cell(r, 'verdict'):>8}  {margins}  {_verdict(r)}"
                )
        n_fail = len(self.failed)
        lines.append(
            f"{len(self.results) - n_fail} of {len(self.results)} images pass"
            + ("" if not n_fail else ": FAILED")
        )
        return "\n".join(lines)


def _cell(r: ImageResult, name: str) -> str:
    """``measured`` or ``measured/label`` (a label mismatch is marked with ``!``)."""
    c = next((c for c in r.checks if c.name == name), None)
    if c is None:
        return "-"
    if c.expected is None:
        return str(c.measured)
    return f"{c.measured}" if c.ok else f"{c.measured}!={c.expected}"


def _verdict(r: ImageResult) -> str:
    return "pass" if r.passed else "FAIL: " + "; ".join(r.failures)


# ------------------------------------------------------------------------------------------------ labels


def images_in(folder: Path, where: str) -> list[Path]:
    if not folder.is_dir():
        raise InputError(where, f"{folder}: not a folder")
    found = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file())
    if not found:
        raise InputError(where, f"{folder}: no images ({', '.join(IMAGE_SUFFIXES)})")
    return found


#: The largest count a label may give (a feeder image of the SX240 holds a few hundred washers at most; a
#: washer has at most 120 teeth, the recipe's bound).
LABEL_MAX = {"washers": 10_000, "pickable": 10_000, "correct": 10_000, "incorrect": 10_000}
LABEL_MAX |= {"teeth": 120, "notches": 120}


def read_labels(path: Path, columns: tuple[str, ...], required: str) -> dict[str, dict[str, Any]]:
    """Rows of a labels CSV by image file name; blank cells are None. Bad input -> InputError naming the
    file and line (the one CSV reader: BOM, extra cells, types, ranges)."""
    rows = read_csv(
        path,
        required=("image", required),
        allowed=(*(c for c in columns if c != required), "px_per_mm"),
        error=InputError,
        what="a labels",
    )
    out: dict[str, dict[str, Any]] = {}
    for row in rows:
        image = row.cells["image"]
        if not image:
            raise InputError(row.where, "image is empty")
        if image in out:
            raise InputError(row.where, f"{image}: second row for the same image")
        values = {
            col: _parse(row.cells.get(col, ""), col, row.where) if row.cells.get(col) else None
            for col in (*columns, "px_per_mm")
        }
        _consistent(values, row.where)
        out[image] = values
    return out


def write_labels(path: Path, rows: dict[str, dict[str, Any]], columns: tuple[str, ...]) -> None:
    """A labels CSV as ``read_labels`` reads it (None: a blank cell), rows by image name, replaced atomically."""
    import csv
    import io

    from vision.imageio import write_bytes_atomic

    buf = io.StringIO()
    out = csv.writer(buf, lineterminator="\n")
    out.writerow(("image", *columns))
    for image in sorted(rows):
        out.writerow((image, *("" if rows[image].get(c) is None else rows[image][c] for c in columns)))
    write_bytes_atomic(path, buf.getvalue().encode())


def _parse(raw: str, col: str, where: str) -> Any:
    if col == "verdict":
        return choice(raw, col, where, InputError, VERDICTS)
    if col == "px_per_mm":
        return number(raw, col, where, InputError, lo=0, hi=1000, lo_open=True)
    return number(raw, col, where, InputError, integer=True, lo=0, hi=LABEL_MAX.get(col))


def _consistent(values: dict[str, Any], where: str) -> None:
    """Counts of one feeder image that cannot all be true (more pickable washers than washers)."""
    washers = values.get("washers")
    if washers is None:
        return
    for col in ("pickable", "correct", "incorrect"):
        if values.get(col) is not None and values[col] > washers:
            raise InputError(where, f"{col} {values[col]} is more than washers {washers}")
    if (values.get("correct") or 0) + (values.get("incorrect") or 0) > washers:
        raise InputError(where, f"correct + incorrect is more than washers {washers}")


def _pair_labels(
    images: list[Path], labels: dict[str, dict] | None, where: str
) -> list[tuple[Path, dict | None]]:
    """(image, its label row) pairs: ``{}`` without a labels file, None for an image the file has no row for."""
    if labels is None:
        return [(p, {}) for p in images]
    names = {p.name for p in images}
    extra = sorted(set(labels) - names)
    if extra:
        raise InputError(where, f"labels for images not in the folder: {', '.join(extra)}")
    return [(p, labels.get(p.name)) for p in images]


NO_ROW = "no row in the labels file"


# ---------------------------------------------------------------------------------------------- judging


def _plan(recipe: Recipe, feeder_px_per_mm: float | None, inspection_px_per_mm: float | None) -> RecipePlan:
    return compile_plan(
        recipe,
        feeder_px_per_mm=feeder_px_per_mm,
        principal_point_xy_px=None,
        inspection_px_per_mm=inspection_px_per_mm,
    )


def qualify_feeder(
    path: Path, labels: dict | None, recipe: Recipe, px_per_mm: float | None, model
) -> ImageResult:
    if labels is None:
        return ImageResult("feeder", path.name, path, (), error=NO_ROW, px_per_mm=px_per_mm)
    scale = labels.get("px_per_mm") or px_per_mm
    plan = _plan(recipe, scale, None)
    unlabelled = not labels
    try:
        image = read_gray(path)
        ident = identify(image, plan.feeder_identify())
        orient = tuple(model.predict(image, ident)) if model is not None else ()
    except (VisionInputError, InputError) as exc:
        return ImageResult("feeder", path.name, path, (), error=str(exc), px_per_mm=scale)
    found = len(ident.washers)
    checks = [
        Check("washers", found, labels.get("washers")),
        Check("pickable", sum(w.pickable for w in ident.washers), labels.get("pickable")),
    ]
    if model is not None:  # the orientation the cell acts on: of the washers it may pick
        got = [o.label for o, w in zip(orient, ident.washers, strict=True) if w.pickable]
        checks += [
            Check("correct", got.count("correct"), labels.get("correct")),
            Check("incorrect", got.count("incorrect"), labels.get("incorrect")),
            Check("unknown", got.count("unknown"), None),
        ]
    elif labels.get("correct") is not None or labels.get("incorrect") is not None:
        return ImageResult(
            "feeder",
            path.name,
            path,
            tuple(checks),
            error="orientation labelled but no --model given",
            px_per_mm=scale,
        )
    error = "no washers found" if unlabelled and found == 0 else None
    return ImageResult("feeder", path.name, path, tuple(checks), (), error, scale, ident, orient, None, image)


def qualify_closeup(
    path: Path,
    labels: dict | None,
    recipe: Recipe,
    px_per_mm: float | None,
    *,
    pixels: np.ndarray | None = None,
) -> ImageResult:
    """The close-up at ``path`` (or its ``pixels``, already read: a camera's frame) inspected with ``recipe`` at
    its label row's scale (else ``px_per_mm``) and checked against that row."""
    if labels is None:
        return ImageResult("closeup", path.name, path, (), error=NO_ROW, px_per_mm=px_per_mm)
    scale = labels.get("px_per_mm") or px_per_mm
    plan = _plan(recipe, None, scale)
    try:
        image = read_gray(path) if pixels is None else pixels
        res = inspect_closeup(image, plan.inspect, plan.nominal)
    except (VisionInputError, InputError) as exc:
        return ImageResult("closeup", path.name, path, (), error=str(exc), px_per_mm=scale)
    checks = (
        Check("teeth", res.tooth_count, labels.get("teeth")),
        Check("notches", len(res.notches_deg), labels.get("notches")),
        Check("verdict", res.verdict, labels.get("verdict")),
    )
    return ImageResult(
        "closeup", path.name, path, checks, margins(res, plan), None, scale, None, (), res, image
    )


def margins(res: Inspection, plan: RecipePlan) -> tuple[Margin, ...]:
    """Each measurement's worst deviation from nominal against its tolerance (the inspection's own checks)."""
    n, teeth = plan.nominal, res.teeth
    if not teeth:
        return ()
    grid = np.array([float(angle_diff(t.center_deg, res.grid_phase_deg)) for t in teeth])
    pitch_dev = (
        np.abs(grid - np.round(grid / res.pitch_deg) * res.pitch_deg)
        if res.pitch_deg
        else np.zeros(len(teeth))
    )
    out = [
        Margin("pitch", "deg", float(pitch_dev.max()), n.pitch_tol_deg),
        Margin("lean", "deg", float(max(abs(t.lean_deg) for t in teeth)), n.max_lean_deg),
    ]
    if n.tooth_width_mm is not None and all(t.width_mm is not None for t in teeth):
        dev = max(abs(t.width_mm - n.tooth_width_mm) for t in teeth)
        out.append(Margin("width", "mm", float(dev), n.tooth_width_tol_mm))
    if n.tooth_length_mm is not None and all(t.length_mm is not None for t in teeth):
        dev = max(abs(t.length_mm - n.tooth_length_mm) for t in teeth)
        out.append(Margin("length", "mm", float(dev), n.tooth_length_tol_mm))
    return tuple(out)


def qualify(
    recipe: Recipe,
    *,
    feeder_dir: Path,
    feeder_labels: Path | None = None,
    closeup_dir: Path | None = None,
    closeup_labels: Path | None = None,
    model=None,
    model_name: str | None = None,
    px_per_mm: float | None = None,
    inspection_px_per_mm: float | None = None,
) -> Qualification:
    """Judge every image of the folders (all input is checked before any image is run)."""
    feeder = _pair_labels(
        images_in(feeder_dir, "--feeder"),
        read_labels(feeder_labels, FEEDER_COLUMNS, "washers") if feeder_labels else None,
        str(feeder_labels),
    )
    closeup: list[tuple[Path, dict | None]] = []
    if closeup_dir is not None:
        closeup = _pair_labels(
            images_in(closeup_dir, "--closeup"),
            read_labels(closeup_labels, CLOSEUP_COLUMNS, "teeth") if closeup_labels else None,
            str(closeup_labels),
        )
    elif closeup_labels is not None:
        raise InputError("--closeup-labels", "needs --closeup DIR")
    results = [qualify_feeder(p, lab, recipe, px_per_mm, model) for p, lab in feeder]
    results += [qualify_closeup(p, lab, recipe, inspection_px_per_mm) for p, lab in closeup]
    return Qualification(recipe.name, recipe.vision_digest, model_name, tuple(results))
