"""GigE camera adapter against Aravis' fake camera in a separate process, over real GVCP/GVSP on 127.0.0.1.

One fake camera process serves the whole module (one camera per IP; the tests run in file order and the
last ones kill and restart it). The tests that need Aravis skip with the reason when ``gi``/Aravis 0.8 cannot
be imported; the error-mapping and frame-source tests run everywhere.
"""

from __future__ import annotations

import asyncio
import json
import statistics
import sys

import cv2
import numpy as np
import pytest
import structlog

import cell.cli
from adapters.errors import (
    DeviceError,
    DeviceTimeout,
    Disconnected,
    IncompleteFrame,
    InvalidCommand,
    NotInitialized,
    ProtocolError,
)
from adapters.gige import (
    GLIB_ERROR_MAP,
    AravisUnavailable,
    GigECamera,
    list_cameras,
    load_aravis,
    map_glib_error,
)
from adapters.protocols import Camera
from sim_adapters.gige_sim import (
    CachedSource,
    SimProcess,
    callable_source,
    image_source,
    pattern_source,
    scene_source,
)

SERIAL = "TGIGE"
DEVICE_ID = f"Aravis-Fake-{SERIAL}"
IP = "127.0.0.1"
W, H = 640, 480


def _aravis_reason() -> str | None:
    try:
        load_aravis()
    except AravisUnavailable as exc:
        return str(exc)
    return None


ARAVIS_MISSING = _aravis_reason()
needs_aravis = pytest.mark.skipif(
    ARAVIS_MISSING is not None, reason=f"Aravis/GI not importable: {ARAVIS_MISSING}"
)


def run(coro):
    return asyncio.run(coro)


@pytest.fixture
def cli_main():
    """``cell`` as its users call it (only the chosen group's module loads)."""
    yield cell.cli.main
    structlog.reset_defaults()  # the CLI configures structlog for its process; do not leak that


# ------------------------------------------------------------------------------------------ without Aravis


class _FakeGLibError(Exception):
    def __init__(self, domain: str, code: int, message: str) -> None:
        super().__init__(message)
        self.domain, self.code, self.message = domain, code, message


@pytest.mark.parametrize(
    ("domain", "code", "cls"),
    [
        ("arv-device-error-quark", 5, DeviceTimeout),
        ("arv-device-error-quark", 6, Disconnected),
        ("arv-device-error-quark", 1, InvalidCommand),
        ("arv-device-error-quark", 14, ProtocolError),  # not listed: falls back to the domain's row
        ("arv-gc-error-quark", 4, InvalidCommand),
        ("g-io-error-quark", 1, DeviceError),
    ],
)
def test_glib_errors_map_to_typed_errors_naming_the_camera(domain, code, cls):
    err = map_glib_error(
        _FakeGLibError(domain, code, "[Width] read_register timeout"), "camera.feeder", "grab (10.0.0.5)"
    )
    assert type(err) is cls
    assert err.device == "camera.feeder"
    assert "10.0.0.5" in str(err) and "read_register timeout" in str(err)
    assert err.code == f"{domain.removesuffix('-quark')}:{code}"
    assert (domain, code) in GLIB_ERROR_MAP or (domain, None) in GLIB_ERROR_MAP or cls is DeviceError


def test_missing_aravis_gives_a_clear_error(monkeypatch):
    monkeypatch.setitem(sys.modules, "gi", None)  # makes ``import gi`` raise ImportError
    with pytest.raises(AravisUnavailable, match="gir1.2-aravis-0.8.*PyGObject"):
        load_aravis()


def test_bad_constructor_arguments_are_refused():
    with pytest.raises(InvalidCommand, match="pixel_format"):
        GigECamera(IP, pixel_format="RGB8")
    with pytest.raises(InvalidCommand, match="timeout_s"):
        GigECamera(IP, timeout_s=0)
    with pytest.raises(InvalidCommand, match="empty"):
        GigECamera("")


def test_grab_before_open_is_refused():
    cam = GigECamera(IP, name="camera.x")
    with pytest.raises(NotInitialized, match="not open"):
        run(cam.grab())


