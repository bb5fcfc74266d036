"""`cell vision` commands: ``identify`` and ``train`` (here), ``inspect`` and ``calibrate`` (from
``cell.cli.vision_inspect`` when it is installed).

``cell vision identify IMAGE`` finds the washers on a feeder image and, with ``--model``, classifies their
orientation. ``cell vision train`` compares the seven classifiers on held-out images (Table I) and saves the
chosen one, from labelled images or, with ``--synthetic N``, from rendered scenes with both orientations in
every image; it trains through ``cell.training``, the path a cell's own model takes.
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys
from pathlib import Path
from typing import Any

from cell.cli import GROUPS, vision_render
from cell.cli import argtypes as num
from cell.errors import InputError
from cell.plan import compile_plan
from vision.identify import IdentifyParams
from vision.imageio import read_gray, write_image_atomic

# Default feeder camera: the lab's 1024x768 camera at about 2.9 px/mm sees the 16.4 mm washer at ~47 px.
DEFAULT_PX_PER_MM = 2.9
DEFAULT_OD_MM = 16.4


# ------------------------------------------------------------------------------------------ recipe


def _load_recipe(name: str | None):
    if name is None:
        return None
    from cell.recipe import load_recipe

    return load_recipe(name)


def _size_arg(values: list[float] | None) -> tuple[float, float] | None:
    if values is None:
        return None
    lo, hi = values
    if not (0 < lo <= hi):
        raise InputError("--size-px", f"{lo:g} {hi:g}: need 0 < MIN <= MAX")
    return (lo, hi)


def _offline_plan(recipe, px_per_mm: float | None, size_px: tuple[float, float] | None):
    """The plan of ``recipe`` for a command run without a cell: the feeder scale from the command line, no
    calibration (phase features off), no inspection scale."""
    return compile_plan(
        recipe,
        feeder_px_per_mm=px_per_mm,
        principal_point_xy_px=None,
        inspection_px_per_mm=None,
        feeder_size_px=size_px,
    )


def _resolve_params(args) -> tuple[Any, IdentifyParams]:
    recipe = _load_recipe(args.recipe)
    size = _size_arg(args.size_px)
    if args.px_per_mm is not None and not args.px_per_mm > 0:
        raise InputError("--px-per-mm", f"{args.px_per_mm}: must be > 0")
    if recipe is not None:
        plan = _offline_plan(recipe, args.px_per_mm, size)
        return recipe, plan.feeder_identify()
    if size is not None:
        return None, IdentifyParams(size_px=size)
    ppm = args.px_per_mm or DEFAULT_PX_PER_MM
    return None, IdentifyParams.from_mm(DEFAULT_OD_MM, ppm, 0.2)


# ---------------------------------------------------------------------------------------- identify


def _cmd_identify(args) -> int:
    from vision.orientation import UNKNOWN, OrientationModel, OrientationResult
    from vision.overlay import draw_identification

    image = read_gray(args.image)
    recipe, ip = _resolve_params(args)
    # The model's own threshold (tuned on held-out images when it was trained) unless the flag sets one.
    conf = None
    if args.min_confidence is not None:
        if not (0.5 <= args.min_confidence <= 1.0):
            raise InputError("--min-confidence", f"{args.min_confidence}: must be in [0.5, 1]")
        conf = args.min_confidence
    model = None
    if args.model is not None:
        # The model carries its own feature parameters (the tip/hole ratio is learned in training); the
        # recipe digest ties it to the recipe's vision sections.
        model = OrientationModel.load(
            args.model,
            expect_recipe_digest=recipe.vision_digest if recipe is not None else None,
            expect_sha256=args.model_sha256,
        )
    from vision.identify import identify

    ident = identify(image, ip)
    if model is not None:
        orient = model.predict(image, ident, min_confidence=conf)
    else:
        orient = tuple(OrientationResult(UNKNOWN, 0.0) for _ in ident.washers)
    if args.overlay:
        write_image_atomic(args.overlay, draw_identification(image, ident, orient if model else None))
    washers = [
        {
            "index": w.index,
            "x": round(w.x_px, 3),
            "y": round(w.y_px, 3),
            "radius_px": round(w.radius_px, 3),
            "bbox": [w.left, w.top, w.width, w.height],
            "area": w.area,
            "pickable": w.pickable,
            "reasons": list(w.reasons),
            "orientation": o.label,
            "score": round(o.score, 4) if model is not None else None,
        }
        for w, o in zip(ident.washers, orient, strict=True)
    ]
    result = {
        "image": str(args.image),
        "washers": washers,
        "threshold": ident.threshold,
        "n_components": ident.n_components,
        "n_washers": len(washers),
        "n_pickable": sum(w["pickable"] for w in washers),
        "n_pickable_correct": sum(w["pickable"] and w["orientation"] == "correct" for w in washers),
        "size_px": list(ip.size_px),
        "model": str(args.model) if args.model else None,
        "classifier": model.classifier if model else None,
        "overlay": str(args.overlay) if args.overlay else None,
    }
    if args.json:
        print(json.dumps(result))
        return 0
    print(
        f"{args.image}: {len(washers)} washers ({result['n_pickable']} pickable), threshold {ident.threshold:g}, "
        f"{ident.n_components} components, size window {ip.size_px[0]:.1f}..{ip.size_px[1]:.1f} px"
    )
    print(
        f"{'#':>3} {'x':>8} {'y':>8} {'r':>6} {'bbox':>20} {'area':>6}  {'pickable':<9}{'orientation':<12}{'score':>6}  reasons"
    )
    for w in washers:
        bbox = "{},{},{},{}".format(*w["bbox"])
        score = f"{w['score']:.2f}" if w["score"] is not None else "-"
        print(
            f"{w['index']:>3} {w['x']:>8.2f} {w['y']:>8.2f} {w['radius_px']:>6.2f} {bbox:>20} {w['area']:>6}  "
            f"{'yes' if w['pickable'] else 'no':<9}{w['orientation']:<12}{score:>6}  {','.join(w['reasons'])}"
        )
    return 0


# ------------------------------------------------------------------------------------------- train


def _camera(args, synthetic: bool) -> tuple[float | None, tuple[float, float] | None, tuple[int, int]]:
    """(px/mm, principal point, rendered frame rows x cols) of the training camera: the flags, else the
    feeder calibration of ``--config``; rendered scenes have the renderer's principal point."""
    from cell.training import RENDER_SIZE_RC, rendered_principal_point

    ppm, pp, size_rc = args.px_per_mm, None, RENDER_SIZE_RC
    if args.config is not None:
        from cell.assemble import load_calibration
        from cell.config import load_config

        cfg, cfg_path = load_config(args.config)
        calibration = load_calibration(cfg, cfg_path)
        ppm = ppm or calibration.px_per_mm
        pp = calibration.principal_point_xy_px
        w, h = calibration.image_size
        size_rc = (int(h), int(w))
    if args.principal_point is not None:
        if synthetic:
            raise InputError(
                "--principal-point",
                "rendered scenes have their camera's principal point at the image centre: give it for "
                "labelled images only",
            )
        pp = (float(args.principal_point[0]), float(args.principal_point[1]))
    if synthetic:
        pp = rendered_principal_point(size_rc)
    return ppm, pp, size_rc


