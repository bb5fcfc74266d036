"""``cell device camera``: find GigE Vision cameras and grab one frame to a file (commissioning).

``cell device camera list [--json]`` runs a discovery (~1 s) and prints each camera's id and IP;
``cell device camera grab --id ID_OR_IP -o OUT.png [--exposure-us N] [--gain G] [--pixel-format F]
[--timeout-s T] [--json]`` software-triggers one frame and writes it atomically (temp file + rename): an
existing file is replaced only by a complete new one.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import os
import sys
import tempfile
from pathlib import Path

import structlog

from adapters.errors import DeviceError, InvalidCommand
from cell.cli import argtypes as num
from cell.cli.device_config import add_config_argument, device_section, pick
from cell.errors import InputError

IMAGE_SUFFIXES = (".png", ".tif", ".tiff", ".pgm")  # lossless and able to hold 16-bit frames


def register(device_sub: argparse._SubParsersAction) -> None:
    p = device_sub.add_parser(
        "camera",
        help="GigE Vision cameras (Aravis): list, grab one frame",
        description="Discover GigE Vision cameras and grab single software-triggered frames.",
        epilog="exit status: 0 done, 1 camera fault or Aravis missing, 2 bad argument.",
    )
    cam_sub = p.add_subparsers(dest="camera_command", metavar="COMMAND")
    cam_sub.required = True

    ls = cam_sub.add_parser(
        "list",
        help="discover cameras and print their ids and IPs",
        description="GigE Vision discovery on every interface (~1 s).",
    )
    ls.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    ls.set_defaults(func=_list_handler)

    g = cam_sub.add_parser(
        "grab",
        help="grab one frame to an image file",
        description="Open the camera (an IP opens directly; an id goes through discovery), apply the "
        "settings, software-trigger one frame and write it losslessly.",
    )
    g.add_argument(
        "--id",
        dest="camera_id",
        help="camera IP address, device id (Aravis-Fake-SIM01) or serial (default: --camera's id in --config)",
    )
    g.add_argument(
        "--camera",
        choices=("feeder", "inspection"),
        help="with --config: which camera of the cell (its id, exposure, gain and timeout)",
    )
    add_config_argument(g)
    g.add_argument("-o", "--output", required=True, help=f"image file to write ({', '.join(IMAGE_SUFFIXES)})")
    g.add_argument(
        "--exposure-us",
        type=num.number(float, min=0.0, min_exclusive=True),
        default=None,
        help="exposure time in µs (default: --config's, else 5000)",
    )
    g.add_argument(
        "--gain",
        type=num.number(float, min=0.0),
        default=None,
        help="gain in the camera's unit (default: --config's, else 0)",
    )
    g.add_argument(
        "--pixel-format",
        default="Mono8",
        choices=("Mono8", "Mono10", "Mono12", "Mono14", "Mono16"),
        help="default Mono8",
    )
    g.add_argument(
        "--timeout-s",
        type=num.timeout_s(),
        default=None,
        help="wait for the frame after the trigger, s (default: --config's, else 2)",
    )
    g.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    g.set_defaults(func=_grab_handler)


def _quiet_logs() -> None:
    # structlog's default prints to stdout, which is reserved for results here.
    if not structlog.is_configured():
        structlog.configure(
            wrapper_class=structlog.make_filtering_bound_logger(logging.ERROR),
            # resolved per logger, so a replaced sys.stderr (tests, redirection) is honoured
            logger_factory=lambda *_args: structlog.PrintLogger(sys.stderr),
        )


def _list_handler(args: argparse.Namespace) -> int:
    from adapters.gige import list_cameras

    _quiet_logs()
    cameras = list_cameras()
    if args.json:
        print(json.dumps({"ok": True, "cameras": [c.__dict__ for c in cameras]}))
        return 0
    if not cameras:
        print("no camera found")
        return 0
    print(f"{'device id':<32} {'address':<16} {'vendor':<16} {'model':<16} serial")
    for c in cameras:
        print(f"{c.device_id:<32} {c.address:<16} {c.vendor:<16} {c.model:<16} {c.serial}")
    return 0


def resolve_camera_args(args: argparse.Namespace) -> None:
    """Fill the camera's id, exposure, gain and timeout from ``--config`` (``--camera`` picks which)."""
    dev = None
    if args.config:
        if args.camera is None:
            raise InputError("--camera", "required with --config: feeder or inspection")
        dev = device_section(args, f"{args.camera}_camera", "gige")[0]
    elif args.camera is not None:
        raise InputError("--camera", "needs --config FILE (the cell whose camera it names)")
    args.camera_id = pick("--id", args.camera_id, dev and dev.id)
    args.exposure_us = pick("--exposure-us", args.exposure_us, dev and dev.exposure_us, 5000.0)
    args.gain = pick("--gain", args.gain, dev and dev.gain, 0.0)
    args.timeout_s = pick("--timeout-s", args.timeout_s, dev and dev.timeout_s, 2.0)


