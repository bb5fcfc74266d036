"""GigE Vision camera simulator: Aravis' ``GvFakeCamera`` serving our own images over real GVCP/GVSP.

Run it as its own process (the fill callback needs the GIL on every frame, and a separate process is what
lets tests kill and restart the "camera")::

    python -m sim_adapters.gige_sim --ip 127.0.0.1 --serial SIM01 --width 1024 --height 768 \
        [--source MODULE:CALLABLE | --image x.png | --scene-seed N | --twin /run/cell/twin.sock] \
        [--trigger-hz 250] [--frame-counter]

It prints one JSON line when it is serving (``{"ready": true, "device_id": "Aravis-Fake-SIM01", ...}``),
then reads optional knob commands from stdin, one per line, each answered with one JSON line (end of
stdin stops only with ``--quit-on-eof``, so a test's camera dies with the test process):

* ``lost-ratio R``: drop a fraction ``R`` (0..1) of the stream packets (produces incomplete frames);
* ``frame-counter on|off``: stamp the frame count (uint32 little-endian) into the first 4 bytes;
* ``quit``: restore the default fill pattern and exit.

Why ctypes: on Aravis 0.8.26 the introspection annotation of ``arv_fake_camera_set_fill_pattern`` is
``scope="call"``, so PyGObject frees the Python closure when the setter returns and the camera thread then
calls a dangling pointer. Calling the C function directly with a ``CFUNCTYPE`` kept alive for the life of
the process is the route that works.

A frame source is any callable ``(width, height) -> np.ndarray`` of dtype uint8 and shape (height, width).

One camera per IP address: GVCP listens on UDP 3956, and a second fake on the same address starts without
complaint but steals the first one's traffic. For two cameras (feeder and inspection) give the second one
127.0.0.2, which has to exist on ``lo`` first; as root inside a network namespace::

    unshare -n sh -c 'ip link set lo up; ip addr add 127.0.0.2/8 dev lo; ...'
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import importlib
import json
import os
import signal
import statistics
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sim_adapters.twin_link import connect_twin

FrameSource = Callable[[int, int], np.ndarray]

# GenICam PFNC codes the fake camera offers.
#: How often the fake camera's thread wakes to look for a software trigger while acquisition runs. Each
#: wake-up is a poll of its sockets: at 1000 Hz two idle cameras of a wire-level cell cost a fifth of a core
#: each (mostly kernel time, measured over a 50-part lot); at 250 Hz a grab waits at most 4 ms more.
TRIGGER_POLL_HZ = 250.0
PFNC_MONO8 = 0x01080001
PFNC_MONO16 = 0x01100007
PFNC_RGB8 = 0x02180014
_PFNC_BAYER8 = frozenset({0x01080008, 0x01080009, 0x0108000A, 0x0108000B})


# --------------------------------------------------------------------------------------------- frame sources


def pattern_source(seed: int = 0) -> FrameSource:
    """A deterministic stand-in scene: bright field with dark rings, used when the renderer is unavailable."""

    def render(width: int, height: int) -> np.ndarray:
        rng = np.random.default_rng(seed)
        img = np.full((height, width), 200, np.uint8)
        yy, xx = np.mgrid[0:height, 0:width]
        r_px = max(6.0, min(width, height) / 30.0)
        for _ in range(12):
            cx, cy = rng.uniform(r_px, width - r_px), rng.uniform(r_px, height - r_px)
            d2 = (xx - cx) ** 2 + (yy - cy) ** 2
            img[(d2 <= r_px**2) & (d2 >= (0.4 * r_px) ** 2)] = 40
        img ^= rng.integers(0, 8, size=img.shape, dtype=np.uint8)  # a little noise so frames are not flat
        return img

    return render


def scene_source(seed: int, n_washers: int = 12) -> FrameSource:
    """A feeder frame from the synthetic renderer, or ``pattern_source`` when the renderer cannot be used."""

    def render(width: int, height: int) -> np.ndarray:
        try:
            from sim_adapters import render as renderer

            geometry = renderer.default_geometry()
            image, _truth = renderer.random_feeder_scene(seed, n_washers, geometry, size_rc=(height, width))
            return np.ascontiguousarray(image, dtype=np.uint8)
        except Exception as exc:  # renderer missing or changed: the camera must still serve something useful
            print(f"gige_sim: renderer unavailable ({exc!r}); serving the fallback pattern", file=sys.stderr)
            return pattern_source(seed)(width, height)

    return render


def image_source(path: str | Path) -> FrameSource:
    """Serve one image file (converted to 8-bit grey); resized with area interpolation if the ROI differs."""
    import cv2

    image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if image is None:
        raise FileNotFoundError(f"{path}: not a readable image")

    def render(width: int, height: int) -> np.ndarray:
        if image.shape == (height, width):
            return image
        return cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA)

    return render


def callable_source(spec: str) -> FrameSource:
    """``MODULE:CALLABLE``: import the module and return the callable."""
    module_name, sep, attr = spec.partition(":")
    if not sep or not module_name or not attr:
        raise ValueError(f"--source {spec!r}: expected MODULE:CALLABLE")
    fn = getattr(importlib.import_module(module_name), attr)
    if not callable(fn):
        raise ValueError(f"--source {spec!r}: {attr} is not callable")
    return fn


def twin_source(address: str, camera_name: str) -> FrameSource:
    """Frames rendered by the digital twin for ``camera_name`` (``"feeder"`` or ``"inspection"``)."""
    twin = connect_twin(address)
    lock = threading.Lock()  # one proxy connection; the fake camera thread is the only caller anyway

    def render(width: int, height: int) -> np.ndarray:
        with lock:
            image = np.asarray(twin.render(camera_name))
        if image.shape != (height, width):
            import cv2

            image = cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA)
        return np.ascontiguousarray(image, dtype=np.uint8)

    return render


class CachedSource:
    """Calls a static source once per ROI size (rendering a scene per frame would cap the frame rate)."""

    def __init__(self, source: FrameSource) -> None:
        self._source = source
        self._cache: dict[tuple[int, int], np.ndarray] = {}

    def __call__(self, width: int, height: int) -> np.ndarray:
        key = (width, height)
        if key not in self._cache:
            self._cache[key] = np.ascontiguousarray(self._source(width, height), dtype=np.uint8)
        return self._cache[key]


# ------------------------------------------------------------------------------------------ fake camera side


@dataclass
class SimStats:
    frames: int = 0
    fill_errors: int = 0
    last_error: str = ""


class FakeGigECamera:
    """One ``Aravis.GvFakeCamera`` on ``ip`` whose pixels come from ``source``.

    ``start()`` creates the camera and installs the ctypes fill callback; ``stop()`` restores the default
    pattern before the callback object is released (the C side must never hold a dangling pointer).
    """

    def __init__(
        self,
        ip: str,
        serial: str,
        width: int,
        height: int,
        source: FrameSource,
        *,
        trigger_hz: float = TRIGGER_POLL_HZ,
        frame_counter: bool = False,
        faults=None,
        steps: tuple[str, ...] = (),
    ) -> None:
        self.ip = ip
        self.serial = serial
        self.width = width
        self.height = height
        self.source = source
        self.trigger_hz = trigger_hz
        self.frame_counter = frame_counter
        self.stats = SimStats()
        #: this camera's rows of a fault plan (``sim_adapters.wire_faults.WireFaults``), fed on every frame;
        #: ``steps``: the workflow step its frames belong to (identify or inspect)
        self.faults, self.steps = faults, steps
        self._lost_frames = 0  # frames a lost-packets fault still spoils
        self._gv = None
        self._fake_ptr = None
        self._lib = None
        self._cb = None

    @property
    def device_id(self) -> str:
        return f"Aravis-Fake-{self.serial}"

    def start(self) -> None:
        import gi

        gi.require_version("Aravis", "0.8")
        from gi.repository import Aravis

        lib = ctypes.CDLL("libaravis-0.8.so.0")
        fill_t = ctypes.CFUNCTYPE(
            None, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_uint32, ctypes.c_uint32, ctypes.c_uint32
        )
        lib.arv_fake_camera_set_fill_pattern.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p]
        lib.arv_fake_camera_set_fill_pattern.restype = None
        lib.arv_buffer_get_data.restype = ctypes.c_void_p
        lib.arv_buffer_get_data.argtypes = [ctypes.c_void_p, ctypes.c_void_p]
        for fn in ("arv_buffer_get_image_width", "arv_buffer_get_image_height"):
            getattr(lib, fn).argtypes = [ctypes.c_void_p]
            getattr(lib, fn).restype = ctypes.c_int
        get_pointer = ctypes.pythonapi.PyCapsule_GetPointer
        get_pointer.restype = ctypes.c_void_p
        get_pointer.argtypes = [ctypes.py_object, ctypes.c_char_p]

        gv = Aravis.GvFakeCamera.new(self.ip, self.serial)
        if gv is None or not gv.is_running():
            raise OSError(f"fake camera could not bind {self.ip} (GVCP port 3956)")
        fake = gv.get_fake_camera()
        fake.write_register(Aravis.FAKE_CAMERA_REGISTER_WIDTH, self.width)
        fake.write_register(Aravis.FAKE_CAMERA_REGISTER_HEIGHT, self.height)
        fake.set_trigger_frequency(self.trigger_hz)
        self._fake_ptr = get_pointer(fake.__gpointer__, None)
        self._lib = lib
        self._cb = fill_t(self._fill)  # referenced by self for the process lifetime
        lib.arv_fake_camera_set_fill_pattern(self._fake_ptr, ctypes.cast(self._cb, ctypes.c_void_p), None)
        self._gv = gv

    #: lost-packet ratio of each camera kind of the plan (1.0: no frame gets through; 0.05: every frame of
    #: ~470 packets loses some, as tests/test_gige.py finds)
    PLAN_LOST_RATIO = {"no_frames": 1.0, "lost_packets": 0.05, "incomplete_frames": 0.05}
    #: frames a lost-packets fault spoils: the one triggered and the adapter's one retry of an incomplete
    #: frame (else the adapter hides it, as it should, and the wire shows nothing the in-process row shows)
    LOST_PACKETS_FRAMES = 2

    def _fault_plan(self) -> None:
        """Feed the plan's trigger engine with this frame and set the stream's packet loss for it: a lost-
        packets fault for this frame and the adapter's retry of it, no frames / incomplete frames for
        ``duration_s``."""
        if self._lost_frames:
            self._lost_frames -= 1
            if not self._lost_frames:
                self.set_lost_ratio(0.0)
        hits = self.faults.command("grab", self.steps)
        for f in hits.once:  # lost_packets
            self._lost_frames = self.LOST_PACKETS_FRAMES
            self.set_lost_ratio(self.PLAN_LOST_RATIO[f.kind])
        for f in hits.begun:
            key = self.faults.started(f)
            self.set_lost_ratio(self.PLAN_LOST_RATIO[f.kind])
            timer = threading.Timer(f.duration_s, self._fault_ended, (key,))
            timer.daemon = True
            timer.start()

    def _fault_ended(self, key: int) -> None:
        if self.faults.ended(key) is not None and self._gv is not None:
            self.set_lost_ratio(0.0)

    def set_lost_ratio(self, ratio: float) -> None:
        if not 0.0 <= ratio <= 1.0:
            raise ValueError(f"lost-ratio {ratio}: must be within 0..1")
        self._gv.set_property("gvsp-lost-ratio", ratio)

    def stop(self) -> None:
        if self._lib is not None and self._fake_ptr is not None:
            self._lib.arv_fake_camera_set_fill_pattern(self._fake_ptr, None, None)
        self._gv = None  # drops the GObject: stops its threads and closes the sockets

    def _fill(self, buf, _data, _exposure_us, _gain, pixel_format) -> None:
        # Runs in Aravis' camera thread. An exception escaping a ctypes callback is only printed and the
        # frame would go out half-written, so everything is caught and counted.
        try:
            lib = self._lib
            width = lib.arv_buffer_get_image_width(buf)
            height = lib.arv_buffer_get_image_height(buf)
            dst = lib.arv_buffer_get_data(buf, None)
            if not dst or width <= 0 or height <= 0:
                return
            if self.faults is not None:
                self._fault_plan()
            image = self.source(width, height)
            if image.shape != (height, width) or image.dtype != np.uint8:
                raise ValueError(f"source returned {image.dtype}{image.shape}, need uint8({height}, {width})")
            self.stats.frames += 1
            if self.frame_counter:
                image = image.copy()
                image.reshape(-1)[:4] = np.frombuffer(np.uint32(self.stats.frames).tobytes(), np.uint8)
            if pixel_format == PFNC_MONO8 or pixel_format in _PFNC_BAYER8:
                out = image
            elif pixel_format == PFNC_MONO16:
                out = image.astype("<u2") * np.uint16(257)  # full 16-bit scale: 255 -> 65535
            elif pixel_format == PFNC_RGB8:
                out = np.repeat(image[:, :, None], 3, axis=2)
            else:
                return
            out = np.ascontiguousarray(out)
            ctypes.memmove(dst, out.ctypes.data, out.nbytes)
        except Exception as exc:  # noqa: BLE001 - must not escape into C
            self.stats.fill_errors += 1
            self.stats.last_error = repr(exc)


# ------------------------------------------------------------------------------------------------ process CLI


def _build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m sim_adapters.gige_sim", description="Aravis fake GigE camera serving our images."
    )
    p.add_argument("--ip", default="127.0.0.1", help="address to bind (one per camera; GVCP port 3956)")
    p.add_argument("--serial", default="SIM01", help="serial number; the device id is Aravis-Fake-<serial>")
    p.add_argument("--width", type=int, default=None, help="image width in px (default: image width or 1024)")
    p.add_argument(
        "--height", type=int, default=None, help="image height in px (default: image height or 768)"
    )
    src = p.add_mutually_exclusive_group()
    src.add_argument(
        "--source", help="MODULE:CALLABLE returning a uint8 (height, width) image for (width, height)"
    )
    src.add_argument("--image", help="serve this image file (grey)")
    src.add_argument(
        "--scene-seed", type=int, help="serve a synthetic feeder scene with this seed (default 0)"
    )
    src.add_argument(
        "--twin",
        metavar="ADDRESS",
        help="Unix socket of the digital twin's manager; frames from twin.render()",
    )
    p.add_argument(
        "--camera-name",
        default="feeder",
        choices=("feeder", "inspection"),
        help="camera rendered by the twin",
    )
    p.add_argument(
        "--trigger-hz",
        type=float,
        default=TRIGGER_POLL_HZ,
        help=f"how often the fake polls for a software trigger (default {TRIGGER_POLL_HZ:g})",
    )
    p.add_argument(
        "--frame-counter", action="store_true", help="stamp the frame count into the first 4 bytes"
    )
    p.add_argument(
        "--quit-on-eof", action="store_true", help="exit when stdin closes (a supervising parent died)"
    )
    from sim_adapters.wire_faults import add_faults_argument

    add_faults_argument(p)
    return p


def _make_source(args) -> tuple[FrameSource, int, int]:
    width, height = args.width, args.height
    if args.image:
        source: FrameSource = CachedSource(image_source(args.image))
        if width is None or height is None:
            import cv2

            shape = cv2.imread(args.image, cv2.IMREAD_GRAYSCALE).shape
            height, width = height or shape[0], width or shape[1]
    elif args.source:
        source = callable_source(args.source)
    elif args.twin:
        source = twin_source(args.twin, args.camera_name)
    else:
        source = CachedSource(scene_source(args.scene_seed or 0))
    width, height = width or 1024, height or 768
    if not (1 <= width <= 2048 and 1 <= height <= 2048):
        raise ValueError(f"--width/--height {width}x{height}: the fake sensor is at most 2048x2048")
    return source, width, height


def _reply(**fields) -> None:
    print(json.dumps(fields), flush=True)


def _serve_commands(cam: FakeGigECamera, stop: threading.Event, quit_on_eof: bool) -> None:
    for line in sys.stdin:
        words = line.split()
        if not words:
            continue
        try:
            if words[0] == "quit":
                _reply(ok=True, cmd="quit")
                break
            if words[0] == "lost-ratio" and len(words) == 2:
                cam.set_lost_ratio(float(words[1]))
            elif words[0] == "frame-counter" and len(words) == 2 and words[1] in ("on", "off"):
                cam.frame_counter = words[1] == "on"
            elif words[0] == "stats":
                if cam.faults is not None:
                    _reply(ok=True, cmd="stats", frames=cam.stats.frames, fault_plan=cam.faults.status())
                    continue
            else:
                raise ValueError(f"unknown command {line.strip()!r}")
            _reply(
                ok=True,
                cmd=words[0],
                frames=cam.stats.frames,
                fill_errors=cam.stats.fill_errors,
                last_error=cam.stats.last_error,
            )
        except ValueError as exc:
            _reply(ok=False, error=str(exc))
    else:
        if not quit_on_eof:  # stdin closed (run in the background): keep serving until a signal
            return
    stop.set()


def main(argv: list[str] | None = None) -> int:
    args = _build_parser().parse_args(argv)
    try:
        source, width, height = _make_source(args)
    except (ValueError, FileNotFoundError, ImportError, AttributeError, OSError) as exc:
        print(f"gige_sim: error: {exc}", file=sys.stderr)
        return 2
    from sim_adapters.fault_plan import FaultPlanError
    from sim_adapters.wire_faults import wire_faults_from_args

    device = f"{args.camera_name}_camera"
    try:
        faults = wire_faults_from_args(args.faults, device, connect_twin(args.twin) if args.twin else None)
    except FaultPlanError as exc:
        print(f"gige_sim: error: {exc}", file=sys.stderr)
        return 2
    cam = FakeGigECamera(
        args.ip,
        args.serial,
        width,
        height,
        source,
        trigger_hz=args.trigger_hz,
        frame_counter=args.frame_counter,
        faults=faults,
        steps=("identify",) if args.camera_name == "feeder" else ("inspect",),
    )
    try:
        cam.start()
    except (ImportError, ValueError, OSError) as exc:
        print(f"gige_sim: error: {exc}", file=sys.stderr)
        return 1
    stop = threading.Event()
    for signum in (signal.SIGTERM, signal.SIGINT):
        signal.signal(signum, lambda *_: stop.set())
    _reply(
        ready=True,
        ip=cam.ip,
        serial=cam.serial,
        device_id=cam.device_id,
        width=width,
        height=height,
        pid=os.getpid(),
    )
    threading.Thread(target=_serve_commands, args=(cam, stop, args.quit_on_eof), daemon=True).start()
    try:
        while not stop.wait(0.2):
            pass
    finally:
        cam.stop()
    return 0


# ------------------------------------------------------------------------------------ test and bench support


class SimProcess:
    """A running ``gige_sim`` process (context manager): ``ready`` holds its JSON ready line."""

    def __init__(self, *args: str, ready_timeout_s: float = 10.0) -> None:
        self.args = list(args)
        self.ready_timeout_s = ready_timeout_s
        self.proc: subprocess.Popen | None = None
        self.ready: dict = {}

    def start(self) -> SimProcess:
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "sim_adapters.gige_sim", "--quit-on-eof", *self.args],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            bufsize=1,
        )
        line = _readline_with_timeout(self.proc, self.ready_timeout_s)
        if not line:
            err = self.stop()
            raise RuntimeError(f"gige_sim did not start: {err.strip()[-500:]}")
        self.ready = json.loads(line)
        return self

    def command(self, line: str, timeout_s: float = 5.0) -> dict:
        assert self.proc is not None and self.proc.stdin is not None
        self.proc.stdin.write(line + "\n")
        self.proc.stdin.flush()
        reply = _readline_with_timeout(self.proc, timeout_s)
        if not reply:
            raise RuntimeError(f"gige_sim gave no reply to {line!r}")
        return json.loads(reply)

    def kill(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(5)

    def stop(self) -> str:
        """Ask the process to exit cleanly (kill after 5 s); returns its stderr."""
        if self.proc is None or self.proc.stdout is None or self.proc.stdout.closed:
            return ""
        if self.proc.poll() is None:
            with contextlib.suppress(OSError):
                self.proc.stdin.write("quit\n")
                self.proc.stdin.flush()
            try:
                self.proc.wait(5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        err = self.proc.stderr.read() if self.proc.stderr else ""
        for stream in (self.proc.stdin, self.proc.stdout, self.proc.stderr):
            with contextlib.suppress(OSError):
                if stream:
                    stream.close()
        return err

    def __enter__(self) -> SimProcess:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


def _readline_with_timeout(proc: subprocess.Popen, timeout_s: float) -> str:
    result: list[str] = []
    reader = threading.Thread(target=lambda: result.append(proc.stdout.readline()), daemon=True)
    reader.start()
    reader.join(timeout_s)
    return result[0] if result else ""


def bench_roundtrip(
    n: int = 200,
    *,
    width: int = 1024,
    height: int = 768,
    ip: str = "127.0.0.1",
    packet_size: int | None = None,
) -> dict:
    """Software trigger -> frame in Python, through ``adapters.gige.GigECamera`` against a fake camera process.

    Returns ``{"n", "median_ms", "p95_ms", "width", "height", "pixel_format", "packet_size"}``. Needs
    Aravis and a free GVCP port on ``ip``. ``packet_size`` (bytes) is the GVSP packet size to ask for; None
    keeps the camera's (1400 on the fake).
    """
    import asyncio

    from adapters.gige import GigECamera

    async def run() -> list[float]:
        cam = GigECamera(
            ip, name="camera.bench", exposure_us=1000, gain=0, timeout_s=2.0, packet_size=packet_size
        )
        await cam.open()
        try:
            for _ in range(5):  # warm-up: first frames pay for buffer allocation and ARP
                await cam.grab()
            times_ms = []
            for _ in range(n):
                t0 = time.perf_counter()
                await cam.grab()
                times_ms.append((time.perf_counter() - t0) * 1e3)
            return times_ms
        finally:
            await cam.close()

    with SimProcess(
        "--ip",
        ip,
        "--serial",
        "BENCH",
        "--width",
        str(width),
        "--height",
        str(height),
        "--trigger-hz",
        "1000",
    ):
        times_ms = asyncio.run(run())
    times_ms.sort()
    return {
        "n": n,
        "median_ms": round(statistics.median(times_ms), 3),
        "p95_ms": round(times_ms[int(0.95 * (len(times_ms) - 1))], 3),
        "width": width,
        "height": height,
        "pixel_format": "Mono8",
        "packet_size": packet_size,
    }


if __name__ == "__main__":
    sys.exit(main())
