"""The robot controller as an interpreter: runs ``adapters/vplus/cellserver.V2`` (parsed by
``sim_adapters.vplus_lang``, unmodified) on a simulated SmartController whose semantics are the rows of
``sim_adapters.vplus_model.CONTROLLER_MODEL``, so the program itself is the TCP server the adapter talks to.

One V+ task runs in a thread of its own: statements execute one after the other; READ, BREAK, WAIT.EVENT and a
motion waiting for the previous one wait on the TCP device (``selectors`` over real sockets on 127.0.0.1) and the
robot model. Robot errors (E-stop, power off, range) are delivered to the task at statement boundaries and in
waits and call the program's ``REACTE`` routine; an error with no reaction armed stops the task (its clients
then get silence).

Motion reuses the robot simulator's model: the 6-vector pose interpolated linearly over the duration of
``sim_adapters.timing`` (program speed x monitor speed), scaled by ``time_scale`` (0: instant), and the same
twin calls (``robot_at`` after each completed motion, ``robot_gripper`` when the valve signals change).

:class:`VPlusVM` has the knobs and counters of ``sim_adapters.vplus_sim.VPlusSim`` that make sense for a
controller (E-stop, power, program state, the monitor speed, a dropped or unanswered reply, request counters),
so the adapter tests run against both. As a process::

    python -m sim_adapters.vplus_vm --port 1234 [--program PATH] [--time-scale 1] [--twin ADDRESS]

prints one ready line like the simulator's (``{"ready": true, "port": ..., "control_port": ..., ...}``).
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import contextlib
import json
import math
import re
import selectors
import signal
import socket
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import structlog

from sim_adapters import timing
from sim_adapters import vplus_model as model
from sim_adapters.control_channel import (
    TOKEN_FIELD,
    add_token_file_argument,
    new_token,
    remove_token_file,
    start_control_server,
    write_token_file,
)
from sim_adapters.twin_link import connect_twin
from sim_adapters.vplus_arm import DEFAULT_HOME_POSE, HOME_JOINTS_DEG, ReachBox, Vec6, compose_tool
from sim_adapters.vplus_lang import Module, Node, Program, parse_module
from vision.calibration import matrix_to_zyz, zyz_to_matrix

__all__ = ["DEFAULT_PROGRAM", "Loc", "PPoint", "VPlusError", "VPlusVM", "main"]

HOST = "127.0.0.1"
DEFAULT_PROGRAM = Path(__file__).resolve().parents[1] / "adapters" / "vplus" / "cellserver.V2"
STRING_MAX = 128
TRUE, FALSE = -1.0, 0.0
_POLL_S = 0.05  # longest a wait sleeps without looking at knobs, motion end and the network


@dataclass(frozen=True)
class Loc:
    """A transformation (x, y, z mm, yaw, pitch, roll deg)."""

    v: Vec6


@dataclass(frozen=True)
class PPoint:
    """A precision point (joint values, deg)."""

    v: Vec6


NULL = Loc((0.0, 0.0, 0.0, 0.0, 0.0, 0.0))


def _is_null(t: Loc) -> bool:
    return all(abs(a) < 1e-12 for a in t.v)


def compound(a: Loc, b: Loc) -> Loc:
    """``a:b`` (b in the frame of a)."""
    return Loc(compose_tool(a.v, b.v))


def inverse(t: Loc) -> Loc:
    r = zyz_to_matrix(*t.v[3:])
    p = -(r.T @ np.array(t.v[:3]))
    ang = matrix_to_zyz(r.T)
    return Loc((float(p[0]), float(p[1]), float(p[2]), *(float(a) for a in ang)))  # type: ignore[arg-type]


class VPlusError(Exception):
    """A V+ error (code of ``vplus_model.ERRORS``); ``line`` is where it happened."""

    def __init__(self, code: int, line: int = 0, detail: str = "") -> None:
        text = model.ERRORS.get(code, f"*error {code}*")
        super().__init__(f"line {line}: {code} {text}{' ' + detail if detail else ''}")
        self.code, self.line = code, line


class _Return(Exception):
    pass


class _ReturnE(Exception):
    pass


class _Shutdown(Exception):
    pass


class TaskStopped(Exception):
    """The V+ task stopped (an error with no reaction armed, or the program ended)."""


# --------------------------------------------------------------------------------------------- the robot


@dataclass
class _Segment:
    kind: str  # "pose" | "joints"
    start: Vec6
    target: Vec6
    t0: float
    duration_s: float


class RobotModel:
    """The arm and its controller state (power, E-stop, mode, speeds, tool, signals), time-based."""

    def __init__(
        self,
        *,
        time_scale: float,
        twin: Any,
        reach: ReachBox,
        v_mm_s: float,
        v_deg_s: float,
        home_pose: Vec6,
        initial_tool: Loc,
        log: Any,
    ) -> None:
        self.time_scale, self.twin, self.reach = time_scale, twin, reach
        self.v_mm_s, self.v_deg_s = v_mm_s, v_deg_s
        self.flange: Vec6 = home_pose
        self.joints: Vec6 = HOME_JOINTS_DEG
        self.tool = initial_tool
        self.seg: _Segment | None = None
        self.state2_latch = model.STATE2["idle"]
        self.program_speed = 100.0
        self.next_speed: float | None = None
        self.monitor_speed = 100.0
        self.power_on, self.estop, self.mode = True, False, "auto"
        self.attached = False
        self.signals: dict[int, bool] = {}
        self.inputs: dict[int, bool] = {}
        self.gripper_open: bool | None = None
        self.errors: collections.deque[int] = collections.deque()  # robot errors for the attached task
        self.stops: list[Vec6] = []  # where BRAKE or a fault stopped a motion
        self._log = log

    # -- state ----------------------------------------------------------------------------------------
    def now(self) -> float:
        return time.monotonic()

    def _interp(self, seg: _Segment, t: float) -> Vec6:
        frac = 1.0 if seg.duration_s <= 0 else min(1.0, max(0.0, (t - seg.t0) / seg.duration_s))
        return tuple(a + (b - a) * frac for a, b in zip(seg.start, seg.target, strict=True))  # type: ignore[return-value]

    def tick(self) -> None:
        seg = self.seg
        if seg is not None and self.now() >= seg.t0 + seg.duration_s:
            self._set(seg, seg.target)
            self.seg = None
            self._twin("robot_at", self.flange)

    def _set(self, seg: _Segment, value: Vec6) -> None:
        if seg.kind == "pose":
            self.flange = value
        else:
            self.joints = value

    @property
    def moving(self) -> bool:
        self.tick()
        return self.seg is not None

    def current_flange(self) -> Vec6:
        seg = self.seg
        if seg is not None and seg.kind == "pose":
            return self._interp(seg, self.now())
        return self.flange

    def current_joints(self) -> Vec6:
        seg = self.seg
        if seg is not None and seg.kind == "joints":
            return self._interp(seg, self.now())
        return self.joints

    def here(self) -> Loc:
        flange = Loc(self.current_flange())
        return flange if _is_null(self.tool) else compound(flange, self.tool)

    def state1(self) -> int:
        if not self.power_on:
            return model.STATE1["power_off"]
        return model.STATE1["manual" if self.mode == "manual" else "program_control"]

    def state2(self) -> int:
        return model.STATE2["moving"] if self.moving else self.state2_latch

    def inrange(self, target: Loc | PPoint) -> int:
        if isinstance(target, PPoint):
            return 0
        return 0 if self.reach.contains(self._flange_of(target)) else 1

    def _flange_of(self, target: Loc) -> Vec6:
        return target.v if _is_null(self.tool) else compound(target, inverse(self.tool)).v

    # -- motion ---------------------------------------------------------------------------------------
    def start(self, target: Loc | PPoint, line: int) -> None:
        """Start a motion (the caller has waited for the previous one)."""
        if not self.attached:
            raise VPlusError(model.E_NOT_ATTACHED, line)
        if not self.power_on:
            raise VPlusError(model.E_POWER_OFF, line)
        if self.inrange(target) != 0:
            raise VPlusError(model.E_RANGE, line)
        speed = self.next_speed if self.next_speed is not None else self.program_speed
        self.next_speed = None
        speed_pct = max(speed * self.monitor_speed / 100.0, 0.01)
        if isinstance(target, PPoint):
            start, goal, kind = self.joints, target.v, "joints"
            model_s = timing.robot_joint_motion_s(start, goal, speed_pct, v_deg_s=self.v_deg_s)
        else:
            start, goal, kind = self.flange, self._flange_of(target), "pose"
            model_s = timing.robot_motion_s(start, goal, speed_pct, v_mm_s=self.v_mm_s, v_deg_s=self.v_deg_s)
        self.state2_latch = model.STATE2["idle"]
        self.seg = _Segment(kind, start, goal, self.now(), model_s * self.time_scale)
        self.tick()

    def brake(self) -> None:
        seg = self.seg
        if seg is None:
            return
        self._set(seg, self._interp(seg, self.now()))
        self.seg = None
        self.stops.append(self.flange)
        self._log.info("vplus_vm_brake", pose=self.flange)

    def _interrupt(self) -> None:
        seg = self.seg
        if seg is not None:
            self._set(seg, self._interp(seg, self.now()))
            self.seg = None
            self.stops.append(self.flange)
            self.state2_latch = model.STATE2["estop"]

    def set_estop(self, on: bool) -> None:
        self.tick()
        self.estop = on
        if on:
            self.power_on = False
            self._interrupt()
            self.state2_latch = model.STATE2["estop"]
            if self.attached:
                self.errors.append(model.E_ESTOP)

    def set_power(self, on: bool) -> None:
        if on and self.estop:
            raise ValueError("cannot enable high power while the E-stop is pressed")
        self.tick()
        was = self.power_on
        self.power_on = on
        if was and not on:
            self._interrupt()
            if self.attached:
                self.errors.append(model.E_POWER_OFF)

    def signal(self, n: int) -> None:
        self.signals[abs(n)] = n > 0

    def gripper_changed(self, sig_open: int, sig_close: int) -> bool:
        o, c = self.signals.get(sig_open, False), self.signals.get(sig_close, False)
        if o == c:
            return False
        if self.gripper_open is not o:
            self.gripper_open = o
            self._twin("robot_gripper", o, self.current_flange())
            return True
        return False

    def sig(self, n: int) -> bool:
        k = abs(n)
        on = self.inputs.get(k, False) if 1001 <= k <= 1012 else self.signals.get(k, False)
        return on if n > 0 else not on

    def _twin(self, method: str, *args: Any) -> None:
        if self.twin is None:
            return
        try:
            getattr(self.twin, method)(*args)
        except Exception as exc:  # the twin must never take the controller down
            self._log.error("vplus_vm_twin_failed", method=method, error=repr(exc))


# ------------------------------------------------------------------------------------------ the network


@dataclass
class _Client:
    sock: socket.socket
    peer: str
    lines: dict[str, str]  # request id -> skill (for the counters and the reply knobs)
    pending: bytes = b""


class _Lun:
    def __init__(self) -> None:
        self.iostat = 1
        self.server: socket.socket | None = None
        self.clients: dict[int, _Client] = {}
        self.events: collections.deque[tuple[int, int, str]] = collections.deque()
        self.max_clients = 1


class TcpDevice:
    """The controller's TCP device: LUNs with a server socket each, client handles, READ events."""

    def __init__(self, port: int, vm: VPlusVM) -> None:
        self.port = port  # the host port the program's /LOCAL_PORT maps to (0: a free one)
        self.bound_port: int | None = None
        self.vm = vm
        self.luns: dict[int, _Lun] = {}
        self.sel = selectors.DefaultSelector()
        self._next_handle = 1
        self.wake_r, self.wake_w = socket.socketpair()
        self.wake_r.setblocking(False)
        self.sel.register(self.wake_r, selectors.EVENT_READ, ("wake", None, None))
        self.silent = False  # the program-state knob "silent": connections accepted, nothing delivered
        self.listening = True

    def attach(self) -> int:
        lun = 20 + len(self.luns)
        while lun in self.luns:
            lun += 1
        self.luns[lun] = _Lun()
        return lun

    def _lun(self, lun: int, line: int) -> _Lun:
        if lun not in self.luns:
            raise VPlusError(model.E_INVALID, line, f"LUN {lun} is not attached")
        return self.luns[lun]

    def fopen(self, lun: int, spec: str, line: int) -> None:
        dev = self._lun(lun, line)
        opts = dict(re.findall(r"/([A-Z_]+)\s+(\S+)", spec.upper()))
        try:
            dev.max_clients = int(float(opts.get("CLIENTS", "1")))
            int(float(opts["LOCAL_PORT"]))
        except (KeyError, ValueError):
            dev.iostat = model.E_INVALID
            return
        srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            srv.bind((HOST, self.bound_port or self.port))
        except OSError:
            srv.close()
            dev.iostat = model.E_INVALID
            return
        srv.listen(16)
        srv.setblocking(False)
        self.bound_port = srv.getsockname()[1]
        dev.server = srv
        if self.listening:
            self.sel.register(srv, selectors.EVENT_READ, ("accept", lun, None))
        dev.iostat = 1
        self.vm._opened.set()

    def fclose(self, lun: int) -> None:
        dev = self.luns.get(lun)
        if dev is None:
            return
        for h in list(dev.clients):
            self._close(dev, h)
        if dev.server is not None:
            with contextlib.suppress(KeyError, ValueError):
                self.sel.unregister(dev.server)
            dev.server.close()
            dev.server = None
        dev.events.clear()
        dev.iostat = 1

    def detach(self, lun: int) -> None:
        self.fclose(lun)
        self.luns.pop(lun, None)

    def _close(self, dev: _Lun, handle: int) -> None:
        c = dev.clients.pop(handle, None)
        if c is None:
            return
        with contextlib.suppress(KeyError, ValueError):
            self.sel.unregister(c.sock)
        with contextlib.suppress(OSError):
            c.sock.close()

    def fcmnd(self, lun: int, code: int, data: str, line: int) -> None:
        dev = self._lun(lun, line)
        handle = int.from_bytes(data.encode("latin-1")[:2], "big", signed=True) if len(data) >= 2 else -1
        if code == 600:
            self._close(dev, handle)
            dev.iostat = 1
        elif code == 611 and self.vm.peer_fcmnd and handle in dev.clients:
            # as d2e7f4b assumed: the reply is the next event READ returns
            dev.events.appendleft((model.IOSTAT["data"], handle, dev.clients[handle].peer))
            dev.iostat = 1
        else:
            dev.iostat = model.E_INVALID

    def write(self, lun: int, handle: int, text: str, record_end: bool, line: int) -> None:
        dev = self._lun(lun, line)
        c = dev.clients.get(handle)
        if c is None:
            dev.iostat = model.E_NET_CLOSED
            return
        req_id = text.split(":", 1)[0]
        skill = c.lines.pop(req_id, None)
        status = text.split(":", 2)[1] if text.count(":") >= 2 else ""
        if skill is not None and status in ("done", "state"):
            self.vm.executed[skill] += 1
        if req_id in self.vm._silenced:
            self.vm._silenced.discard(req_id)
            dev.iostat = 1
            return
        try:
            c.sock.sendall(text.encode("latin-1") + (b"\r\n" if record_end else b""))
            dev.iostat = 1
        except OSError:
            dev.iostat = model.E_NET_CLOSED

    def poll(self, timeout_s: float) -> None:
        for key, _ in self.sel.select(timeout_s):
            what, lun, handle = key.data
            if what == "wake":
                with contextlib.suppress(BlockingIOError):
                    self.wake_r.recv(4096)
                continue
            dev = self.luns.get(lun)
            if dev is None:
                continue
            if what == "accept":
                self._accept(dev, lun)
            else:
                self._recv(dev, handle)

    def _accept(self, dev: _Lun, lun: int) -> None:
        try:
            sock, addr = dev.server.accept()  # type: ignore[union-attr]
        except (BlockingIOError, OSError):
            return
        if len(dev.clients) >= dev.max_clients:
            sock.close()  # /CLIENTS reached
            return
        sock.setblocking(False)
        handle = self._next_handle
        self._next_handle += 1
        dev.clients[handle] = _Client(sock, addr[0], {})
        self.sel.register(sock, selectors.EVENT_READ, ("recv", lun, handle))
        if not self.silent:
            dev.events.append((model.IOSTAT["new_client"], handle, ""))

    def _recv(self, dev: _Lun, handle: int) -> None:
        c = dev.clients.get(handle)
        if c is None:
            return
        try:
            data = c.sock.recv(4096)
        except BlockingIOError:
            return
        except OSError:
            self._drop(dev, handle)
            dev.events.append((model.E_NET_CLOSED, handle, ""))
            return
        if not data:
            with contextlib.suppress(KeyError, ValueError):
                self.sel.unregister(c.sock)
            if not self.silent:
                dev.events.append((model.IOSTAT["closed"], handle, ""))
            return
        if self.silent:
            return
        drop = self._note_requests(c, data)
        text = data.decode("latin-1")
        for i in range(0, len(text), STRING_MAX):
            dev.events.append((model.IOSTAT["data"], handle, text[i : i + STRING_MAX]))
        if drop:
            self._drop(dev, handle)
            dev.events.append((model.IOSTAT["closed"], handle, ""))

    def _drop(self, dev: _Lun, handle: int) -> None:
        c = dev.clients.get(handle)
        if c is not None:
            with contextlib.suppress(KeyError, ValueError):
                self.sel.unregister(c.sock)
            with contextlib.suppress(OSError):
                c.sock.close()

    def _note_requests(self, c: _Client, data: bytes) -> bool:
        """Counters and the reply knobs: every complete request line of this chunk. True: drop the connection."""
        buf = c.pending + data
        *lines, c.pending = buf.split(b"\n")
        drop = False
        for raw in lines:
            line = raw.rstrip(b"\r").decode("latin-1")
            if not line:
                continue
            parts = line.split(":")
            skill = parts[1] if len(parts) > 1 else ""
            self.vm.received.append(line)
            self.vm.received_skills[skill] += 1
            c.lines[parts[0]] = skill
            if skill in self.vm._silence_next:
                self.vm._silence_next.discard(skill)
                self.vm._silenced.add(parts[0])
            if skill in self.vm._drop_next:
                self.vm._drop_next.discard(skill)
                drop = True
        return drop

    def take_event(self, lun: int, line: int) -> tuple[int, int, str] | None:
        dev = self._lun(lun, line)
        return dev.events.popleft() if dev.events else None

    def set_listening(self, on: bool) -> None:
        """Off: the server socket is closed (a connect is refused); on: bound again on the same port."""
        self.listening = on
        for lun, dev in self.luns.items():
            if on and dev.server is None and self.bound_port is not None:
                srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
                srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                srv.bind((HOST, self.bound_port))
                srv.listen(16)
                srv.setblocking(False)
                dev.server = srv
                self.sel.register(srv, selectors.EVENT_READ, ("accept", lun, None))
            elif not on and dev.server is not None:
                with contextlib.suppress(KeyError, ValueError):
                    self.sel.unregister(dev.server)
                dev.server.close()
                dev.server = None

    def drop_all(self) -> None:
        for dev in self.luns.values():
            for h in list(dev.clients):
                self._drop(dev, h)
                dev.events.append((model.IOSTAT["closed"], h, ""))

    def close(self) -> None:
        for lun in list(self.luns):
            self.detach(lun)
        self.sel.close()
        self.wake_r.close()
        self.wake_w.close()


