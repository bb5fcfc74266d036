"""``cell vision render``: a recipe's sample images rendered with the simulator into a new folder, labelled as
``cell recipe qualify`` and ``cell vision train --labels`` read them (:mod:`cell.sample_render`, the path of the
HMI's **Render from the geometry**). The folder appears whole or not at all: everything is written into a
temporary folder beside it, renamed into place at the end."""

from __future__ import annotations

import argparse
import shutil
import tempfile
from pathlib import Path

from cell.cli import argtypes as num
from cell.errors import InputError

MAX_IMAGES = 64  # per kind: a rendered feeder scene costs about a second of CPU


def _cmd_render(args) -> int:
    from cell.assemble import load_calibration
    from cell.config import load_config
    from cell.feeder_labels import COUNTS_CSV, POINTS_CSV
    from cell.plan import plan_for_cell
    from cell.recipe import load_recipe
    from cell.sample_render import CLOSEUP_LABELS, render_closeups, render_feeder

    n_feeder, n_closeup = args.feeder, args.closeup
    if n_feeder + n_closeup == 0:
        raise InputError("render", "nothing to render: give --feeder N and/or --closeup N")
    out = Path(args.out)
    if out.is_symlink() or (out.exists() and not out.is_dir()):
        raise InputError("--out", f"{out}: not a folder")
    if out.is_dir() and any(out.iterdir()):
        raise InputError("--out", f"{out}: not empty (rendered samples go into a new folder)")
    if not out.parent.is_dir():
        raise InputError("--out", f"{out.parent}: no such folder")
    recipe = load_recipe(args.recipe)
    cfg, cfg_path = load_config(args.config)
    calibration = load_calibration(cfg, cfg_path)
    plan = plan_for_cell(recipe, cfg, calibration)
    if n_closeup and plan.inspection_px_per_mm is None:
        raise InputError(
            f"{cfg_path}: calibration.inspection_px_per_mm", "not set: close-ups need the inspection scale"
        )
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.rendering-", dir=out.parent))
    try:
        feeder = render_feeder(plan, calibration, tmp, n_feeder, args.seed + 1) if n_feeder else []
        closeup = render_closeups(plan, tmp, n_closeup, args.seed) if n_closeup else []
        if out.is_dir():
            out.rmdir()  # empty, checked above: the rename replaces it
        tmp.rename(out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    print(f"rendered {recipe.name} on {cfg.name} into {out}:")
    if feeder:
        print(
            f"  feeder/ {len(feeder)} scenes at {calibration.px_per_mm:g} px/mm, labelled with the simulator's "
            f"truth: {POINTS_CSV} (points), {COUNTS_CSV} (counts)"
        )
    if closeup:
        bad = len(closeup) // 2
        print(
            f"  closeup/ {len(closeup)} close-ups at {plan.inspection_px_per_mm:g} px/mm, {len(closeup) - bad} "
            f"good and {bad} defective: {CLOSEUP_LABELS}"
        )
    return 0


def register(vsub: argparse._SubParsersAction) -> None:
    p = vsub.add_parser(
        "render",
        help="render a recipe's sample images with the simulator into a new folder, labelled for qualify and train",
        description="Feeder scenes (feeder/, with feeder_washers.csv and feeder_labels.csv) and close-ups of "
        "good and defective parts (closeup/, with closeup_labels.csv), rendered with the cell's feeder camera "
        "and inspection scale; the files `cell recipe qualify` and `cell vision train --labels` read.",
    )
    p.add_argument("recipe", metavar="RECIPE", help="shipped recipe name or a YAML file")
    p.add_argument(
        "--feeder",
        type=num.number(int, min=0, max=MAX_IMAGES),
        default=0,
        metavar="N",
        help="feeder scenes (1 s of CPU each)",
    )
    p.add_argument(
        "--closeup",
        type=num.number(int, min=0, max=MAX_IMAGES),
        default=0,
        metavar="N",
        help="close-ups, good and defective in turn",
    )
    p.add_argument("--out", required=True, metavar="DIR", help="a new (or empty) folder to write")
    p.add_argument(
        "--seed",
        type=num.seed(),
        default=0,
        help="seed: feeder scenes rendered-(S+1).png on, and the close-ups (default 0)",
    )
    p.add_argument(
        "--config",
        default="sim",
        metavar="CELL.yaml",
        help="the cell whose feeder camera and inspection scale render the images (default: sim)",
    )
    p.set_defaults(func=_cmd_render)