def _cmd_train(args) -> int:
    from cell.feeder_labels import read_points
    from cell.training import (
        next_steps,
        setup_for_plan,
        setup_without_recipe,
        synthetic_scenes,
        train,
        training_set,
    )
    from vision.orientation import file_sha256, training_warnings

    out = Path(args.out)
    if out.exists() and out.is_dir():
        raise InputError("--out", f"{out}: is a directory")
    recipe = _load_recipe(args.recipe)
    size = _size_arg(args.size_px)
    synthetic = args.synthetic is not None
    if synthetic:
        if args.correct or args.incorrect or args.labels:
            raise InputError("--synthetic", "give either --synthetic N or labelled images, not both")
        if not (2 <= args.synthetic <= 500):
            raise InputError("--synthetic", f"{args.synthetic}: number of images must be 2..500")
    elif not (args.correct or args.incorrect or args.labels):
        raise InputError("train", "give --correct/--incorrect images, --labels CSV, or --synthetic N")
    if args.min_confidence is not None and not (0.5 <= args.min_confidence <= 1.0):
        raise InputError("--min-confidence", f"{args.min_confidence}: must be in [0.5, 1]")
    ppm, pp, size_rc = _camera(args, synthetic)
    if synthetic:
        ppm = ppm or DEFAULT_PX_PER_MM
    # One setup for both sources, the same a cell derives from its plan (cell.training).
    if recipe is not None:
        plan = compile_plan(
            recipe,
            feeder_px_per_mm=ppm,
            principal_point_xy_px=pp,
            inspection_px_per_mm=None,
            feeder_size_px=size,
        )
        setup = setup_for_plan(plan, fixed_confidence=args.min_confidence)
    else:
        if size is not None:
            ip = IdentifyParams(size_px=size)
        elif synthetic or ppm is not None:
            ip = IdentifyParams.from_mm(DEFAULT_OD_MM, ppm or DEFAULT_PX_PER_MM, 0.2)
        else:
            raise InputError("train", "labelled images need --size-px MIN MAX, --px-per-mm (or a recipe)")
        setup = setup_without_recipe(ip, pp, fixed_confidence=args.min_confidence)
    if synthetic:
        geometry = None
        if recipe is not None:
            from cell.assemble import washer_geometry

            geometry = washer_geometry(recipe.geometry)
        images, labels, _ = synthetic_scenes(
            args.synthetic, args.seed, geometry=geometry, px_per_mm=ppm, size_rc=size_rc
        )
        names = [f"synthetic seed {args.seed} #{k}" for k in range(len(images))]
        description = f"{args.synthetic} rendered feeder scenes (mixed lighting), seed {args.seed}"
    else:
        images, labels, names = [], [], []
        for path in args.correct or ():
            images.append(read_gray(path))
            labels.append("correct")
            names.append(str(path))
        for path in args.incorrect or ():
            images.append(read_gray(path))
            labels.append("incorrect")
            names.append(str(path))
        for csv_path in args.labels or ():
            for img_path, pts in read_points(Path(csv_path)).items():
                images.append(read_gray(img_path))
                labels.append(pts)
                names.append(str(img_path))
        description = f"{len(images)} labelled images"
    data = training_set(setup, images, labels, names)
    warned = training_warnings(data)
    for w in warned:
        print(f"cell: warning: {w}", file=sys.stderr)
    if warned and not args.force:
        raise InputError(
            "train",
            "too few images per class to qualify a model: add images (at least 3 of each side), or pass "
            "--force",
        )
    model = train(setup, data, seed=args.seed, description=description)
    table = model.comparison
    if not table.qualified:
        # Nothing is written: a model that does not qualify on images it has not seen must not deploy.
        steps = next_steps(table, data, setup, synthetic_images=args.synthetic)
        if args.json:
            print(json.dumps({"model": None, "table": table.to_dict(), "next_steps": steps}))
        else:
            print(table.format_table())
        print(
            f"cell: error: no classifier qualifies, not saved (closest: {model.classifier}: "
            f"{'; '.join(table.gate_failures())})",
            file=sys.stderr,
        )
        for step in steps:
            print(f"cell: next: {step}", file=sys.stderr)
        return 1
    model.save(out)
    sha = file_sha256(out)
    if args.json:
        print(
            json.dumps(
                {
                    "model": str(out),
                    "sha256": sha,
                    "classifier": model.classifier,
                    "min_confidence": model.min_confidence,
                    "table": table.to_dict(),
                    "training": model.training,
                }
            )
        )
    else:
        print(table.format_table())
        print(f"saved {model.classifier} (threshold p >= {model.min_confidence:g}) to {out}")
        print(f"pin it in the cell config:  model: {{file: {out.name}, sha256: {sha}}}")
    return 0