# -------------------------------------------------------------------------------------- the interpreter


class _Cell:
    __slots__ = ("value",)

    def __init__(self, value: Any = None) -> None:
        self.value = value


class _Array:
    __slots__ = ("values",)

    def __init__(self) -> None:
        self.values: dict[int, Any] = {}


def _truth(v: Any) -> bool:
    if isinstance(v, str | Loc | PPoint):
        raise VPlusError(model.E_INVALID, 0, "a logical value must be a number")
    return v != 0


def _b(x: bool) -> float:
    return TRUE if x else FALSE


_NUM_PREFIX = re.compile(r"^\s*[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?")


class Task:
    """One V+ task running a module's main program."""

    def __init__(self, module: Module, vm: VPlusVM) -> None:
        self.module, self.vm = module, vm
        self.globals: dict[str, Any] = {}
        self.frames: list[dict[str, Any]] = []
        self.reacte: str | None = None
        self.in_trap = False
        self.last_error = 0
        self.line = 0

    # -- variables ------------------------------------------------------------------------------------
    def _find(self, key: str, create: bool) -> Any:
        frame = self.frames[-1]
        if key in frame:
            return frame[key]
        if key in self.globals:
            return self.globals[key]
        if not create:
            return None
        holder = _Array() if key.endswith("[]") else _Cell()
        self.globals[key] = holder
        return holder

    def ref(self, e: tuple) -> Any:
        if e[0] == "var":
            return self._find(e[1], True)
        if e[0] == "arr":
            return self._find(e[1] + "[]", True)
        raise VPlusError(model.E_INVALID, self.line, "not a variable")

    def assign(self, target: tuple, value: Any) -> None:
        name = target[1]
        self._typecheck(name, value)
        if target[0] == "var":
            self._find(name, True).value = value
        elif target[0] == "idx":
            arr = self._find(name + "[]", True)
            arr.values[int(self.eval(target[2]))] = value
        else:
            raise VPlusError(model.E_INVALID, self.line, "cannot assign an array")

    def _typecheck(self, name: str, value: Any) -> None:
        if name.startswith("$"):
            if not isinstance(value, str):
                raise VPlusError(model.E_INVALID, self.line, f"{name} takes a string")
            if len(value) > STRING_MAX:
                raise VPlusError(model.E_STRING, self.line)
        elif name.startswith("#"):
            if not isinstance(value, PPoint):
                raise VPlusError(model.E_INVALID, self.line, f"{name} takes a precision point")
        elif isinstance(value, str | PPoint):
            raise VPlusError(model.E_INVALID, self.line, f"{name} takes a number or a transformation")

    # -- expressions ----------------------------------------------------------------------------------
    def eval(self, e: tuple) -> Any:
        kind = e[0]
        if kind == "num" or kind == "str":
            return e[1]
        if kind == "var":
            holder = self._find(e[1], False)
            if holder is None or holder.value is None:
                raise VPlusError(model.E_UNDEFINED, self.line, e[1])
            return holder.value
        if kind == "idx":
            arr = self._find(e[1] + "[]", False)
            i = int(self.eval(e[2]))
            if arr is None or i not in arr.values:
                raise VPlusError(model.E_UNDEFINED, self.line, f"{e[1]}[{i}]")
            return arr.values[i]
        if kind == "bin":
            return self._binary(e[1], e[2], e[3])
        if kind == "un":
            v = self.eval(e[2])
            if e[1] == "NOT":
                return _b(not _truth(v))
            if not isinstance(v, float):
                raise VPlusError(model.E_INVALID, self.line, "unary minus of a non-number")
            return -v
        if kind == "call":
            return self._call_fn(e[1], e[2])
        if kind == "null":
            return NULL
        raise VPlusError(model.E_INVALID, self.line, f"{kind} is not a value here")

    def _binary(self, op: str, ea: tuple, eb: tuple) -> Any:
        if op == "AND":
            return _b(_truth(self.eval(ea)) and _truth(self.eval(eb)))
        if op == "OR":
            return _b(_truth(self.eval(ea)) or _truth(self.eval(eb)))
        a, b = self.eval(ea), self.eval(eb)
        if op == ":":
            if not (isinstance(a, Loc) and isinstance(b, Loc)):
                raise VPlusError(model.E_INVALID, self.line, "':' joins two transformations")
            return compound(a, b)
        if isinstance(a, str) or isinstance(b, str):
            if not (isinstance(a, str) and isinstance(b, str)):
                raise VPlusError(model.E_INVALID, self.line, f"string {op} number")
            if op == "+":
                if len(a) + len(b) > STRING_MAX:
                    raise VPlusError(model.E_STRING, self.line)
                return a + b
            cmp = {"==": a == b, "<>": a != b, "<": a < b, ">": a > b, "<=": a <= b, ">=": a >= b}
            if op not in cmp:
                raise VPlusError(model.E_INVALID, self.line, f"string {op}")
            return _b(cmp[op])
        if not (isinstance(a, float) and isinstance(b, float)):
            raise VPlusError(model.E_INVALID, self.line, f"{op} needs numbers")
        if op == "+":
            return a + b
        if op == "-":
            return a - b
        if op == "*":
            return a * b
        if op == "/":
            if b == 0:
                raise VPlusError(model.E_INVALID, self.line, "division by zero")
            return a / b
        return _b({"==": a == b, "<>": a != b, "<": a < b, ">": a > b, "<=": a <= b, ">=": a >= b}[op])

    def _num(self, e: tuple) -> float:
        v = self.eval(e)
        if not isinstance(v, float):
            raise VPlusError(model.E_INVALID, self.line, "a number is needed")
        return v

    def _str(self, e: tuple) -> str:
        v = self.eval(e)
        if not isinstance(v, str):
            raise VPlusError(model.E_INVALID, self.line, "a string is needed")
        return v

    def _call_fn(self, name: str, args: list[tuple]) -> Any:
        robot, dev = self.vm.robot, self.vm.device
        if name == "TIMER":
            return float(time.monotonic() - self.vm.t_boot)
        if name == "IOSTAT":
            lun = int(self._num(args[0]))
            return float(dev.luns[lun].iostat) if lun in dev.luns else float(model.E_INVALID)
        if name == "$ERROR":
            return model.ERRORS.get(int(self._num(args[0])), f"*error {int(self._num(args[0]))}*")
        if name == "ERROR":
            return float(self.last_error)
        if name == "SWITCH":
            if args[0][1] != "POWER":
                raise VPlusError(model.E_INVALID, self.line, f"switch {args[0][1]}")
            return _b(robot.power_on)
        if name == "STATE":
            n = int(self._num(args[0]))
            if n == 1:
                return float(robot.state1())
            if n == 2:
                return float(robot.state2())
            raise VPlusError(model.E_INVALID, self.line, f"STATE({n}) is outside the model")
        if name == "INRANGE":
            v = self.eval(args[0])
            if not isinstance(v, Loc | PPoint):
                raise VPlusError(model.E_INVALID, self.line, "INRANGE of a non-location")
            return float(robot.inrange(v))
        if name == "$ENCODE":
            return self._encode(args)
        if name == "$INTB":
            return int(self._num(args[0])).to_bytes(2, "big", signed=True).decode("latin-1")
        if name == "$CHR":
            return chr(int(self._num(args[0])))
        if name == "LEN":
            return float(len(self._str(args[0])))
        if name == "POS":
            s, t, start = self._str(args[0]), self._str(args[1]), int(self._num(args[2]))
            return float(s.find(t, max(start, 1) - 1) + 1)
        if name == "$MID":
            s, start, n = self._str(args[0]), int(self._num(args[1])), int(self._num(args[2]))
            return s[max(start, 1) - 1 : max(start, 1) - 1 + max(n, 0)]
        if name == "$DECODE":
            holder = self.ref(args[0])
            s, delims, mode = holder.value, self._str(args[1]), int(self._num(args[2]))
            if not isinstance(s, str):
                raise VPlusError(model.E_UNDEFINED, self.line, "$DECODE of an undefined string")
            i = 0
            while i < len(s) and ((s[i] in delims) == (mode == 1)):
                i += 1
            holder.value = s[i:]
            return s[:i]
        if name == "VAL":
            m = _NUM_PREFIX.match(self._str(args[0]))
            return float(m.group(0)) if m else 0.0
        if name == "INT":
            return float(math.trunc(self._num(args[0])))
        if name == "ABS":
            return abs(self._num(args[0]))
        if name in ("MAX", "MIN"):
            vals = [self._num(a) for a in args]
            return max(vals) if name == "MAX" else min(vals)
        if name == "TRANS":
            return Loc(tuple(self._num(a) for a in args))  # type: ignore[arg-type]
        if name == "#PPOINT":
            return PPoint(tuple(self._num(a) for a in args))  # type: ignore[arg-type]
        if name == "SIG":
            return _b(robot.sig(int(self._num(args[0]))))
        if name == "SPEED":
            n = int(self._num(args[0]))
            return float(robot.monitor_speed if n == 1 else robot.program_speed)
        raise VPlusError(model.E_INVALID, self.line, f"function {name}")  # pragma: no cover

    def _encode(self, args: list[tuple]) -> str:
        out, fmt = [], "I0"
        for a in args:
            if a[0] == "fmt":
                fmt = a[1]
                continue
            v = self.eval(a)
            if isinstance(v, str):
                out.append(v)
            elif fmt.startswith("F"):
                decimals = int(fmt.split(".")[1]) if "." in fmt else 0
                out.append(f"{v:.{decimals}f}")
            else:
                out.append(f"{int(round(v))}")
        text = "".join(out)
        if len(text) > STRING_MAX:
            raise VPlusError(model.E_STRING, self.line)
        return text

    # -- statements -----------------------------------------------------------------------------------
    def run(self, name: str) -> None:
        prog = self.module.programs.get(name)
        if prog is None:
            raise TaskStopped(f"no program {name}")
        try:
            self.call(prog, [])
        except VPlusError as exc:
            raise TaskStopped(str(exc)) from None

    def call(self, prog: Program, args: list[tuple]) -> None:
        frame: dict[str, Any] = {}
        for i, (pname, is_arr) in enumerate(prog.params):
            key = pname + "[]" if is_arr else pname
            if i < len(args):
                a = args[i]
                if a[0] in ("var", "arr"):
                    frame[key] = self.ref(a)
                    continue
                frame[key] = _Cell(self.eval(a))
            else:
                frame[key] = _Array() if is_arr else _Cell()
        self.frames.append(frame)
        try:
            self.block(prog.body)
        except _Return:
            pass
        finally:
            self.frames.pop()

    def block(self, body: list[Node]) -> None:
        for node in body:
            self.step(node)

    def step(self, node: Node) -> None:
        self.line = node.line
        if self.vm._knobs or self.vm._stop.is_set():  # the network is read in the waits, knobs at once
            self.vm.service()
        self._deliver_async()
        try:
            self.exec(node)
        except VPlusError as exc:
            if exc.line == 0:
                exc.line = node.line
            self.trap(exc)

    def _deliver_async(self) -> None:
        robot = self.vm.robot
        while robot.errors and not self.in_trap:
            code = robot.errors.popleft()
            self.trap(VPlusError(code, self.line))

    def trap(self, exc: VPlusError) -> None:
        """The error reaction (REACTE): the routine runs as a subroutine; without one the task stops."""
        self.last_error = exc.code
        self.vm.log.info("vplus_vm_error", code=exc.code, line=exc.line, text=str(exc))
        if self.reacte is None or self.in_trap:
            raise TaskStopped(str(exc))
        prog = self.module.programs.get(self.reacte)
        if prog is None:
            raise TaskStopped(f"REACTE program {self.reacte} is not loaded")
        self.reacte = None  # used up: the routine re-arms it
        self.in_trap = True
        try:
            self.call(prog, [])
        except _ReturnE:
            pass
        finally:
            self.in_trap = False

    def exec(self, node: Node) -> None:
        k, a = node.kind, node.args
        if k == "ASSIGN":
            self.assign(a["target"], self.eval(a["value"]))
        elif k == "IF":
            self.block(node.body if _truth(self.eval(a["cond"])) else node.orelse)
        elif k == "WHILE":
            while _truth(self.eval(a["cond"])):
                self.block(node.body)
        elif k == "DO":
            while True:
                self.block(node.body)
                if _truth(self.eval(a["cond"])):
                    break
        elif k == "FOR":
            start, stop, step = self._num(a["start"]), self._num(a["stop"]), self._num(a["step"])
            i = start
            while (step > 0 and i <= stop) or (step < 0 and i >= stop):
                self.assign(a["var"], i)
                self.block(node.body)
                i += step
        elif k == "CASE":
            sel = self.eval(a["sel"])
            for values, body in node.cases:
                if values is None or any(self.eval(v) == sel for v in values):
                    self.block(body)
                    break
        elif k == "CALL":
            prog = self.module.programs.get(a["name"])
            if prog is None:
                raise VPlusError(model.E_INVALID, node.line, f"program {a['name']} is not loaded")
            self.call(prog, a["args"])
        elif k == "RETURN":
            raise _Return
        elif k == "RETURNE":
            raise _ReturnE
        elif k in ("AUTO", "GLOBAL"):
            scope = self.frames[-1] if k == "AUTO" else self.globals
            for name, dim in a["names"]:
                key = name + "[]" if dim is not None else name
                if key not in scope:
                    scope[key] = _Array() if dim is not None else _Cell()
        elif k == "TYPE":
            parts = [v if isinstance(v, str) else f"{v:g}" for v in (self.eval(e) for e in a["items"])]
            self.vm.console.append("".join(parts))
            self.vm.log.info("vplus_vm_type", text="".join(parts))
        elif k == "WAIT.EVENT":
            self.vm.wait(lambda: False, self._num(a["timeout"]) * self.vm.time_scale)
        elif k == "REACTE":
            self.reacte = a["name"]
        else:
            self._device_or_robot(node)

    def _device_or_robot(self, node: Node) -> None:
        k, a = node.kind, node.args
        robot, dev = self.vm.robot, self.vm.device
        if k == "ATTACH":
            if not a["lun"]:
                robot.attached = True
                return
            lun_e = a["lun"][0]
            lun = dev.attach()
            self.assign(lun_e, float(lun))
            return
        if k == "DETACH":
            if not a["lun"]:
                robot.attached = False
                return
            dev.detach(int(self._num(a["lun"][0])))
            return
        if k == "FOPEN":
            spec = "".join(self._str(e) for e in a["items"])
            dev.fopen(int(self._num(a["lun"][0])), spec, node.line)
            return
        if k == "FCLOSE":
            dev.fclose(int(self._num(a["lun"][0])))
            return
        if k == "FCMND":
            data = "".join(self._str(e) for e in a["items"])
            dev.fcmnd(int(self._num(a["lun"][0])), int(self._num(a["lun"][1])), data, node.line)
            return
        if k == "READ":
            self._read(node)
            return
        if k == "WRITE":
            record_end, text = True, []
            for e in a["items"]:
                if e[0] == "fmt":
                    record_end = record_end and e[1] != "S"
                    continue
                v = self.eval(e)
                text.append(v if isinstance(v, str) else f"{v:g}")
            lun, handle = int(self._num(a["lun"][0])), int(self._num(a["lun"][1]))
            dev.write(lun, handle, "".join(text), record_end, node.line)
            return
        if k == "SPEED":
            v = self._num(a["value"])
            if not 0 < v <= 100:
                raise VPlusError(model.E_INVALID, node.line, f"SPEED {v:g}")
            if a["always"]:
                robot.program_speed, robot.next_speed = v, None
            else:
                robot.next_speed = v
            return
        if k == "TOOL":
            v = self.eval(a["value"])
            if not isinstance(v, Loc):
                raise VPlusError(model.E_INVALID, node.line, "TOOL takes a transformation")
            self.vm.wait(lambda: not robot.moving)
            robot.tool = v
            return
        if k == "SIGNAL":
            for e in a["items"]:
                robot.signal(int(self._num(e)))
            robot.gripper_changed(self.vm.sig_open, self.vm.sig_close)
            return
        if k == "HERE":
            name = a["value"][1]
            self.assign(a["value"], PPoint(robot.current_joints()) if name.startswith("#") else robot.here())
            return
        if k == "SET":
            v = self.eval(a["value"])
            if not isinstance(v, Loc | PPoint):
                raise VPlusError(model.E_INVALID, node.line, "SET takes a location")
            self.assign(a["target"], v)
            return
        if k == "DECOMPOSE":
            v = self.eval(a["value"])
            if not isinstance(v, Loc | PPoint):
                raise VPlusError(model.E_INVALID, node.line, "DECOMPOSE takes a location")
            arr = self.ref(a["target"])
            for i, x in enumerate(v.v):
                arr.values[i] = float(x)
            return
        if k in ("MOVE", "MOVES", "APPRO", "DEPART"):
            self.vm.wait(lambda: not robot.moving)  # forward processing: a motion waits for the previous one
            if k == "DEPART":
                target: Loc | PPoint = compound(
                    robot.here(), Loc((0.0, 0.0, -self._num(a["value"]), 0, 0, 0))
                )
            elif k == "APPRO":
                ref = self.eval(a["value"])
                if not isinstance(ref, Loc):
                    raise VPlusError(model.E_INVALID, node.line, "APPRO takes a transformation")
                target = compound(ref, Loc((0.0, 0.0, -self._num(a["dist"]), 0, 0, 0)))
            else:
                target = self.eval(a["value"])
                if not isinstance(target, Loc | PPoint):
                    raise VPlusError(model.E_INVALID, node.line, f"{k} takes a location")
                if k == "MOVES" and isinstance(target, PPoint):
                    raise VPlusError(model.E_INVALID, node.line, "MOVES takes a transformation")
            robot.start(target, node.line)
            self.vm.motions.append((k, target.v))
            return
        if k == "BREAK":
            self.vm.wait(lambda: not robot.moving)
            return
        if k == "BRAKE":
            robot.brake()
            return
        raise VPlusError(model.E_INVALID, node.line, f"{k} is not interpreted")  # pragma: no cover

    def _read(self, node: Node) -> None:
        a = node.args
        lun, mode = int(self._num(a["lun"][0])), int(self._num(a["lun"][2]))
        dev = self.vm.device
        handle_e, var_e = a["lun"][1], a["items"][0]
        got: list[tuple[int, int, str]] = []

        def ready() -> bool:
            ev = dev.take_event(lun, node.line)
            if ev is not None:
                got.append(ev)
            return bool(got)

        try:
            if mode & 1:
                self.vm.service(0.0)
                ready()
            else:
                self.vm.wait(ready, None, interruptible=True)
        except VPlusError as exc:  # a robot error cut the wait short (RETURNE continues after the READ)
            dev.luns[lun].iostat = exc.code
            raise
        if not got:
            dev.luns[lun].iostat = model.E_NO_DATA
            return
        status, handle, data = got[0]
        self.assign(handle_e, float(handle))
        self.assign(var_e, data)
        dev.luns[lun].iostat = status


