"""Sharing one digital twin between simulator processes: JSON lines on a Unix socket, no pickle.

Whoever can connect to the twin can call the few methods in :data:`SERVED` with arguments of the types that
table names, and nothing else: requests are JSON objects, replies are JSON objects (an image follows its
reply line as raw bytes whose count, dtype and shape the line gives). Nothing received is ever turned into
code or objects other than numbers, strings, lists and the one image array, so a hostile peer can at worst
lie about the twin, not run code in the server or in a client.

Who may connect: the socket is created mode 0600, and both ends check the other's user through
``SO_PEERCRED``: the server answers only its own user (and root), a client talks only to a server of its own
user (or root), so a socket another user planted at the configured path is refused, not believed.

Files: :func:`serve_twin` binds a new socket and never replaces anything; a path that already exists is
refused (:class:`TwinLinkError`) because this run did not create it. :func:`stop_twin` removes the socket
only while it is still the one this run created (same device and inode).

Kept free of the twin's own imports (renderer, vision) so a camera, robot or I/O simulator that only talks to
a twin served elsewhere starts quickly.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import socket
import socketserver
import stat
import struct
import threading
from collections import Counter
from concurrent.futures import Future
from dataclasses import dataclass
from typing import Any

import numpy as np

#: Longest request line a server reads (the largest real request is a pose: well under 1 KiB).
MAX_REQUEST_BYTES = 64 * 1024
#: Largest image a client accepts (a 1360x1024 mono8 close-up is 1.4 MB).
MAX_IMAGE_BYTES = 64 * 1024 * 1024
CAMERAS = ("feeder", "inspection")
#: how often the serving thread looks whether it is to stop (what stop_twin waits at most)
SHUTDOWN_POLL_S = 0.05


class TwinLinkError(PermissionError):
    """The twin link is refused: a path this run did not create, a peer of another user, a broken reply."""


class TwinCallError(RuntimeError):
    """The served twin raised an error other than a bad argument while running a call."""


# ---------------------------------------------------------------------------------------- the served API


def _pose(v: Any) -> tuple[float, ...]:
    if not isinstance(v, list) or len(v) != 6:
        raise ValueError("a pose is a list of 6 numbers")
    out = tuple(_number(x) for x in v)
    return out


def _number(v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise ValueError(f"{v!r} is not a finite number")
    return float(v)


def _optional_pose(v: Any) -> tuple[float, ...] | None:
    return None if v is None else _pose(v)


def _count(v: Any) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v <= 1_000_000:
        raise ValueError(f"{v!r} is not a count 0..1000000")
    return v


def _flag(v: Any) -> bool:
    if not isinstance(v, bool):
        raise ValueError(f"{v!r} is not true/false")
    return v


def _text(v: Any) -> str:
    if not isinstance(v, str) or len(v) > 64:
        raise ValueError(f"{v!r} is not a short string")
    return v


def _camera(v: Any) -> str:
    if v not in CAMERAS:
        raise ValueError(f"{v!r} is not a camera ({', '.join(CAMERAS)})")
    return v


@dataclass(frozen=True)
class Served:
    """One method of the twin a client may call: the argument checkers, in order."""

    args: tuple = ()
    returns: str = "json"  # "json" | "image" | "slots" | "counter"


#: Everything a client can ask of a served twin (what the simulators, the in-process devices over a served
#: twin, the simulated operator and the restart tests call).
SERVED: dict[str, Served] = {
    "feeder_action": Served((_text, _count, _count)),
    "robot_at": Served((_pose,)),
    "robot_gripper": Served((_flag, _optional_pose)),
    "render": Served((_camera,), "image"),
    "io_inputs": Served(),
    "conservation": Served(),
    "time_scale": Served(),
    "pallet_contents": Served(returns="slots"),
    "where": Served(returns="counter"),
    "motions": Served(),
    "exchange_pallet": Served(),
    "add_to_hopper": Served((_count,)),
    "last_release": Served(),
    "drop_held": Served((_text,)),  # a fault plan's dropped washer (the robot simulator)
}


# --------------------------------------------------------------------------------------------- the files


def _peer_uid(sock: socket.socket) -> int:
    creds = sock.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED, struct.calcsize("3i"))
    return struct.unpack("3i", creds)[1]


def _trusted_uid(uid: int) -> bool:
    return uid in (os.getuid(), 0)


@dataclass(frozen=True)
class _Created:
    path: str
    dev: int
    ino: int


def _remove_if_ours(created: _Created) -> None:
    """Unlink ``created.path`` only while it is still the socket this run made."""
    with contextlib.suppress(FileNotFoundError):
        st = os.lstat(created.path)
        if (st.st_dev, st.st_ino) == (created.dev, created.ino) and stat.S_ISSOCK(st.st_mode):
            os.unlink(created.path)


def refuse_existing(address: str) -> None:
    """Raise :class:`TwinLinkError` if ``address`` exists: this run did not create it, so it is not replaced
    or removed (a socket left by a killed twin is the user's to remove)."""
    if os.path.lexists(address):
        kind = "a socket" if stat.S_ISSOCK(os.lstat(address).st_mode) else "not a socket"
        raise TwinLinkError(
            f"{address} exists ({kind}) and was not created by this run: refusing to replace it "
            f"(if a killed twin left it behind, remove it yourself)"
        )


# ---------------------------------------------------------------------------------------------- the server


class _Handler(socketserver.StreamRequestHandler):
    server: _TwinServer

    def handle(self) -> None:
        if not _trusted_uid(_peer_uid(self.request)):
            return  # another user: closed without a word
        while True:
            line = self.rfile.readline(MAX_REQUEST_BYTES + 1)
            if not line:
                return
            if len(line) > MAX_REQUEST_BYTES:
                self._reply({"ok": False, "error": "request too long"})
                return
            header, payload = self.server.answer(line)
            self._reply(header, payload)

    def _reply(self, header: dict, payload: bytes = b"") -> None:
        self.wfile.write(json.dumps(header).encode() + b"\n" + payload)
        self.wfile.flush()


class _TwinServer(socketserver.ThreadingMixIn, socketserver.UnixStreamServer):
    daemon_threads = True

    def __init__(self, twin: Any, address: str) -> None:
        self.twin = twin
        old_umask = os.umask(0o177)  # the socket is created 0600
        try:
            super().__init__(address, _Handler)
        finally:
            os.umask(old_umask)
        st = os.lstat(address)
        self.created = _Created(address, st.st_dev, st.st_ino)

    def answer(self, line: bytes) -> tuple[dict, bytes]:
        try:
            req = json.loads(line)
            if not isinstance(req, dict) or not isinstance(req.get("method"), str):
                raise ValueError('a request is {"method": NAME, "args": [...]}')
            name, args = req["method"], req.get("args", [])
            served = SERVED.get(name)
            if served is None:
                raise ValueError(f"{name!r} is not served (served: {', '.join(SERVED)})")
            if not isinstance(args, list) or len(args) > len(served.args):
                raise ValueError(f"{name}: at most {len(served.args)} arguments")
            checked = [check(a) for check, a in zip(served.args, args, strict=False)]
        except ValueError as exc:
            return {"ok": False, "error": str(exc), "kind": "argument"}, b""
        try:
            result = getattr(self.twin, name)(*checked)
        except ValueError as exc:
            return {"ok": False, "error": str(exc), "kind": "argument"}, b""
        except Exception as exc:  # noqa: BLE001 - the client gets the error; the server keeps serving
            return {"ok": False, "error": f"{type(exc).__name__}: {exc}", "kind": "twin"}, b""
        return _encode(served.returns, result)


def _encode(returns: str, result: Any) -> tuple[dict, bytes]:
    if returns == "image":
        image = np.ascontiguousarray(result)
        return {
            "ok": True,
            "dtype": image.dtype.str,
            "shape": list(image.shape),
            "bytes": image.nbytes,
        }, image.tobytes()
    if returns == "slots":
        return {"ok": True, "result": [[list(k), v] for k, v in result.items()]}, b""
    return {"ok": True, "result": dict(result) if returns == "counter" else result}, b""


@dataclass
class TwinServer:
    """A twin being served; :func:`stop_twin` ends it."""

    server: _TwinServer
    thread: threading.Thread

    @property
    def address(self) -> str:
        return self.server.created.path


def serve_twin(twin: Any, address: str) -> TwinServer:
    """Serve ``twin`` on a new Unix socket at ``address`` from a daemon thread. ``address`` must not exist."""
    refuse_existing(address)
    try:
        server = _TwinServer(twin, address)
    except OSError as exc:
        raise TwinLinkError(f"{address}: cannot serve the twin there ({exc.strerror or exc})") from None
    # socketserver's shutdown() waits for the serving loop's next poll: 0.5 s by default, a tenth here
    thread = threading.Thread(
        target=server.serve_forever,
        kwargs={"poll_interval": SHUTDOWN_POLL_S},
        name="twin-server",
        daemon=True,
    )
    thread.start()
    return TwinServer(server, thread)


def stop_twin(served: TwinServer, address: str | None = None) -> None:
    """Stop serving and remove the socket, if it is still the one :func:`serve_twin` created."""
    served.server.shutdown()
    served.server.server_close()
    _remove_if_ours(served.server.created)


# ---------------------------------------------------------------------------------------------- the client


def finished(fn, *args) -> Future:
    """``fn(*args)`` called now, as a finished ``Future``: its result, or the exception it raised (raised where
    the result is taken, as the call itself would)."""
    job: Future = Future()
    try:
        job.set_result(fn(*args))
    except Exception as exc:  # noqa: BLE001 - handed to whoever takes the result
        job.set_exception(exc)
    return job


class TwinClient:
    """The twin served at ``address``, called over the link: the methods of :data:`SERVED`. One connection
    per calling thread, made on first use (so a client built before the twin is served fails only when
    used)."""

    def __init__(self, address: str, *, timeout_s: float = 30.0) -> None:
        self.address = address
        self.timeout_s = timeout_s
        self._local = threading.local()

    def _conn(self):
        conn = getattr(self._local, "conn", None)
        if conn is None:
            sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            sock.settimeout(self.timeout_s)
            try:
                sock.connect(self.address)
                if not _trusted_uid(_peer_uid(sock)):
                    raise TwinLinkError(f"{self.address}: served by another user: refusing to use it")
            except BaseException:
                sock.close()
                raise
            conn = (sock, sock.makefile("rb"))
            self._local.conn = conn
        return conn

    def close(self) -> None:
        conn = getattr(self._local, "conn", None)
        if conn is not None:
            self._local.conn = None
            conn[1].close()
            conn[0].close()

    def call(self, method: str, *args: Any) -> Any:
        served = SERVED[method]
        sock, rfile = self._conn()
        try:
            sock.sendall(json.dumps({"method": method, "args": list(args)}).encode() + b"\n")
            header = _reply_header(rfile.readline(MAX_REQUEST_BYTES), self.address)
            if not header.get("ok"):
                error = str(header.get("error", "no error text"))
                raise (ValueError if header.get("kind") == "argument" else TwinCallError)(
                    f"twin {method}: {error}"
                )
            if served.returns == "image":
                return _read_image(header, rfile, self.address)
        except (OSError, EOFError):
            self.close()  # the next call reconnects
            raise
        result = header.get("result")
        if served.returns == "slots":
            return {tuple(k): v for k, v in result}
        if served.returns == "counter":
            return Counter(result)
        return result

    # the served methods, spelled out so a caller sees them
    def feeder_action(self, action: str, reps: int, speed: int) -> None:
        self.call("feeder_action", str(action), int(reps), int(speed))

    def robot_at(self, pose) -> None:
        self.call("robot_at", [float(v) for v in pose])

    def robot_gripper(self, open_: bool, pose=None) -> None:
        self.call("robot_gripper", bool(open_), None if pose is None else [float(v) for v in pose])

    def render(self, camera: str) -> np.ndarray:
        return self.call("render", camera)

    def render_job(self, camera: str) -> Future:
        """:meth:`render` as a finished ``Future`` (the served twin's frame comes over the link now), as an
        in-process twin's ``render_job`` gives it."""
        return finished(self.render, camera)

    def io_inputs(self) -> dict:
        return self.call("io_inputs")

    def conservation(self) -> dict:
        return self.call("conservation")

    def time_scale(self) -> float:
        return float(self.call("time_scale"))

    def pallet_contents(self) -> dict:
        return self.call("pallet_contents")

    def where(self) -> Counter:
        return self.call("where")

    def motions(self) -> int:
        return self.call("motions")

    def exchange_pallet(self) -> None:
        self.call("exchange_pallet")

    def add_to_hopper(self, n: int) -> None:
        self.call("add_to_hopper", int(n))

    def last_release(self) -> str | None:
        return self.call("last_release")

    def drop_held(self, why: str) -> bool:
        return bool(self.call("drop_held", str(why)[:64]))


def _reply_header(line: bytes, address: str) -> dict:
    if not line:
        raise EOFError(f"twin at {address} closed the link")
    try:
        header = json.loads(line)
    except ValueError:
        raise TwinLinkError(f"twin at {address}: a reply that is not JSON") from None
    if not isinstance(header, dict):
        raise TwinLinkError(f"twin at {address}: a reply that is not a JSON object")
    return header


def _read_image(header: dict, rfile, address: str) -> np.ndarray:
    try:
        dtype = np.dtype(header["dtype"])
        shape = tuple(int(n) for n in header["shape"])
        n = int(header["bytes"])
    except (KeyError, TypeError, ValueError):
        raise TwinLinkError(f"twin at {address}: an image reply without dtype, shape and bytes") from None
    if dtype.kind not in "uif" or not 0 <= n <= MAX_IMAGE_BYTES or n != math.prod(shape) * dtype.itemsize:
        raise TwinLinkError(f"twin at {address}: an image reply of {n} bytes that does not match {shape}")
    data = rfile.read(n)
    if len(data) != n:
        raise EOFError(f"twin at {address} closed the link inside an image")
    return np.frombuffer(data, dtype=dtype).reshape(shape).copy()


def connect_twin(address: str) -> TwinClient:
    """The twin served at ``address`` (connects now, so a missing twin is an ``OSError`` here)."""
    client = TwinClient(address)
    client._conn()
    return client