def test_frame_sources(tmp_path):
    img = np.arange(40 * 30, dtype=np.uint8).reshape(30, 40)
    path = tmp_path / "src.png"
    cv2.imwrite(str(path), img)
    src = image_source(path)
    assert np.array_equal(src(40, 30), img)
    assert src(20, 15).shape == (15, 20)
    with pytest.raises(FileNotFoundError):
        image_source(tmp_path / "missing.png")
    with pytest.raises(ValueError, match="MODULE:CALLABLE"):
        callable_source("numpy")
    assert callable_source("sim_adapters.gige_sim:pattern_source") is pattern_source
    calls = []
    cached = CachedSource(lambda w, h: calls.append((w, h)) or np.zeros((h, w), np.uint8))
    cached(8, 4), cached(8, 4), cached(4, 2)
    assert calls == [(8, 4), (4, 2)]
    a, b = pattern_source(1)(64, 48), pattern_source(1)(64, 48)
    assert a.dtype == np.uint8 and a.shape == (48, 64) and np.array_equal(a, b)


def test_scene_source_is_a_seeded_feeder_frame():
    first, again, other = scene_source(5)(320, 240), scene_source(5)(320, 240), scene_source(6)(320, 240)
    assert first.dtype == np.uint8 and first.shape == (240, 320)
    assert np.array_equal(first, again) and not np.array_equal(first, other)
    # dark parts on a bright field, like the feeder's backlight
    assert np.median(first) > 150 and first.min() < 100


class _RecordingTwin:
    """Stands in for the digital twin: renders a known image per camera and records the calls."""

    def __init__(self) -> None:
        self.calls: list[str] = []

    def render(self, camera: str) -> np.ndarray:
        self.calls.append(camera)
        value = {"feeder": 10, "inspection": 200}[camera]
        return np.full((48, 64), value, np.uint8)


def test_twin_source_fetches_frames_over_the_twin_link(tmp_path):
    from sim_adapters.gige_sim import twin_source
    from sim_adapters.twin_link import serve_twin, stop_twin

    twin = _RecordingTwin()
    address = str(tmp_path / "twin.sock")
    server = serve_twin(twin, address)
    try:
        inspection = twin_source(address, "inspection")
        assert np.array_equal(inspection(64, 48), np.full((48, 64), 200, np.uint8))
        resized = twin_source(address, "feeder")(32, 24)  # other ROI: resized, not cropped
        assert resized.shape == (24, 32) and (resized == 10).all()
        assert twin.calls == ["inspection", "feeder"]
    finally:
        stop_twin(server, address)


# ------------------------------------------------------------------------------------ against the fake camera


@pytest.fixture(scope="module")
def source_image(tmp_path_factory) -> tuple[np.ndarray, str]:
    rng = np.random.default_rng(7)
    img = rng.integers(0, 256, size=(H, W), dtype=np.uint8)
    path = tmp_path_factory.mktemp("gige") / "served.png"
    cv2.imwrite(str(path), img)
    return img, str(path)


@pytest.fixture(scope="module")
def fake_camera(source_image):
    if ARAVIS_MISSING:
        pytest.skip(f"Aravis/GI not importable: {ARAVIS_MISSING}")
    _img, path = source_image
    args = (
        "--ip",
        IP,
        "--serial",
        SERIAL,
        "--width",
        str(W),
        "--height",
        str(H),
        "--image",
        path,
        "--trigger-hz",
        "1000",
    )
    sim = SimProcess(*args).start()
    holder = {"sim": sim, "args": args}
    yield holder
    holder["sim"].stop()


def _camera(**kw) -> GigECamera:
    kw.setdefault("exposure_us", 1000)
    kw.setdefault("timeout_s", 1.0)
    return GigECamera(kw.pop("target", IP), name="camera.test", **kw)


@needs_aravis
@pytest.mark.gige
def test_open_by_ip_reads_identity_and_settings(fake_camera):
    async def go():
        cam = _camera(gain=2)
        assert isinstance(cam, Camera)
        await cam.open()
        await cam.open()  # idempotent
        try:
            return cam.identity, cam.settings, cam.address
        finally:
            await cam.close()
            await cam.close()

    identity, settings, address = run(go())
    assert identity["serial"] == SERIAL and identity["vendor"] == "Aravis"
    assert (settings.width, settings.height, settings.pixel_format) == (W, H, "Mono8")
    assert settings.exposure_us == pytest.approx(1000) and settings.gain == pytest.approx(2)
    assert address == IP