# -------------------------------------------------------------------------------------------- the VM


class VPlusVM:
    """A SmartController running ``program`` (a ``.V2`` module text or path) as the robot's TCP server."""

    def __init__(
        self,
        port: int = 0,
        *,
        program: str | Path = DEFAULT_PROGRAM,
        main: str = "cellserver",
        time_scale: float = 1.0,
        twin: Any = None,
        reach: ReachBox | None = None,
        v_mm_s: float = timing.ROBOT_V_MM_S,
        v_deg_s: float = timing.ROBOT_V_DEG_S,
        home_pose: Vec6 = DEFAULT_HOME_POSE,
        initial_tool: Vec6 = NULL.v,
        peer_fcmnd: bool = False,
        sig_open: int = 100,
        sig_close: int = 99,
    ) -> None:
        if time_scale < 0:
            raise ValueError(f"time_scale = {time_scale} must be >= 0")
        text = program.read_text() if isinstance(program, Path) else program
        self.module = parse_module(text)  # a statement outside the subset fails here, naming its line
        if main not in self.module.programs:
            raise ValueError(f"the module has no program {main!r}")
        self.main = main
        self.time_scale = time_scale
        self.peer_fcmnd = peer_fcmnd
        self.sig_open, self.sig_close = sig_open, sig_close
        self.log = structlog.get_logger("sim_adapters.vplus_vm").bind(device="vplus_vm")
        self.robot = RobotModel(
            time_scale=time_scale,
            twin=twin,
            reach=reach or ReachBox(),
            v_mm_s=v_mm_s,
            v_deg_s=v_deg_s,
            home_pose=home_pose,
            initial_tool=Loc(initial_tool),
            log=self.log,
        )
        self.device = TcpDevice(port, self)
        self.t_boot = time.monotonic()
        self.console: list[str] = []
        self.motions: list[tuple[str, Vec6]] = []
        self.received: list[str] = []
        self.received_skills: Counter[str] = Counter()
        self.executed: Counter[str] = Counter()
        self.program = "running"
        self.stopped_reason: str | None = None
        self._silence_next: set[str] = set()
        self._silenced: set[str] = set()
        self._drop_next: set[str] = set()
        self._knobs: collections.deque[Callable[[], None]] = collections.deque()
        self._opened = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.task: Task | None = None

    # -- lifecycle ------------------------------------------------------------------------------------
    @property
    def port(self) -> int:
        return self.device.bound_port or self.device.port

    def start_thread(self, ready_timeout_s: float = 5.0) -> None:
        self.task = Task(self.module, self)
        self._thread = threading.Thread(target=self._run, name="vplus-task", daemon=True)
        self._thread.start()
        if not self._opened.wait(ready_timeout_s):
            raise RuntimeError(f"the V+ program did not open its server socket: {self.stopped_reason}")

    async def start(self) -> None:
        await asyncio.to_thread(self.start_thread)

    def stop_thread(self) -> None:
        self._stop.set()
        self._wake()
        if self._thread is not None:
            self._thread.join(5.0)
        self.device.close()

    async def stop(self) -> None:
        await asyncio.to_thread(self.stop_thread)

    def _run(self) -> None:
        assert self.task is not None
        try:
            self.task.run(self.main)
            self.stopped_reason = "the program ended"
        except TaskStopped as exc:
            self.stopped_reason = str(exc)
            self.log.warning("vplus_vm_task_stopped", reason=str(exc))
        except _Shutdown:
            self.stopped_reason = "shut down"
        if not self._stop.is_set():  # a stopped task keeps its LUNs: clients get silence
            self.program = "silent"
            while not self._stop.is_set():
                self.service(_POLL_S)

    # -- waiting --------------------------------------------------------------------------------------
    def _wake(self) -> None:
        with contextlib.suppress(OSError):
            self.device.wake_w.send(b"x")

    def service(self, timeout_s: float = 0.0) -> None:
        """Knobs, the network and the arm, once."""
        if self._stop.is_set():
            raise _Shutdown
        while self._knobs:
            self._knobs.popleft()()
        self.device.poll(timeout_s)
        self.robot.tick()

    def wait(
        self, until: Callable[[], bool], timeout_s: float | None = 0.0, *, interruptible: bool = True
    ) -> None:
        """Wait until ``until()`` or ``timeout_s`` (None: no limit; 0 with no condition: one yield). A robot
        error for the task ends the wait (raised as VPlusError) unless the task is in its error routine."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        task = self.task
        nap = 0.0  # first look without blocking: what is already here needs no wait
        while True:
            self.service(nap)
            if interruptible and task is not None and not task.in_trap and self.robot.errors:
                raise VPlusError(self.robot.errors.popleft(), task.line)
            if until():
                return
            now = time.monotonic()
            if deadline is not None and now >= deadline:
                return
            seg = self.robot.seg
            nap = _POLL_S
            if seg is not None:
                nap = min(nap, max(0.0, seg.t0 + seg.duration_s - now))
            if deadline is not None:
                nap = min(nap, max(0.0, deadline - now))

    # -- knobs (thread-safe: applied by the task thread) ----------------------------------------------
    def _knob(self, fn: Callable[[], None]) -> None:
        if threading.current_thread() is self._thread:
            fn()
            return
        done = threading.Event()
        err: list[BaseException] = []

        def run() -> None:
            try:
                fn()
            except BaseException as exc:  # handed back to the caller's thread
                err.append(exc)
            finally:
                done.set()

        self._knobs.append(run)
        self._wake()
        if self._thread is None or not self._thread.is_alive():
            self._knobs.pop()
            run()
        elif not done.wait(5.0):
            raise RuntimeError("the V+ task did not take the knob")
        if err:
            raise err[0]

    def set_estop(self, on: bool) -> None:
        self._knob(lambda: self.robot.set_estop(on))

    def set_power(self, on: bool) -> None:
        self._knob(lambda: self.robot.set_power(on))

    def set_mode(self, mode: str) -> None:
        if mode not in ("auto", "manual"):
            raise ValueError(f"mode {mode!r} must be auto or manual")
        self._knob(lambda: setattr(self.robot, "mode", mode))

    def set_monitor_speed(self, pct: float) -> None:
        if not 0 < pct <= 100:
            raise ValueError(f"monitor speed {pct} must be in (0, 100]")
        self._knob(lambda: setattr(self.robot, "monitor_speed", float(pct)))

    def set_input(self, n: int, on: bool) -> None:
        self._knob(lambda: self.robot.inputs.__setitem__(n, on))

    async def set_program(self, state: str) -> None:
        """``running`` | ``silent`` | ``refused``: the task's server as the network sees it (clients dropped)."""
        if state not in ("running", "silent", "refused"):
            raise ValueError(f"program state {state!r} must be running, silent or refused")

        def apply() -> None:
            if state != self.program:
                self.device.drop_all()
            self.program = state
            self.device.silent = state == "silent"
            self.device.set_listening(state != "refused")

        await asyncio.to_thread(self._knob, apply)

    def silence_next(self, skill: str) -> None:
        self._knob(lambda: self._silence_next.add(skill))

    def drop_next(self, skill: str) -> None:
        self._knob(lambda: self._drop_next.add(skill))

    # -- what a test reads ----------------------------------------------------------------------------
    @property
    def pose(self) -> Vec6:
        return self.robot.flange

    @property
    def signals(self) -> dict[int, bool]:
        return {n: self.robot.signals.get(n, False) for n in (8, self.sig_close, self.sig_open)}

    @property
    def gripper_open(self) -> bool | None:
        return self.robot.gripper_open

    @property
    def speed_pct(self) -> int:
        return int(round(self.robot.program_speed))

    def current_pose(self) -> Vec6:
        return self.robot.current_flange()

    def count(self, skill: str) -> int:
        return self.executed[skill]

    def global_value(self, name: str) -> Any:
        """A global variable of the running program (None when unset)."""
        holder = self.task.globals.get(name.lower()) if self.task else None
        return None if holder is None else getattr(holder, "value", None)

    def status(self) -> dict:
        r = self.robot
        return {
            "pose": list(r.current_flange()),
            "joints": list(r.current_joints()),
            "moving": r.seg is not None,
            "gripper_open": r.gripper_open,
            "power_on": r.power_on,
            "estop": r.estop,
            "mode": r.mode,
            "monitor_speed": r.monitor_speed,
            "program": self.program,
            "task": "stopped" if self.stopped_reason else "running",
            "stopped_reason": self.stopped_reason,
            "speed_pct": self.speed_pct,
            "stops": [list(p) for p in r.stops],
            "executed": dict(self.executed),
            "received": len(self.received),
            "received_skills": dict(self.received_skills),
        }

    async def control(self, command: dict) -> dict:
        """One control command (JSON lines of the process's control port)."""
        cmd = command.get("cmd")
        if cmd == "estop":
            await asyncio.to_thread(self.set_estop, bool(command.get("on", True)))
        elif cmd == "power":
            await asyncio.to_thread(self.set_power, bool(command.get("on", True)))
        elif cmd == "program":
            await self.set_program(str(command.get("state")))
        elif cmd == "mode":
            await asyncio.to_thread(self.set_mode, str(command.get("mode")))
        elif cmd == "monitor_speed":
            await asyncio.to_thread(self.set_monitor_speed, float(command["pct"]))
        elif cmd == "input":
            await asyncio.to_thread(self.set_input, int(command["n"]), bool(command.get("on", True)))
        elif cmd == "drop_next":
            await asyncio.to_thread(self.drop_next, str(command["skill"]))
        elif cmd == "silence_next":
            await asyncio.to_thread(self.silence_next, str(command["skill"]))
        elif cmd != "status":
            raise ValueError(f"unknown control command {cmd!r}")
        return {"ok": True, **self.status()}


