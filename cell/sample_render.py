"""A recipe's sample images rendered with the simulator, written as ``cell recipe qualify`` and ``cell vision
train --labels`` read them: feeder scenes (``feeder/rendered-K.png``) with the points of their washers' truth
(``feeder_washers.csv``) and the counts the cell's identification gives with those labels (``feeder_labels.csv``),
and close-ups of good and defective parts (``closeup/closeup-K.png``, ``closeup_labels.csv``).

One path for the HMI's Recipes area (**Render from the geometry**, :mod:`cell.hmi.studio_images`) and ``cell
vision render``: the same renderer the simulated cell's cameras use, the same label writers
(:mod:`cell.feeder_labels`, :func:`cell.qualify.write_labels`).
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from cell import feeder_labels as fl
from cell.plan import RecipePlan
from cell.qualify import CLOSEUP_COLUMNS, read_labels, write_labels

RENDERED = re.compile(r"^rendered-(\d+)\.png$")
CLOSEUP = re.compile(r"^closeup-(\d+)\.png$")
CLOSEUP_LABELS = "closeup_labels.csv"
#: The defects of the rendered defective parts, in turn (kind, amount): the amounts the simulated cell's
#: hopper gives its defective parts (sim_adapters.twin), each clearly outside a recipe's tolerances.
CLOSEUP_DEFECTS = (("missing", 1.0), ("bent", 25.0), ("short", 0.45))


def _next(folder: Path, pattern: re.Pattern) -> int:
    """The number after the highest ``pattern`` file in ``folder`` (1 when there is none)."""
    taken = (
        [int(m.group(1)) for p in folder.glob("*") if (m := pattern.match(p.name))] if folder.is_dir() else []
    )
    return max(taken, default=0) + 1


def identified(plan: RecipePlan, path: Path, points: list[fl.Point]) -> list[fl.Labelled]:
    """The washers the cell's identification (the plan's) finds on feeder image ``path``, with the labels of
    ``points``."""
    from vision.identify import identify
    from vision.imageio import read_gray

    return fl.labelled(identify(read_gray(path), plan.feeder_identify()), points, path.name)


def render_feeder(plan: RecipePlan, calibration, base: Path, n: int, first: int | None = None) -> list[str]:
    """``n`` feeder scenes of the plan's part rendered with the calibration's camera into ``base/feeder/``
    (``rendered-K.png``, K the scene's seed: from ``first``, else after the highest there), the truth of their
    washers added to the points and their counts to the counts file of ``base``; the names of the images."""
    from cell.model_store import rendered_scenes
    from vision.imageio import write_image_atomic

    folder = base / "feeder"
    folder.mkdir(parents=True, exist_ok=True)
    points_path = base / fl.POINTS_CSV
    table = fl.read_points(points_path) if points_path.is_file() else {}
    first, made = first or _next(folder, RENDERED), []
    for seed in range(first, first + n):
        (image,), (truth,) = rendered_scenes(plan, calibration, 1, seed)
        path = write_image_atomic(folder / f"rendered-{seed}.png", image)
        h, w = image.shape
        table[path] = [  # the truth of the washers in the frame (a border-cut one may lie outside)
            (round(t.pose.x_px, 1), round(t.pose.y_px, 1), int(bool(t.pose.correct)))
            for t in truth.washers
            if 0 <= t.pose.x_px < w and 0 <= t.pose.y_px < h
        ]
        made.append(path)
    fl.write_points(points_path, table)
    fl.update_counts(
        base / fl.COUNTS_CSV,
        {p.name: fl.counts(identified(plan, p, table[p]), calibration.px_per_mm) for p in made},
    )
    return [p.name for p in made]


def render_closeups(plan: RecipePlan, base: Path, n: int, seed: int) -> list[str]:
    """``n`` close-ups of the plan's part in the inspection fixture at the plan's inspection scale into
    ``base/closeup/`` (``closeup-K.png``), every second one a defective part (:data:`CLOSEUP_DEFECTS` in turn),
    each labelled in ``base/closeup_labels.csv`` with its true tooth count, notches and verdict; the names."""
    from cell.assemble import washer_geometry
    from sim_adapters.render import ToothDefect, render_closeup
    from vision.imageio import write_image_atomic

    if plan.inspection_px_per_mm is None:
        raise ValueError("render_closeups: the plan has no inspection scale")
    geometry = washer_geometry(plan.geometry)
    notches = geometry.notch_positions_deg
    toothed = [a for a in geometry.positions_deg() if not any(abs(a - q) < 1e-6 for q in notches)]
    folder = base / "closeup"
    folder.mkdir(parents=True, exist_ok=True)
    labels_path = base / CLOSEUP_LABELS
    rows = read_labels(labels_path, CLOSEUP_COLUMNS, "teeth") if labels_path.is_file() else {}
    first, made = _next(folder, CLOSEUP), []
    for k in range(first, first + n):
        rng = np.random.default_rng((seed, k))
        defects: tuple = ()
        if k % 2 == 0:  # a good part first, then a defective one, in turn
            kind, amount = CLOSEUP_DEFECTS[(k // 2 - 1) % len(CLOSEUP_DEFECTS)]
            defects = (ToothDefect(float(rng.choice(toothed)), kind, amount),)
        image, truth = render_closeup(
            geometry,
            defects=defects,
            px_per_mm=plan.inspection_px_per_mm,
            rotation_deg=float(rng.uniform(0, 360)),
            rng=rng,
        )  # in the inspection rig's frame, as the simulated inspection camera renders it
        path = write_image_atomic(folder / f"closeup-{k}.png", image)
        rows[path.name] = {
            "teeth": truth.tooth_count,
            "notches": len(truth.notches_deg),
            "verdict": "defect" if defects else "ok",
            "px_per_mm": plan.inspection_px_per_mm,
        }
        made.append(path.name)
    write_labels(labels_path, rows, (*CLOSEUP_COLUMNS, "px_per_mm"))
    return made