@needs_aravis
@pytest.mark.gige
def test_discovery_lists_the_camera_and_it_opens_by_id(fake_camera):
    found = [c for c in list_cameras() if c.device_id == DEVICE_ID]
    assert found, "fake camera not discovered"
    assert found[0].address == IP and found[0].serial == SERIAL

    async def go():
        async with _camera(target=DEVICE_ID) as cam:
            frame = await cam.grab()
            return cam.address, frame

    address, frame = run(go())
    assert address == IP  # learnt at open: reconnects go to the IP, not through discovery
    assert frame.image.shape == (H, W)


@needs_aravis
@pytest.mark.gige
def test_exposure_gain_pixel_format_set_and_read_back(fake_camera, source_image):
    src, _ = source_image

    async def go():
        async with _camera() as cam:
            s1 = await cam.configure(exposure_us=5000, gain=3)
            errors = []
            for kw in ({"exposure_us": 1e9}, {"gain": 99}, {"pixel_format": "RGB8"}):
                try:
                    await cam.configure(**kw)
                except InvalidCommand as exc:
                    errors.append(str(exc))
            s_after = cam.settings
            s16 = await cam.configure(pixel_format="Mono16")
            f16 = await cam.grab()
            s8 = await cam.configure(pixel_format="Mono8")
            f8 = await cam.grab()
            return s1, errors, s_after, s16, f16, s8, f8

    s1, errors, s_after, s16, f16, s8, f8 = run(go())
    assert (s1.exposure_us, s1.gain) == (pytest.approx(5000), pytest.approx(3))
    assert len(errors) == 3
    assert "exposure_us=1e+09" in errors[0] and "gain=99" in errors[1] and "RGB8" in errors[2]
    assert s_after == s1  # refused values wrote nothing
    assert s16.pixel_format == "Mono16" and f16.image.dtype == np.uint16
    assert np.array_equal(f16.image, src.astype(np.uint16) * 257)
    assert f16.exposure_us == pytest.approx(5000)
    assert s8.pixel_format == "Mono8" and np.array_equal(f8.image, src)


@needs_aravis
@pytest.mark.gige
def test_frames_equal_the_served_image_ids_increase_and_latency_is_measured(fake_camera, source_image):
    src, _ = source_image
    sim = fake_camera["sim"]
    sim.command("frame-counter on")

    async def go():
        async with _camera() as cam:
            return [await cam.grab() for _ in range(30)]

    try:
        frames = run(go())
    finally:
        sim.command("frame-counter off")
    ids = [f.frame_id for f in frames]
    assert all(b > a for a, b in zip(ids, ids[1:], strict=False)), ids
    stamps = [int.from_bytes(f.image.reshape(-1)[:4].tobytes(), "little") for f in frames]
    assert stamps == list(range(stamps[0], stamps[0] + 30))  # one served frame per trigger, none stale
    for f in frames:
        assert f.image.dtype == np.uint8 and f.image.shape == (H, W)
        assert np.array_equal(f.image.reshape(-1)[4:], src.reshape(-1)[4:])
        assert f.camera == "camera.test"
    # loopback UDP drops a stream packet now and then on a loaded machine: the adapter's one retry brings the
    # frame (a second camera test counts the retries a lost-packet fault causes)
    assert sum(f.meta["retries"] for f in frames) <= 2, [f.meta["retries"] for f in frames]
    assert all(b.timestamp_s >= a.timestamp_s for a, b in zip(frames, frames[1:], strict=False))
    latency_ms = sorted(f.meta["trigger_to_frame_ms"] for f in frames[1:])
    print(
        f"\ntrigger->frame {W}x{H} Mono8: median {statistics.median(latency_ms):.2f} ms, max {latency_ms[-1]:.2f} ms"
    )
    assert all(0 < t < 1000 * 1.0 + 1 for t in latency_ms)  # within the grab budget by construction


@needs_aravis
@pytest.mark.gige
def test_incomplete_frames_are_retried_once_then_raised(fake_camera, source_image):
    src, _ = source_image
    sim = fake_camera["sim"]

    async def go():
        async with _camera(timeout_s=1.0) as cam:
            await cam.grab()
            before = sim.command("stats")["frames"]
            sim.command("lost-ratio 0.05")  # every frame of ~470 packets loses some
            try:
                with pytest.raises(IncompleteFrame) as info:
                    await cam.grab()
            finally:
                sim.command("lost-ratio 0")
            served = sim.command("stats")["frames"] - before
            after = await cam.grab()
            return info.value, served, after

    err, served, after = run(go())
    assert served == 2  # the first trigger and its one retry
    assert err.device == "camera.test" and "127.0.0.1" in str(err) and err.code
    assert np.array_equal(after.image, src)