# ---------------------------------------------------------------------------------------------- process


async def _serve(args: argparse.Namespace) -> None:
    twin = connect_twin(args.twin) if args.twin else None
    vm = VPlusVM(args.port, program=Path(args.program), time_scale=args.time_scale, twin=twin)
    await vm.start()
    stop = asyncio.Event()
    token = new_token()

    async def handle(command: dict) -> dict:
        if command.get("cmd") == "shutdown":
            stop.set()
            return {"ok": True}
        return await vm.control(command)

    control = await start_control_server(handle, token, args.control_port, name="vplus-vm")
    token_file = write_token_file(args.control_token_file, token) if args.control_token_file else None
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(NotImplementedError):
            loop.add_signal_handler(sig, stop.set)
    ready = {
        "ready": True,
        "host": HOST,
        "port": vm.port,
        "control_port": control.sockets[0].getsockname()[1],
        TOKEN_FIELD: token,
        "legacy": False,
        "interpreter": True,
        "program": args.program,
        "time_scale": vm.time_scale,
    }
    print(json.dumps(ready), flush=True)
    try:
        await stop.wait()
    finally:
        remove_token_file(token_file, token)
        control.close()
        await vm.stop()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m sim_adapters.vplus_vm",
        description="Runs a V+ module (default adapters/vplus/cellserver.V2) as the robot's TCP server.",
    )
    parser.add_argument("--port", type=int, default=1234, help="host port of the program's server (0: free)")
    parser.add_argument("--program", default=str(DEFAULT_PROGRAM), help="the .V2 module to run")
    parser.add_argument("--control-port", type=int, default=0, help="JSON control port (default: a free one)")
    add_token_file_argument(parser)
    parser.add_argument("--time-scale", type=float, default=1.0, help="motion time factor: 1 real, 0 instant")
    parser.add_argument("--twin", metavar="ADDRESS", help="Unix socket of a served digital twin")
    parser.add_argument("--workspace", help="ignored: the program holds the cell's workspace box (cs.ws.*)")
    parser.add_argument("--faults", help="refused: fault plans are fired by sim_adapters.vplus_sim")
    args = parser.parse_args(argv)
    if args.time_scale < 0:
        parser.error(f"--time-scale {args.time_scale} must be >= 0")
    if args.faults:
        parser.error(
            "--faults: the interpreter fires no fault plan (run the robot simulator for fault plans)"
        )
    structlog.configure(logger_factory=structlog.PrintLoggerFactory(sys.stderr))
    try:
        asyncio.run(_serve(args))
    except (ValueError, OSError) as exc:
        print(f"vplus_vm: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
