"""`cell vision inspect` and `cell vision calibrate ...`: close-up teeth inspection and feeder camera calibration.

``cell vision inspect IMAGE [--recipe R] [--overlay OUT.png] [--polar-overlay OUT.png] [--json]`` measures the
teeth of the washer in a close-up; with a recipe it also gives the verdict against the nominal geometry.

``cell vision calibrate intrinsics|plane|show|map`` computes the camera intrinsics from chessboard views,
the feeder-plane homography and frame from one board view on the feeder, shows a calibration file and maps
a pixel to feeder mm and robot mm. Files are written atomically and only when their RMS passes the gate.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from cell.cli import argtypes as num
from cell.errors import InputError
from vision.calibration import (
    DEFAULT_MAX_PLANE_RMS_MM,
    DEFAULT_MAX_RMS_PX,
    BoardSpec,
    Calibration,
    Intrinsics,
    VPlusPose,
    calibrate_intrinsics,
    find_corners,
)
from vision.imageio import read_gray, write_image_atomic
from vision.teeth import InspectParams, inspect_closeup

# ------------------------------------------------------------------------------------------ recipe


# ------------------------------------------------------------------------------------------ inspect


def _cmd_inspect(args: argparse.Namespace) -> int:
    image = read_gray(args.image)
    nominal = None
    unchecked: list[str] = []
    if args.recipe:
        from cell.plan import compile_plan
        from cell.recipe import load_recipe

        plan = compile_plan(
            load_recipe(args.recipe),
            feeder_px_per_mm=None,
            principal_point_xy_px=None,
            inspection_px_per_mm=args.px_per_mm,
        )
        params, nominal, unchecked = plan.inspect, plan.nominal, list(plan.unchecked)
    else:
        params = InspectParams(px_per_mm=args.px_per_mm)
    result = inspect_closeup(image, params, nominal)
    if args.overlay:
        from vision.overlay_inspection import draw_inspection

        write_image_atomic(args.overlay, draw_inspection(image, result))
    if args.polar_overlay:
        from vision.overlay_inspection import draw_polar

        write_image_atomic(args.polar_overlay, draw_polar(result))
    out = result.to_dict()
    if nominal is None:
        out["verdict"] = None
        out.pop("defects", None)
    else:
        out["unchecked"] = unchecked
    if args.json:
        print(json.dumps(out))
        return 0
    print(
        f"{args.image}: {result.tooth_count} teeth, notches at {', '.join(f'{n:.1f}' for n in result.notches_deg) or '-'} deg"
    )
    print(
        f"  centre ({result.center_xy_px[0]:.1f}, {result.center_xy_px[1]:.1f}) px, hole r {result.hole_radius_px:.1f}, "
        f"root r {result.root_radius_px:.1f}, tip r {result.tip_radius_px:.1f} px; j_last {result.j_last}, "
        f"j_right {result.j_right} (paper's Algorithm 1: {result.j_right_paper})"
    )
    for i, t in enumerate(result.teeth, start=1):
        mm = f", width {t.width_mm:.3f} mm, length {t.length_mm:.3f} mm" if t.width_mm is not None else ""
        print(
            f"  {i:2d}: {t.start_deg:6.1f}..{t.stop_deg:6.1f} deg (centre {t.center_deg:6.1f}), width {t.width_deg:5.2f} deg, "
            f"length {t.length_px:5.1f} px{mm}"
        )
    if nominal is not None:
        print(
            f"  verdict: {result.verdict}" + (f" (not checked: {', '.join(unchecked)})" if unchecked else "")
        )
        for d in result.defects:
            print(f"    {d.kind} at {d.position_deg:.1f} deg: {d.detail}")
    return 0


# ------------------------------------------------------------------------------------------ calibrate


def _board(args: argparse.Namespace) -> BoardSpec:
    return BoardSpec.parse(args.board, args.square_mm)


def _cmd_intrinsics(args: argparse.Namespace) -> int:
    board = _board(args)
    images = [(str(p), read_gray(p)) for p in args.images]
    intr = calibrate_intrinsics(images, board)
    path = intr.save(args.output, max_rms_px=args.max_rms_px)
    k = intr.camera_matrix
    if args.json:
        print(
            json.dumps(
                {"output": str(path), "rms_px": intr.rms_px, "n_views": intr.n_views, **intr.to_dict()}
            )
        )
    else:
        print(
            f"{path}: {intr.n_views} views, RMS {intr.rms_px:.3f} px, fx {k[0, 0]:.1f} fy {k[1, 1]:.1f} "
            f"cx {k[0, 2]:.1f} cy {k[1, 2]:.1f}, dist {', '.join(f'{v:.4f}' for v in intr.dist_coeffs)}"
        )
    return 0


def _cmd_plane(args: argparse.Namespace) -> int:
    board = _board(args)
    intr = Intrinsics.load(args.intrinsics)
    image = read_gray(args.image)
    if (image.shape[1], image.shape[0]) != tuple(intr.image_size):
        raise InputError(
            str(args.image),
            f"image is {image.shape[1]}x{image.shape[0]} but the intrinsics are for {intr.image_size[0]}x{intr.image_size[1]}",
        )
    corners = find_corners(image, board, where=str(args.image))
    calib = Calibration.from_plane_view(
        corners, board, intr, VPlusPose.parse(args.feeder_frame), source=str(args.image)
    )
    path = calib.save(args.output, max_rms_px=args.max_rms_px, max_plane_rms_mm=args.max_plane_rms_mm)
    if args.json:
        print(json.dumps({"output": str(path), **calib.to_dict()}))
    else:
        print(
            f"{path}: plane RMS {calib.plane_rms_mm:.3f} mm, intrinsics RMS {calib.rms_px:.3f} px, "
            f"{calib.px_per_mm:.3f} px/mm at the image centre"
        )
    return 0


def _cmd_show(args: argparse.Namespace) -> int:
    calib = Calibration.load(args.calibration)
    d = calib.to_dict()
    if args.json:
        print(json.dumps(d))
        return 0
    f = calib.feeder_frame
    k = calib.camera_matrix
    print(f"{args.calibration}: created {calib.created_utc or '?'} from {calib.source or '?'}")
    print(
        f"  image {calib.image_size[0]}x{calib.image_size[1]} px, fx {k[0, 0]:.1f} fy {k[1, 1]:.1f}, RMS {calib.rms_px:.3f} px"
    )
    print(f"  plane RMS {calib.plane_rms_mm:.3f} mm, {calib.px_per_mm:.3f} px/mm at the image centre")
    print(
        f"  feeder frame: {f.x:.3f}, {f.y:.3f}, {f.z:.3f} mm, yaw {f.yaw:.3f} pitch {f.pitch:.3f} roll {f.roll:.3f} deg"
    )
    return 0


def _cmd_map(args: argparse.Namespace) -> int:
    calib = Calibration.load(args.calibration)
    mm = calib.pixel_to_feeder_mm([[args.x, args.y]])[0]
    robot = calib.feeder_mm_to_robot(float(mm[0]), float(mm[1]), args.z_mm)
    out = {
        "pixel": [args.x, args.y],
        "feeder_mm": [round(float(mm[0]), 4), round(float(mm[1]), 4)],
        "robot_mm": [round(v, 4) for v in robot],
    }
    if args.json:
        print(json.dumps(out))
    else:
        print(
            f"pixel ({args.x:.2f}, {args.y:.2f}) -> feeder ({mm[0]:.3f}, {mm[1]:.3f}) mm -> robot "
            f"({robot[0]:.3f}, {robot[1]:.3f}, {robot[2]:.3f}) mm"
        )
    return 0


def _positive(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not v > 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be > 0")
    return v


def _board_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--board", required=True, metavar="COLSxROWS", help="inner corners of the chessboard, e.g. 9x6"
    )
    p.add_argument("--square-mm", required=True, type=_positive, help="side of a board square in mm")


def register(vsub: argparse._SubParsersAction) -> None:
    """Add ``inspect`` and ``calibrate`` to the ``cell vision`` sub-commands."""
    pi = vsub.add_parser(
        "inspect",
        help="measure the teeth of a washer in a close-up (and judge it against a recipe)",
        description="Close-up teeth inspection (polar unwrap, Algorithm 1, teeth as components).",
    )
    pi.add_argument("image", type=Path, help="close-up image (grey or grey-as-RGB)")
    pi.add_argument(
        "--recipe", help="recipe file or shipped recipe name: gives the nominal part and the verdict"
    )
    pi.add_argument(
        "--px-per-mm",
        type=_positive,
        default=None,
        help="close-up scale (the cell's calibration.inspection_px_per_mm); without it widths and lengths are not checked",
    )
    pi.add_argument("--overlay", type=num.output_image, help="write the annotated close-up (PNG) here")
    pi.add_argument(
        "--polar-overlay", type=num.output_image, help="write the annotated polar image P_B (PNG) here"
    )
    pi.add_argument("--json", action="store_true", help="print one JSON object")
    pi.set_defaults(func=_cmd_inspect)

    pc = vsub.add_parser(
        "calibrate",
        help="camera intrinsics, feeder plane and frame; show or use a calibration",
        description="Feeder camera calibration. Files are YAML, written atomically and only when the RMS passes.",
    )
    csub = pc.add_subparsers(dest="calibrate_cmd", metavar="STEP")
    csub.required = True

    p1 = csub.add_parser(
        "intrinsics",
        help="intrinsics from chessboard views",
        description="cv2.calibrateCamera on board views.",
    )
    p1.add_argument(
        "--images", nargs="+", required=True, type=Path, help="board images in different poses (10+ advised)"
    )
    _board_args(p1)
    p1.add_argument("-o", "--output", required=True, type=Path, help="intrinsics YAML to write")
    p1.add_argument(
        "--max-rms-px", type=_positive, default=DEFAULT_MAX_RMS_PX, help="gate on the reprojection RMS (px)"
    )
    p1.add_argument("--json", action="store_true", help="print one JSON object")
    p1.set_defaults(func=_cmd_intrinsics)

    p2 = csub.add_parser(
        "plane",
        help="feeder-plane homography and feeder frame from one board view",
        description="Undistorts the board corners, fits feeder mm <- pixel, stores the V+ feeder frame.",
    )
    p2.add_argument("--image", required=True, type=Path, help="board lying on the feeder")
    p2.add_argument(
        "--intrinsics", required=True, type=Path, help="intrinsics YAML (from 'calibrate intrinsics')"
    )
    _board_args(p2)
    p2.add_argument(
        "--feeder-frame",
        required=True,
        metavar="X,Y,Z,YAW,PITCH,ROLL",
        help="feeder frame in robot coordinates (mm, deg, ZYZ'); write --feeder-frame=-1,... for a leading minus",
    )
    p2.add_argument("-o", "--output", required=True, type=Path, help="calibration YAML to write")
    p2.add_argument(
        "--max-rms-px", type=_positive, default=DEFAULT_MAX_RMS_PX, help="gate on the intrinsics RMS (px)"
    )
    p2.add_argument(
        "--max-plane-rms-mm",
        type=_positive,
        default=DEFAULT_MAX_PLANE_RMS_MM,
        help="gate on the plane RMS (mm)",
    )
    p2.add_argument("--json", action="store_true", help="print one JSON object")
    p2.set_defaults(func=_cmd_plane)

    p3 = csub.add_parser("show", help="print a calibration file", description="Print a calibration file.")
    p3.add_argument("calibration", type=Path)
    p3.add_argument("--json", action="store_true", help="print one JSON object")
    p3.set_defaults(func=_cmd_show)

    p4 = csub.add_parser(
        "map",
        help="pixel -> feeder mm -> robot mm",
        description="Map an image point to the feeder plane and the robot.",
    )
    p4.add_argument("calibration", type=Path)
    p4.add_argument("x", type=num.number(float), help="pixel column")
    p4.add_argument("y", type=num.number(float), help="pixel row")
    p4.add_argument(
        "--z-mm",
        type=num.number(float),
        default=0.0,
        help="height above the feeder plane along the frame's z (mm)",
    )
    p4.add_argument("--json", action="store_true", help="print one JSON object")
    p4.set_defaults(func=_cmd_map)


if __name__ == "__main__":  # pragma: no cover
    from cell.cli import main

    sys.exit(main(["vision", *sys.argv[1:]]))