def _check_grab_args(args: argparse.Namespace) -> Path:
    resolve_camera_args(args)
    if not args.exposure_us > 0:
        raise InputError("--exposure-us", f"must be > 0, got {args.exposure_us:g}")
    if args.gain < 0:
        raise InputError("--gain", f"must be >= 0, got {args.gain:g}")
    if not args.timeout_s > 0:
        raise InputError("--timeout-s", f"must be > 0, got {args.timeout_s:g}")
    out = Path(args.output)
    if out.suffix.lower() not in IMAGE_SUFFIXES:
        raise InputError(
            str(out),
            f"unsupported image type {out.suffix or '(none)'!r}; use one of {', '.join(IMAGE_SUFFIXES)}",
        )
    if not out.parent.is_dir():
        raise InputError(str(out), f"directory {out.parent} does not exist")
    if out.is_dir():
        raise InputError(str(out), "is a directory")
    return out


async def _grab(args: argparse.Namespace):
    from adapters.gige import GigECamera

    cam = GigECamera(
        args.camera_id,
        name="camera",
        exposure_us=args.exposure_us,
        gain=args.gain,
        pixel_format=args.pixel_format,
        timeout_s=args.timeout_s,
    )
    await cam.open()
    try:
        return await cam.grab(), cam.address
    finally:
        await cam.close()


def write_image_atomic(path: Path, image) -> None:
    """Encode ``image`` for ``path``'s suffix and write it via a temp file in the same directory + rename,
    so a reader never sees a half-written file and a failure leaves nothing behind."""
    import cv2

    ok, encoded = cv2.imencode(path.suffix.lower(), image)
    if not ok:
        raise InputError(str(path), f"cannot encode a {image.dtype} image as {path.suffix}")
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(encoded.tobytes())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _grab_handler(args: argparse.Namespace) -> int:
    out = _check_grab_args(args)
    _quiet_logs()
    try:
        frame, address = asyncio.run(_grab(args))
    except InvalidCommand as exc:  # refused before anything was written: a bad argument for this camera
        raise InputError(f"--id {args.camera_id}", exc.detail) from None
    except DeviceError as exc:
        if args.json:
            print(
                json.dumps({"ok": False, "error": {"kind": exc.kind, "code": exc.code, "message": str(exc)}})
            )
        raise
    write_image_atomic(out, frame.image)
    report = {
        "ok": True,
        "camera": args.camera_id,
        "address": address,
        "output": str(out),
        "frame_id": frame.frame_id,
        "width": int(frame.image.shape[1]),
        "height": int(frame.image.shape[0]),
        "dtype": str(frame.image.dtype),
        "exposure_us": frame.exposure_us,
        "trigger_to_frame_ms": frame.meta.get("trigger_to_frame_ms"),
    }
    if args.json:
        print(json.dumps(report))
    else:
        print(
            f"camera {args.camera_id} ({address}): frame {frame.frame_id} {report['width']}x{report['height']} "
            f"{report['dtype']} -> {out}"
        )
    return 0