# ---------------------------------------------------------------------------------------- register


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--recipe", metavar="R", help="recipe file or name (size window, polar features, confidence)"
    )
    p.add_argument(
        "--size-px",
        nargs=2,
        type=num.number(float, min=0.0),
        metavar=("MIN", "MAX"),
        help="washer box side window in px",
    )
    p.add_argument(
        "--px-per-mm",
        type=num.number(float, min=0.0, min_exclusive=True),
        help="feeder camera scale (size window and clearance from mm)",
    )
    p.add_argument(
        "--min-confidence",
        type=num.number(float, min=0.0, max=1.0),
        help="below this probability the orientation is unknown",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("vision", help=GROUPS["vision"])
    vsub = p.add_subparsers(dest="vision_cmd", metavar="COMMAND", parser_class=type(p))
    vsub.required = True

    pi = vsub.add_parser(
        "identify", help="find washers on a feeder image (and their orientation with --model)"
    )
    pi.add_argument("image", metavar="IMAGE", help="feeder image (PNG, TIFF, ...)")
    pi.add_argument("--model", metavar="M", help="orientation model saved by 'cell vision train'")
    pi.add_argument("--model-sha256", metavar="HEX", help="refuse the model unless its file has this sha256")
    pi.add_argument(
        "--overlay",
        metavar="OUT.png",
        type=num.output_image,
        help="write the image with the detections drawn on it",
    )
    _common(pi)
    pi.set_defaults(func=_cmd_identify)

    pt = vsub.add_parser(
        "train", help="compare the seven classifiers on held-out images and save the chosen one"
    )
    pt.add_argument(
        "--correct", nargs="+", metavar="IMG", help="images where every washer is correct side up"
    )
    pt.add_argument("--incorrect", nargs="+", metavar="IMG", help="images where every washer is upside down")
    pt.add_argument(
        "--labels",
        nargs="+",
        metavar="CSV",
        help="CSV files with columns image,x,y,label (correct, incorrect or not-a-washer)",
    )
    pt.add_argument(
        "--synthetic", type=num.positive_int(), metavar="N_IMAGES", help="train on N rendered scenes instead"
    )
    pt.add_argument("--seed", type=num.seed(), default=0, help="seed of the scenes, splits and classifiers")
    pt.add_argument("--out", required=True, metavar="MODEL", help="model file to write (plus MODEL.json)")
    pt.add_argument(
        "--config",
        metavar="CELL.yaml",
        help="the feeder camera from this cell config's calibration: px/mm, principal point, frame size",
    )
    pt.add_argument(
        "--principal-point",
        nargs=2,
        type=num.number(float),
        metavar=("X", "Y"),
        help="the feeder camera's principal point in px (labelled images; else from --config)",
    )
    pt.add_argument(
        "--force",
        action="store_true",
        help="train although a class comes from fewer than 3 images (the qualification gate still applies)",
    )
    _common(pt)
    pt.set_defaults(func=_cmd_train)
    vision_render.register(vsub)

    try:
        vision_inspect = importlib.import_module("cell.cli.vision_inspect")
    except ModuleNotFoundError as exc:  # only a missing inspect module is tolerated, not errors inside it
        if exc.name != "cell.cli.vision_inspect":
            raise
        return
    vision_inspect.register(vsub)


if __name__ == "__main__":  # pragma: no cover
    from cell.cli import main

    sys.exit(main(["vision", *sys.argv[1:]]))
