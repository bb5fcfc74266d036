"""Device side of the anyfeed SX240 serial protocol, on a pseudo-terminal and/or a TCP port.

The simulator speaks the bytes of ``reference/protocols.md`` §1, so the real driver
(``adapters/anyfeed.py`` over ``adapters/transport.py``) is what talks to it:

* ASCII lines terminated by CR; the command line is echoed by default;
* a motion in the ready state answers ``m11``/``m21`` (random order) after ~50 ms and ``m10``/``m20``
  (random order) after the modelled duration of ``sim_adapters.timing`` (``feeder_motion_s``: ``reps *
  t_rep(speed)``, longer for dispense and purge; the same model as the in-process feeder); homing ``x=16``
  and reset ``x=30`` take ``FEEDER_INIT_S`` and ``FEEDER_RESET_S``; every duration is multiplied by
  ``time_scale`` (1.0 real time, 0.01 fast tests, 0 no waiting);
* states: not initialised (motion answers ``m16``/``m26``), ready, and a latched fault per motor
  (servo error ``m13``/``m23``, error state ``m17``/``m27``) that answers every motion and homing until
  ``x=30``; ``x=31`` restores the ``ab[]`` defaults and leaves the feeder not initialised; ``S RUN``
  leaves it not initialised and keeps the values;
* a parameter-only command (``ab[n]=v``) is answered by the echo alone; an unsupported command number
  or out-of-range value gets ``m12``/``m22``, a line that does not parse ``m2``.

Fault knobs (methods on :class:`AnyfeedSim`, also reachable over the control channel) act on the **next
motion command** (``x=1`` .. ``x=7``) unless stated otherwise: :meth:`~AnyfeedSim.servo_error`,
:meth:`~AnyfeedSim.error_state`, :meth:`~AnyfeedSim.not_initialized`, :meth:`~AnyfeedSim.no_sync`,
:meth:`~AnyfeedSim.silence`, :meth:`~AnyfeedSim.garbage`, :meth:`~AnyfeedSim.drop_after_busy`,
:meth:`~AnyfeedSim.force_reply`, :meth:`~AnyfeedSim.set_echo`, :meth:`~AnyfeedSim.clear_faults`,
:meth:`~AnyfeedSim.power_cycle`.

A digital twin, when given, is told about every motion that completed successfully with
``twin.feeder_action(action, reps, speed)`` (``action`` an ``adapters.protocols.FeederAction`` value).
The call is made on the simulator's event-loop thread.

As a process::

    python -m sim_adapters.anyfeed_sim --pty /tmp/anyfeed [--time-scale 0.01] [--no-echo] [--seed 1]
    python -m sim_adapters.anyfeed_sim --tcp 4001 [--twin /tmp/washer-cell-twin.sock]

prints one JSON line when ready, e.g. ``{"ready": true, "pty": "/tmp/anyfeed", "control": 40123,
"control_token": "..."}``, and runs until SIGINT/SIGTERM. The control channel
(:mod:`sim_adapters.control_channel`) is a TCP port on 127.0.0.1 that takes one JSON object per line with the
run's token, ``{"token": T, "cmd": "servo_error", "motor": 2}``, and answers one JSON line
``{"ok": true, ...}``; ``{"cmd": "status"}`` returns the simulator state. The commands are the knob names in
:data:`KNOBS`.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import logging
import os
import random
import re
import signal
import statistics
import sys
import tempfile
import threading
import time
import tty
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import structlog

from adapters.protocols import FeederAction
from sim_adapters import timing
from sim_adapters.control_channel import (
    TOKEN_FIELD,
    add_token_file_argument,
    new_token,
    remove_token_file,
    start_control_server,
    write_token_file,
)
from sim_adapters.fault_plan import FaultPlanError
from sim_adapters.wire_faults import add_faults_argument, feeder_steps, wire_faults_from_args

log = structlog.get_logger("sim_adapters.anyfeed_sim")

# --- device model (data) ----------------------------------------------------------------------------------

MOTION_ACTIONS: dict[int, FeederAction] = {
    1: FeederAction.FEED_FORWARD,
    2: FeederAction.FEED_BACKWARD,
    3: FeederAction.FLIP_FORWARD,
    4: FeederAction.FLIP_BACKWARD,
    5: FeederAction.FLIP,
    6: FeederAction.DISPENSE,
    7: FeederAction.PURGE,
}
SPEED_OFFSET = 16

#: ``ab[]`` after boot and after ``x=31`` (protocols.md §1.3): 3 repetitions (purge 64), speed 1,
#: trigger output off, standard bulk container, trigger interval 240 ms and delay 500 ms (20 ms steps).
DEFAULT_AB: dict[int, int] = {
    **{n: 3 for n in range(1, 7)},
    7: 64,
    12: 0,
    13: 1,
    **{n + SPEED_OFFSET: 1 for n in range(1, 8)},
    25: 12,
    26: 25,
    27: 0,
}

#: Valid value range per ``ab[]`` index; any other index is an invalid command.
AB_RANGES: dict[int, tuple[int, int]] = {
    **{n: (0, 127) for n in range(1, 8)},
    12: (0, 2),
    13: (1, 2),
    **{n + SPEED_OFFSET: (1, 10) for n in range(1, 8)},
    25: (1, 65),
    26: (1, 65),
    27: (0, 5),
}

#: Commands that only acknowledge (standard response, no motion): stop, the speeds (17..23), trigger
#: interval and delay (25, 26), debug outputs (27).
ACK_ONLY = frozenset({15, *range(17, 24), 25, 26, 27})

_AB_RE = re.compile(r"ab\[(\d+)\]=(-?\d+)")
_X_RE = re.compile(r"x=(\d+)")


@dataclass(frozen=True)
class Command:
    """A parsed command line: an optional ``ab[idx]=value`` and an optional ``x=number``."""

    idx: int | None
    value: int | None
    x: int | None


def parse_command(line: str) -> Command | None:
    """Parse ``ab[i]=v``, ``x=n`` or ``ab[i]=v x=n`` (exactly one space; case-sensitive); else None."""
    parts = line.split(" ")
    if len(parts) == 1:
        if m := _AB_RE.fullmatch(parts[0]):
            return Command(int(m[1]), int(m[2]), None)
        if m := _X_RE.fullmatch(parts[0]):
            return Command(None, None, int(m[1]))
        return None
    if len(parts) == 2 and (a := _AB_RE.fullmatch(parts[0])) and (b := _X_RE.fullmatch(parts[1])):
        return Command(int(a[1]), int(a[2]), int(b[1]))
    return None


class Twin(Protocol):
    def feeder_action(self, action: str, reps: int, speed: int) -> None: ...


class _Conn(Protocol):
    """Where the reply to a command goes (one pty generation or one TCP client)."""

    def write(self, data: bytes) -> None: ...

    def drop(self) -> None: ...


@dataclass
class _Pending:
    """One-shot faults waiting for the next motion command."""

    servo: int | None = None  # motor
    servo_latch: bool = True
    no_sync: bool = False
    garbage: bool = False
    drop: bool = False
    forced: list[str] | None = None
    silent_commands: int = 0


@dataclass
class _DeviceState:
    initialized: bool = False
    faults: dict[int, str | None] = field(default_factory=lambda: {1: None, 2: None})
    ab: dict[int, int] = field(default_factory=lambda: dict(DEFAULT_AB))


# --- the simulator ----------------------------------------------------------------------------------------


class AnyfeedSim:
    """The feeder's side of the wire. Serve on ``pty_path`` (a stable symlink to the pty slave) and/or
    ``tcp_port`` (127.0.0.1; 0 picks a free port). ``seed`` fixes the order in which motors report.
    ``control_port`` (0 = any free) opens the JSON control channel, which takes ``control_token`` (default: a
    fresh random one, :attr:`control_token`) on every line; ``logger`` replaces the module's
    structlog logger (e.g. a silent one when the simulator shares a process with a CLI under test).

    Use in-process with ``with AnyfeedSim(...).start() as sim:`` (own thread and event loop), or
    ``await sim.start_async()`` inside a running loop.
    """

    def __init__(
        self,
        *,
        pty_path: str | os.PathLike | None = None,
        tcp_port: int | None = None,
        time_scale: float = 1.0,
        echo: bool = True,
        seed: int = 0,
        twin: Twin | None = None,
        control_port: int | None = None,
        control_token: str | None = None,
        logger: Any = None,
        faults: Any = None,
    ) -> None:
        if pty_path is None and tcp_port is None:
            raise ValueError("AnyfeedSim needs pty_path and/or tcp_port")
        if time_scale < 0:
            raise ValueError(f"time_scale must be >= 0, got {time_scale}")
        self.pty_path = str(pty_path) if pty_path is not None else None
        self.tcp_port = tcp_port
        self.control_port = control_port
        self.control_token = control_token or new_token()
        self.time_scale = time_scale
        self.echo = echo
        self.twin = twin
        #: this feeder's rows of a fault plan (``sim_adapters.wire_faults.WireFaults``), fed at dispatch
        self.faults = faults
        self._rng = random.Random(seed)
        self._knob_lock = threading.Lock()
        self._pending = _Pending()
        self._dev = _DeviceState()
        #: every line received, in order (tests assert what reached the wire)
        self.received: list[str] = []
        #: every motion that completed successfully: (action, reps, speed)
        self.completed: list[tuple[str, int, int]] = []
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._queue: asyncio.Queue | None = None
        self._tasks: list[asyncio.Task] = []
        self._pty: _PtyEndpoint | None = None
        self._tcp_server: asyncio.AbstractServer | None = None
        self._tcp_conn: _TcpConn | None = None
        self._control_server: asyncio.AbstractServer | None = None
        self._stop_event: asyncio.Event | None = None
        self._log = (logger if logger is not None else log).bind(device="anyfeed-sim")

    # -- addresses ---------------------------------------------------------------------------------------

    @property
    def port(self) -> str:
        """What to give the driver: the pty path if serving one, else ``socket://127.0.0.1:PORT``."""
        return self.pty_path if self.pty_path is not None else self.tcp_url

    @property
    def tcp_url(self) -> str:
        if self.tcp_port is None:
            raise RuntimeError("not serving TCP")
        return f"socket://127.0.0.1:{self.tcp_port}"

    # -- knobs (thread-safe) -----------------------------------------------------------------------------

    def servo_error(self, motor: int, *, latch: bool = True) -> None:
        """Next motion: motor 1/2 reports a servo error (m13/m23) after its busy token. With ``latch``
        (the real behaviour) the fault stays until ``x=30``; without it only that one command fails."""
        if motor not in (1, 2):
            raise ValueError(f"motor must be 1 or 2, got {motor!r}")
        with self._knob_lock:
            self._pending.servo, self._pending.servo_latch = motor, latch

    def error_state(self, motor: int) -> None:
        """Motor 1/2 is in its error state now (m17/m27 to every motion and homing until ``x=30``)."""
        if motor not in (1, 2):
            raise ValueError(f"motor must be 1 or 2, got {motor!r}")
        with self._knob_lock:
            self._dev.faults[motor] = f"m{motor}7"

    def not_initialized(self) -> None:
        """The feeder lost its home now (as after a power cycle): motion answers m16/m26 until ``x=16``."""
        with self._knob_lock:
            self._dev.initialized = False

    def no_sync(self) -> None:
        """Next motion: motor 2 gets no sync signal (m28) while motor 1 completes."""
        with self._knob_lock:
            self._pending.no_sync = True

    def silence(self, commands: int = 1) -> None:
        """The next ``commands`` commands of any kind get no answer at all (no echo either)."""
        with self._knob_lock:
            self._pending.silent_commands = max(0, int(commands))

    def garbage(self) -> None:
        """Next motion: a line of random non-ASCII bytes arrives after the echo, then the normal reply."""
        with self._knob_lock:
            self._pending.garbage = True

    def drop_after_busy(self) -> None:
        """Next motion: after the busy tokens the connection is closed (pty closed and re-created at the
        same path; TCP client disconnected) and the motion does not complete."""
        with self._knob_lock:
            self._pending.drop = True

    def force_reply(self, tokens: list[str]) -> None:
        """Next motion is answered (after the echo) with exactly ``tokens``, e.g. ``["m3"]``."""
        with self._knob_lock:
            self._pending.forced = [str(t) for t in tokens]

    def set_echo(self, on: bool) -> None:
        self.echo = bool(on)

    def clear_faults(self) -> None:
        """Forget pending one-shot faults and latched motor faults (not the initialised state)."""
        with self._knob_lock:
            self._pending = _Pending()
            self._dev.faults = {1: None, 2: None}

    def power_cycle(self) -> None:
        """Back to power-on: not initialised, ``ab[]`` defaults, no faults, nothing pending."""
        with self._knob_lock:
            self._pending = _Pending()
            self._dev = _DeviceState()

    def status(self) -> dict[str, Any]:
        with self._knob_lock:
            return {
                "initialized": self._dev.initialized,
                "faults": {str(m): c for m, c in self._dev.faults.items()},
                "ab": {str(k): v for k, v in sorted(self._dev.ab.items())},
                "echo": self.echo,
                "received": len(self.received),
                "completed": len(self.completed),
                **({"fault_plan": self.faults.status()} if self.faults is not None else {}),
            }

    # -- lifecycle ---------------------------------------------------------------------------------------

    async def start_async(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._queue = asyncio.Queue()
        self._stop_event = asyncio.Event()
        self._tasks.append(asyncio.create_task(self._engine()))
        if self.pty_path is not None:
            self._pty = _PtyEndpoint(self.pty_path, self._loop, self._on_line)
            self._pty.open()
        if self.tcp_port is not None:
            self._tcp_server = await asyncio.start_server(self._on_tcp, "127.0.0.1", self.tcp_port)
            self.tcp_port = self._tcp_server.sockets[0].getsockname()[1]
        if self.control_port is not None:
            self._control_server = await start_control_server(
                self.control_message, self.control_token, self.control_port, name="anyfeed-sim"
            )
            self.control_port = self._control_server.sockets[0].getsockname()[1]
        self._log.info("sim.ready", pty=self.pty_path, tcp=self.tcp_port, control=self.control_port)

    async def stop_async(self) -> None:
        for server in (self._tcp_server, self._control_server):
            if server is not None:
                server.close()
        if self._tcp_conn is not None:
            self._tcp_conn.drop()
        if self._pty is not None:
            self._pty.close(unlink=True)
        for task in self._tasks:
            task.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)
        self._tasks.clear()

    def start(self) -> AnyfeedSim:
        """Run the simulator on its own thread and event loop; returns once it is serving."""
        ready = threading.Event()
        errors: list[BaseException] = []

        def main() -> None:
            loop = asyncio.new_event_loop()
            self._loop = loop
            try:
                loop.run_until_complete(self.start_async())
            except BaseException as exc:  # reported to the caller of start()
                errors.append(exc)
                ready.set()
                loop.close()
                return
            ready.set()
            try:
                loop.run_until_complete(self._stop_event.wait())
                loop.run_until_complete(self.stop_async())
            finally:
                loop.close()

        self._thread = threading.Thread(target=main, name="anyfeed-sim", daemon=True)
        self._thread.start()
        if not ready.wait(10):
            raise RuntimeError("anyfeed simulator did not start within 10 s")
        if errors:
            raise errors[0]
        return self

    def stop(self) -> None:
        """Stop a simulator started with :meth:`start` (closes its ports, removes the pty link)."""
        if self._thread is not None and self._loop is not None and self._stop_event is not None:
            with contextlib.suppress(RuntimeError):  # loop already closed
                self._loop.call_soon_threadsafe(self._stop_event.set)
        if self._thread is not None:
            self._thread.join(10)
            self._thread = None

    def __enter__(self) -> AnyfeedSim:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # -- I/O glue ----------------------------------------------------------------------------------------

    def _on_line(self, line: str, conn: _Conn) -> None:
        assert self._queue is not None
        self._queue.put_nowait((line, conn))

    async def _on_tcp(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        # A serial device server has one client: the newest connection replaces an older one.
        if self._tcp_conn is not None:
            self._tcp_conn.drop()
        conn = self._tcp_conn = _TcpConn(writer)
        buf = bytearray()
        try:
            while not conn.closed:
                chunk = await reader.read(4096)
                if not chunk:
                    break
                buf += chunk
                for line in _take_lines(buf):
                    self._on_line(line, conn)
        except (ConnectionError, OSError):
            pass  # the client went away; the next one is accepted by the server
        finally:
            conn.drop()

    def control(self, text: str) -> dict[str, Any]:
        """Execute one control line given in-process (a JSON object with ``cmd`` and the knob's arguments;
        no token: the caller holds the simulator object)."""
        try:
            msg = json.loads(text)
        except ValueError as exc:
            return {"ok": False, "error": str(exc)}
        return self.control_message(msg)

    def control_message(self, msg: Any) -> dict[str, Any]:
        """Execute one control message (what an authenticated control-channel line carries)."""
        try:
            if not isinstance(msg, dict) or "cmd" not in msg:
                raise ValueError('expected a JSON object with "cmd"')
            cmd = msg.pop("cmd")
            if cmd == "status":
                return {"ok": True, **self.status()}
            if cmd not in KNOBS:
                raise ValueError(f"unknown cmd {cmd!r} (known: status, {', '.join(KNOBS)})")
            getattr(self, cmd)(**msg)
            return {"ok": True}
        except (ValueError, TypeError) as exc:
            return {"ok": False, "error": str(exc)}

    # -- engine ------------------------------------------------------------------------------------------

    async def _sleep(self, seconds: float) -> None:
        await asyncio.sleep(seconds * self.time_scale)

    def _send(self, conn: _Conn, line: str | bytes) -> None:
        data = line if isinstance(line, bytes) else line.encode("latin-1")
        conn.write(data + b"\r")

    async def _engine(self) -> None:
        assert self._queue is not None
        while True:
            line, conn = await self._queue.get()
            try:
                await self._handle(line, conn)
            except Exception:  # a bug in the simulator must not kill the port
                self._log.exception("sim.handle_failed", line=line)

    def _take_pending(self, motion: bool) -> _Pending:
        with self._knob_lock:
            if self._pending.silent_commands:
                self._pending.silent_commands -= 1
                return _Pending(silent_commands=1)
            if not motion:
                return _Pending()
            taken = self._pending
            self._pending = _Pending()
            return taken

    async def _handle(self, line: str, conn: _Conn) -> None:
        self.received.append(line)
        self._log.debug("sim.rx", line=line)
        cmd = parse_command(line)
        x = cmd.x if cmd is not None else None
        is_motion = x in MOTION_ACTIONS
        if self.faults is not None and self._fault_plan(x, conn):
            return
        pending = self._take_pending(is_motion)
        if pending.silent_commands:
            return
        if self.echo:
            self._send(conn, line)
        if line == "S RUN":
            with self._knob_lock:
                self._dev.initialized = False
            return
        if cmd is None:
            self._send(conn, "m2")
            return
        if cmd.idx is not None:
            idx, val = cmd.idx, cmd.value
            lo_hi = AB_RANGES.get(idx)
            if lo_hi is None or not lo_hi[0] <= val <= lo_hi[1]:
                self._pair(conn, "m12", "m22")
                return
            with self._knob_lock:
                self._dev.ab[idx] = val
        if x is None:
            return  # parameter only: the echo is the whole answer
        if is_motion:
            await self._motion(x, conn, pending)
        elif x == 16:
            await self._home(conn, timing.FEEDER_INIT_S)
        elif x == 30:
            with self._knob_lock:
                self._dev.faults = {1: None, 2: None}
            await self._standard(conn, timing.FEEDER_RESET_S)
            with self._knob_lock:
                self._dev.initialized = True
        elif x == 31:
            with self._knob_lock:
                self._dev = _DeviceState()
            await self._standard(conn, 0.0)
        elif x in ACK_ONLY:
            await self._standard(conn, 0.0)
        else:
            self._pair(conn, "m12", "m22")

    def _fault_plan(self, x: int | None, conn: _Conn) -> bool:
        """Feed the plan's trigger engine with this command and arm what fires through the knobs above;
        True when the command is swallowed (a killed or frozen feeder answers nothing)."""
        command = MOTION_ACTIONS[x].value if x in MOTION_ACTIONS else {16: "init", 30: "reset"}.get(x)
        if command is None:
            return False
        hits = self.faults.command(command, feeder_steps(command))
        for f in hits.once:
            self._log.warning("sim.fault_plan", kind=f.kind, command=command)
            PLAN_ONCE[f.kind](self, f)
        for f in hits.begun:
            key = self.faults.started(f)
            self._log.warning("sim.fault_plan", kind=f.kind, command=command, duration_s=f.duration_s)
            assert self._loop is not None
            self._loop.call_later(f.duration_s, self._fault_ended, key)
        for f in hits.active:
            if f.kind == "killed":
                conn.drop()  # the process is gone: the line is lost and the connection with it
            return True  # killed or frozen: nothing answers
        return False

    def _fault_ended(self, key: int) -> None:
        f = self.faults.ended(key)
        if f is not None and f.kind == "killed":
            self.power_cycle()  # back from the dead: power-on state, not homed

    def _pair(self, conn: _Conn, first: str, second: str) -> None:
        a, b = (first, second) if self._rng.random() < 0.5 else (second, first)
        self._send(conn, a)
        self._send(conn, b)

    async def _standard(self, conn: _Conn, duration_s: float) -> None:
        await self._sleep(timing.FEEDER_ACK_S)
        self._pair(conn, "m11", "m21")
        await self._sleep(duration_s)
        self._pair(conn, "m10", "m20")

    def _latched(self) -> dict[int, str]:
        with self._knob_lock:
            return {m: c for m, c in self._dev.faults.items() if c}

    async def _home(self, conn: _Conn, duration_s: float) -> None:
        latched = self._latched()
        if latched:
            # A latched fault must be reset (x=30) before homing works.
            self._pair(conn, latched.get(1, "m10"), latched.get(2, "m20"))
            return
        await self._standard(conn, duration_s)
        with self._knob_lock:
            self._dev.initialized = True

    async def _motion(self, x: int, conn: _Conn, pending: _Pending) -> None:
        action = MOTION_ACTIONS[x]
        with self._knob_lock:
            reps, speed = self._dev.ab[x], self._dev.ab[x + SPEED_OFFSET]
            initialized = self._dev.initialized
        if pending.forced is not None:
            for token in pending.forced:
                self._send(conn, token)
            return
        if pending.garbage:
            junk = bytes(self._rng.choice([*range(0x80, 0x100), 0x00, 0x07, 0x1B]) for _ in range(6))
            self._send(conn, junk)
        if not initialized:
            self._pair(conn, "m16", "m26")
            return
        latched = self._latched()
        if latched:
            self._pair(conn, latched.get(1, "m10"), latched.get(2, "m20"))
            return
        duration_s = timing.feeder_motion_s(action.value, reps, speed)
        await self._sleep(timing.FEEDER_ACK_S)
        self._pair(conn, "m11", "m21")
        if pending.drop:
            await self._sleep(timing.FEEDER_ACK_S)
            conn.drop()
            self._log.info("sim.dropped", line=f"x={x}")
            return
        if pending.no_sync:
            await self._sleep(timing.FEEDER_ACK_S)
            self._send(conn, "m28")
            await self._sleep(duration_s)
            self._send(conn, "m10")
            with self._knob_lock:
                self._dev.faults[2] = "m28"
            return
        if pending.servo is not None:
            bad = pending.servo
            code = f"m{bad}3"
            await self._sleep(duration_s / 2)
            self._send(conn, code)
            await self._sleep(duration_s / 2)
            self._send(conn, f"m{3 - bad}0")
            if pending.servo_latch:
                with self._knob_lock:
                    self._dev.faults[bad] = code
            return
        await self._sleep(duration_s)
        first = self._rng.choice((1, 2))
        self._send(conn, f"m{first}0")
        await self._sleep(timing.FEEDER_DONE_GAP_S)
        # The parts have moved before the last report leaves, so whoever reacts to it sees the new scene.
        self.completed.append((action.value, reps, speed))
        if self.twin is not None:
            try:
                self.twin.feeder_action(action.value, reps, speed)
            except Exception:  # the twin's bug must not turn into a feeder fault on the wire
                self._log.exception("sim.twin_failed", action=action.value)
        self._send(conn, f"m{3 - first}0")


#: A fault plan's one-shot kinds -> the knob that arms them for the command at hand (``_fault_plan``)
PLAN_ONCE = {
    "timeout": lambda sim, f: sim.silence(1),
    "garbage": lambda sim, f: sim.garbage(),
    "servo_error": lambda sim, f: sim.servo_error(int(f.param("motor", 2))),
    "error_state": lambda sim, f: sim.error_state(int(f.param("motor", 1))),
    "not_initialized": lambda sim, f: sim.not_initialized(),
    "no_sync": lambda sim, f: sim.no_sync(),
    "invalid_reply": lambda sim, f: sim.force_reply(["m12", "m22"]),
    "disconnect": lambda sim, f: sim.drop_after_busy(),
}

#: Knob names accepted by the control channel (method names of AnyfeedSim).
KNOBS = (
    "servo_error",
    "error_state",
    "not_initialized",
    "no_sync",
    "silence",
    "garbage",
    "drop_after_busy",
    "force_reply",
    "set_echo",
    "clear_faults",
    "power_cycle",
)


def _take_lines(buf: bytearray) -> list[str]:
    """Remove complete CR-terminated lines from ``buf`` (LF tolerated and ignored)."""
    lines = []
    while (idx := buf.find(b"\r")) >= 0:
        raw = bytes(buf[:idx]).replace(b"\n", b"")
        del buf[: idx + 1]
        lines.append(raw.decode("latin-1"))
    return lines


class _TcpConn:
    def __init__(self, writer: asyncio.StreamWriter) -> None:
        self._writer = writer
        self.closed = False

    def write(self, data: bytes) -> None:
        if not self.closed:
            self._writer.write(data)

    def drop(self) -> None:
        if not self.closed:
            self.closed = True
            self._writer.close()


class _PtyEndpoint:
    """A pty whose slave is published at a stable symlink; ``drop`` closes it and publishes a fresh one.

    The simulator keeps its own slave descriptor open so the master never reports EIO while no driver
    has the port open (between reconnects); pyserial discards stale input when it opens the port.
    """

    def __init__(self, link: str, loop: asyncio.AbstractEventLoop, on_line) -> None:
        self.link = link
        self._loop = loop
        self._on_line = on_line
        self._gen: _PtyGeneration | None = None

    def open(self) -> None:
        master, slave = os.openpty()
        tty.setraw(slave)
        os.set_blocking(master, False)
        gen = _PtyGeneration(self, master, slave)
        tmp = f"{self.link}.{os.getpid()}.tmp"
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        os.symlink(os.ttyname(slave), tmp)
        os.replace(tmp, self.link)
        self._loop.add_reader(master, gen.readable)
        self._gen = gen

    def reopen(self) -> None:
        self.open()

    def close(self, *, unlink: bool = False) -> None:
        if self._gen is not None:
            self._gen.close()
            self._gen = None
        if unlink:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(self.link)


class _PtyGeneration:
    def __init__(self, endpoint: _PtyEndpoint, master: int, slave: int) -> None:
        self._ep = endpoint
        self.master, self.slave = master, slave
        self.closed = False
        self._buf = bytearray()

    def readable(self) -> None:
        try:
            data = os.read(self.master, 4096)
        except BlockingIOError:
            return
        except OSError:  # EIO: nobody on the other side
            return
        self._buf += data
        for line in _take_lines(self._buf):
            self._ep._on_line(line, self)

    def write(self, data: bytes) -> None:
        if self.closed:
            return
        # Nobody reads and the pty buffer is full: a real line would lose the bytes as well.
        with contextlib.suppress(OSError):
            os.write(self.master, data)

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        self._ep._loop.remove_reader(self.master)
        for fd in (self.master, self.slave):
            with contextlib.suppress(OSError):
                os.close(fd)

    def drop(self) -> None:
        """Hang up this pty (the driver's reads fail) and publish a new one at the same path."""
        if self.closed:
            return
        self.close()
        if self._ep._gen is self:
            self._ep._gen = None
            self._ep.reopen()


def quiet_logs_if_unconfigured(level: int = logging.WARNING) -> None:
    """Send structlog output to stderr at ``level`` unless the application configured structlog.

    structlog's default prints every level to stdout, which would corrupt the JSON ready line and
    dominate a micro-benchmark. An application that configures structlog itself is left alone.
    """
    if not structlog.is_configured():
        structlog.configure(
            wrapper_class=structlog.make_filtering_bound_logger(level),
            logger_factory=structlog.PrintLoggerFactory(sys.stderr),
        )


# --- benchmark --------------------------------------------------------------------------------------------


def bench_roundtrip(n: int = 200, *, separate_process: bool = True) -> dict[str, Any]:
    """Median/p95 round trip (ms) of one feeder command (``x=5``: echo + four tokens) through the real
    driver over a pty, with the simulator at ``time_scale=0``: the cost of the protocol, the pty and the
    driver's thread hop, not of a modelled motion.

    By default the simulator runs as its own process, like a real feeder; ``separate_process=False``
    runs it on a thread of this process, where the GIL switch interval (5 ms) shows up in the tail.
    """
    import subprocess

    from adapters.anyfeed import AnyfeedFeeder
    from adapters.transport import SerialLineTransport

    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    quiet_logs_if_unconfigured()
    samples_ms: list[float] = []

    async def go(port: str) -> None:
        feeder = AnyfeedFeeder(SerialLineTransport(port, name="bench"), name="bench")
        await feeder.init()
        await feeder.flip(reps=1, speed=10)
        for _ in range(n):
            t0 = time.perf_counter()
            await feeder.flip()
            samples_ms.append((time.perf_counter() - t0) * 1000.0)
        await feeder.close()

    with tempfile.TemporaryDirectory(prefix="anyfeed-bench-") as tmp:
        link = str(Path(tmp) / "anyfeed")
        if separate_process:
            cmd = [sys.executable, "-m", "sim_adapters.anyfeed_sim", "--pty", link, "--time-scale", "0"]
            proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
            try:
                ready = json.loads(proc.stdout.readline() or "{}")
                if not ready.get("ready"):
                    raise RuntimeError(f"simulator did not start: {' '.join(cmd)}")
                asyncio.run(go(link))
            finally:
                proc.terminate()
                proc.wait(10)
        else:
            sim = AnyfeedSim(pty_path=link, time_scale=0.0).start()
            try:
                asyncio.run(go(link))
            finally:
                sim.stop()
    ordered = sorted(samples_ms)
    return {
        "name": "anyfeed_roundtrip",
        "transport": "pty",
        "simulator": "process" if separate_process else "thread",
        "command": "x=5",
        "n": n,
        "median_ms": round(statistics.median(ordered), 3),
        "p95_ms": round(ordered[min(len(ordered) - 1, int(0.95 * len(ordered)))], 3),
        "min_ms": round(ordered[0], 3),
        "max_ms": round(ordered[-1], 3),
    }


# --- process entry point ----------------------------------------------------------------------------------


def _parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="python -m sim_adapters.anyfeed_sim",
        description="Simulated anyfeed SX240 on a pty and/or TCP port (127.0.0.1). Prints one JSON "
        "line when ready; fault knobs over the control port (one JSON object per line).",
    )
    where = p.add_argument_group("endpoints (at least one)")
    where.add_argument("--pty", metavar="PATH", help="publish the pty slave at this symlink path")
    where.add_argument(
        "--tcp", metavar="PORT", type=int, help="serve TCP on 127.0.0.1:PORT (0 = any free port)"
    )
    p.add_argument("--control", metavar="PORT", type=int, default=0, help="control port (default: any free)")
    add_token_file_argument(p)
    p.add_argument("--time-scale", type=float, default=1.0, help="1.0 real time, 0.01 fast, 0 no waiting")
    p.add_argument("--no-echo", action="store_true", help="do not echo command lines")
    p.add_argument("--seed", type=int, default=0, help="seed of the motor reporting order")
    p.add_argument(
        "--twin",
        metavar="ADDRESS",
        help="Unix socket of a digital twin served by sim_adapters.twin.serve_twin (feeder_action calls)",
    )
    add_faults_argument(p)
    args = p.parse_args(argv)
    if args.pty is None and args.tcp is None:
        p.error("give --pty PATH and/or --tcp PORT")
    if args.time_scale < 0:
        p.error(f"--time-scale must be >= 0, got {args.time_scale}")
    return args