@needs_aravis
@pytest.mark.gige
def test_no_frame_gives_timeout_then_disconnected_then_reconnect(fake_camera, source_image):
    src, _ = source_image
    sim = fake_camera["sim"]

    async def go():
        async with _camera(timeout_s=0.3, max_timeouts=2) as cam:
            await cam.grab()
            sim.command("lost-ratio 1")  # the camera answers GVCP but no stream packet arrives
            errors = []
            try:
                for _ in range(2):
                    try:
                        await cam.grab()
                    except DeviceError as exc:
                        errors.append(exc)
            finally:
                sim.command("lost-ratio 0")
            frame = await cam.grab()
            return errors, frame, cam.reconnects

    errors, frame, reconnects = run(go())
    assert [type(e) for e in errors] == [DeviceTimeout, Disconnected]
    assert "no frame within" in str(errors[0]) and "2 timeouts in a row" in str(errors[1])
    assert reconnects == 1 and np.array_equal(frame.image, src)


@needs_aravis
@pytest.mark.gige
def test_cli_grab_writes_the_served_image(fake_camera, source_image, tmp_path, capsys, cli_main):
    src, _ = source_image
    out = tmp_path / "grab.png"
    rc = cli_main(["device", "camera", "grab", "--id", IP, "-o", str(out), "--exposure-us", "2000", "--json"])
    report = json.loads(capsys.readouterr().out)
    assert rc == 0 and report["ok"] and report["width"] == W and report["exposure_us"] == pytest.approx(2000)
    assert np.array_equal(cv2.imread(str(out), cv2.IMREAD_UNCHANGED), src)
    assert [p.name for p in tmp_path.iterdir()] == ["grab.png"]  # no temp file left behind

    rc = cli_main(["device", "camera", "list", "--json"])
    listed = json.loads(capsys.readouterr().out)
    assert rc == 0 and any(c["device_id"] == DEVICE_ID and c["address"] == IP for c in listed["cameras"])


@needs_aravis
@pytest.mark.gige
@pytest.mark.parametrize(
    ("argv", "rc", "message"),
    [
        (["--exposure-us", "-5"], 2, "--exposure-us"),
        (["--exposure-us", "1e9"], 2, "exposure_us=1e+09"),  # outside the camera's bounds: refused, exit 2
        (["--timeout-s", "0"], 2, "--timeout-s"),
        (["-o", "{tmp}/x.jpg"], 2, "unsupported image type"),
        (["-o", "{tmp}/no/such/dir/x.png"], 2, "does not exist"),
        (["--id", "Aravis-Fake-NOPE"], 1, "camera not found"),
    ],
)
def test_cli_grab_bad_input_and_faults(fake_camera, tmp_path, capsys, cli_main, argv, rc, message):
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    base = {"--id": IP, "-o": str(tmp_path / "out.png")}
    for flag in ("--id", "-o"):
        if flag not in argv:
            argv = [flag, base[flag], *argv]
    try:
        code = cli_main(["device", "camera", "grab", *argv])
    except SystemExit as exc:  # an option refused by its argparse type
        code = exc.code
    assert code == rc
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1
    assert not (tmp_path / "out.png").exists()


@needs_aravis
@pytest.mark.gige
@pytest.mark.slow  # the whole suite (CI) runs it; the quick loop does not
def test_killed_camera_times_out_then_reconnects_after_restart(fake_camera, source_image):
    """Runs last: kills the module's camera process and starts a new one in its place."""
    src, _ = source_image

    async def go():
        async with _camera(timeout_s=0.3, max_timeouts=2) as cam:
            await cam.grab()
            fake_camera["sim"].kill()
            errors = []
            for _ in range(2):
                try:
                    await cam.grab()
                except DeviceError as exc:
                    errors.append(exc)
            fake_camera["sim"] = SimProcess(*fake_camera["args"]).start()
            frame = await cam.grab()
            return errors, frame, cam.reconnects

    errors, frame, reconnects = run(go())
    # The first failure is a timeout (GVCP write or frame); the heartbeat's control-lost may turn the
    # second into Disconnected earlier than the count does: either way the camera is declared lost.
    assert isinstance(errors[0], DeviceTimeout | Disconnected) and isinstance(errors[1], Disconnected)
    assert all("camera.test" in str(e) and IP in str(e) for e in errors)
    assert reconnects == 1 and np.array_equal(frame.image, src)
