"""Feeder image labels of a recipe's sample images: the orientation of each washer, as points (the
``image,x,y,label`` CSV that ``cell vision train --labels`` reads, with this one reader), and the counts per
image that ``cell recipe qualify`` checks (its ``feeder_labels.csv``), derived from the points and the
identification the cell uses.

A point labels the washer it lies on (``vision.orientation.labels_for`` matches them): ``correct``,
``incorrect`` (upside down) or ``not-a-washer`` (what the identification found there is debris, a glint:
never trained on, and not counted as a washer, so a qualification says when the identification finds it).
"""

from __future__ import annotations

import csv
import io
from dataclasses import dataclass
from pathlib import Path

from cell.errors import InputError
from cell.qualify import FEEDER_COLUMNS, read_labels, write_labels
from inputs.csv_table import number, read_csv
from vision.identify import Identification
from vision.imageio import write_bytes_atomic
from vision.orientation import LABEL_WORDS, NOT_A_WASHER, labels_for, parse_label

#: In a recipe's sample folder: the points (image paths relative to the folder) and the counts per image.
POINTS_CSV = "feeder_washers.csv"
COUNTS_CSV = "feeder_labels.csv"
UNLABELLED = -1

Point = tuple[float, float, int]


def read_points(path: Path) -> dict[Path, list[Point]]:
    """``image,x,y,label`` rows by image (a path relative to the CSV's folder, or absolute). Bad input ->
    InputError naming the file and line."""
    rows = read_csv(path, required=("image", "x", "y", "label"), allowed=(), error=InputError, what="a label")
    out: dict[Path, list[Point]] = {}
    for row in rows:
        c = row.cells
        x, y = (float(number(c[k], k, row.where, InputError, lo=0, hi=100_000)) for k in ("x", "y"))
        img = Path(c["image"])
        try:
            label = parse_label(c["label"], row.where)
        except ValueError as exc:  # VisionInputError: the file's fault, said as an input error
            raise InputError(row.where, str(exc).split(": ", 1)[-1]) from None
        out.setdefault(img if img.is_absolute() else path.parent / img, []).append((x, y, label))
    if not out:
        raise InputError(str(path), "no labelled washers")
    return out


def write_points(path: Path, points: dict[Path, list[Point]]) -> None:
    """The points as ``read_points`` reads them (images relative to the CSV's folder), replaced atomically;
    no points: no file."""
    if not any(points.values()):
        path.unlink(missing_ok=True)
        return
    buf = io.StringIO()
    out = csv.writer(buf, lineterminator="\n")
    out.writerow(("image", "x", "y", "label"))
    for img in sorted(points):
        rel = img.relative_to(path.parent) if img.is_relative_to(path.parent) else img
        for x, y, label in points[img]:
            out.writerow((rel.as_posix(), f"{x:.1f}", f"{y:.1f}", LABEL_WORDS[label]))
    write_bytes_atomic(path, buf.getvalue().encode())


@dataclass(frozen=True)
class Labelled:
    """An identified washer and its label (1 correct, 0 incorrect, -1 none, NOT_A_WASHER)."""

    x_px: float
    y_px: float
    radius_px: float
    pickable: bool
    label: int

    @property
    def word(self) -> str:
        return LABEL_WORDS.get(self.label, "unlabelled")


def labelled(ident: Identification, points: list[Point], where: str) -> list[Labelled]:
    """Each washer of ``ident`` with the label of the point on it (the training's own matching)."""
    labels = labels_for(ident, points, where)
    return [
        Labelled(w.x_px, w.y_px, w.radius_px, w.pickable, int(lab))
        for w, lab in zip(ident.washers, labels, strict=True)
    ]


def relabel(washers: list[Labelled], points: list[Point], x: float, y: float, label: int) -> list[Point]:
    """``points`` with the washer at (x, y) labelled ``label`` (-1: its label removed): every earlier point
    on that washer is replaced. InputError when no washer lies there."""
    hit = [w for w in washers if (w.x_px - x) ** 2 + (w.y_px - y) ** 2 <= w.radius_px**2]
    if not hit:
        raise InputError("label", f"no washer at x={x:.0f}, y={y:.0f} px")
    w = min(hit, key=lambda w: (w.x_px - x) ** 2 + (w.y_px - y) ** 2)
    kept = [p for p in points if (p[0] - w.x_px) ** 2 + (p[1] - w.y_px) ** 2 > w.radius_px**2]
    return kept + ([(round(w.x_px, 1), round(w.y_px, 1), label)] if label != UNLABELLED else [])


def counts(washers: list[Labelled], px_per_mm: float) -> dict:
    """The row ``cell recipe qualify`` checks for one image: washers and pickable washers as labelled (what is
    not a washer does not count), and the orientations of the pickable ones once each has its label (blank,
    i.e. not checked, before)."""
    real = [w for w in washers if w.label != NOT_A_WASHER]
    pickable = [w for w in real if w.pickable]
    done = bool(pickable) and all(w.label in (0, 1) for w in pickable)
    return {
        "washers": len(real),
        "pickable": len(pickable),
        "correct": sum(w.label == 1 for w in pickable) if done else None,
        "incorrect": sum(w.label == 0 for w in pickable) if done else None,
        "px_per_mm": px_per_mm,
    }


def update_counts(path: Path, rows: dict[str, dict | None]) -> None:
    """The counts file with ``rows`` (image name -> row; None: the row removed), the other rows kept."""
    have = read_labels(path, FEEDER_COLUMNS, "washers") if path.is_file() else {}
    for image, row in rows.items():
        if row is None:
            have.pop(image, None)
        else:
            have[image] = row
    write_labels(path, have, (*FEEDER_COLUMNS, "px_per_mm"))