async def _serve(args: argparse.Namespace) -> None:
    twin = None
    if args.twin:
        # the light client (no rendering stack): this process only forwards completed motions
        from sim_adapters.gige_sim import connect_twin

        twin = connect_twin(args.twin)
    sim = AnyfeedSim(
        pty_path=args.pty,
        tcp_port=args.tcp,
        time_scale=args.time_scale,
        echo=not args.no_echo,
        seed=args.seed,
        control_port=args.control,
        twin=twin,
        faults=wire_faults_from_args(args.faults, "feeder", twin),
    )
    await sim.start_async()
    token_file = (
        write_token_file(args.control_token_file, sim.control_token) if args.control_token_file else None
    )
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    ready: dict[str, Any] = {"ready": True, "control": sim.control_port, TOKEN_FIELD: sim.control_token}
    if sim.pty_path is not None:
        ready["pty"] = sim.pty_path
    if sim.tcp_port is not None:
        ready["tcp"] = sim.tcp_port
        ready["url"] = sim.tcp_url
    print(json.dumps(ready), flush=True)
    try:
        await stop.wait()
    finally:
        remove_token_file(token_file, sim.control_token)
        await sim.stop_async()


def main(argv: list[str] | None = None) -> int:
    args = _parse_args(argv)
    quiet_logs_if_unconfigured()
    try:
        asyncio.run(_serve(args))
    except FaultPlanError as exc:
        print(f"anyfeed_sim: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"anyfeed_sim: error: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
