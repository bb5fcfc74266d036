"""Line-oriented transports: the one layer below every line protocol (Anyfeed on RS-232, V+ over TCP).

A transport moves text lines and nothing else: it knows the terminator and the bytes, never the meaning of
a line. Device drivers (``adapters/anyfeed.py``, ``adapters/vplus.py``) are written against the small
:class:`LineTransport` protocol, so the same driver runs over

* :class:`SerialLineTransport`: pyserial ``serial_for_url``: a device path (``/dev/ttyUSB0``, a pty
  symlink published by the simulator) or a serial device server URL (``socket://host:port``);
* :class:`TcpLineTransport`: an asyncio TCP client (the V+ AdeptServer);
* :class:`ScriptedTransport`: plays back a recorded wire transcript and checks every line the driver
  sends against it (regression tests and fuzzing without any device or simulator);
* :class:`RecordingTransport`: wraps any of them and records every line into a :class:`TranscriptRecorder`.

One contract for all of them:

* lines are ``str`` without the terminator; commands are ASCII, and received bytes are decoded as Latin-1
  (one character per byte) so a garbage byte is kept, never dropped or replaced;
* every received byte goes through one :class:`LineFramer` (terminator, stripped trailing bytes, the
  longest line accepted), the scripted transport included, so replay and fuzzing see what the wire sees;
* a read that sees no complete line in time raises :class:`adapters.errors.DeviceTimeout`; every I/O
  failure of the link raises :class:`adapters.errors.Disconnected`; a line longer than the limit raises
  :class:`adapters.errors.ProtocolError`; a line to send that is not ASCII or holds a terminator raises
  :class:`adapters.errors.InvalidCommand` (nothing sent). Nothing else leaves a transport.

One transcript format (:func:`format_transcript` / :func:`parse_transcript`), for every device::

    # comment / header
    @ <note>            a mark: e.g. the driver call that produced the following lines
    tx <t_s> <line>     host to device     (<t_s>: seconds since recording started, or '-')
    rx <t_s> <line>     device to host
    drop <t_s> <line>   stale input discarded by drain_input()
    = <outcome>         the result of the call marked above

Lines are written with Python unicode escapes, so control and non-ASCII bytes survive a round trip.

Why a worker thread for serial and not pyserial-asyncio: pyserial's blocking API is the one that works for
every URL scheme and platform (pyserial-asyncio needs a selectable file descriptor and is not available on
Windows serial ports), the traffic is a few short lines per second, and one dedicated thread per port also
serialises open/write/read/drain without extra locking.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import errno
import os
import threading
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol, runtime_checkable

import serial

from adapters.errors import DeviceTimeout, Disconnected, InvalidCommand, ProtocolError

#: How often a blocked serial read wakes up to check its deadline and cancellation (s). It bounds how late
#: a timeout fires, not the latency of a line (a read returns as soon as a byte arrives).
POLL_S = 0.05
REAPPEAR_S = 0.5  # how long a vanished serial device node is waited for on open
#: Longest received line any transport accepts (bytes, terminator excluded). Both protocols send lines of
#: a few dozen bytes (V+ strings hold at most 128 characters); anything longer is garbage or an attack on
#: memory, and is refused instead of buffered without end.
MAX_LINE_BYTES = 1024
#: Terminators of the line protocols (what is sent after a line, what ends a received one, what trailing
#: bytes are stripped from a received line).
CR = b"\r"
CRLF = b"\r\n"

DIRECTIONS = ("tx", "rx", "drop")


@runtime_checkable
class LineTransport(Protocol):
    """A bidirectional line link. One caller at a time (the driver holds its own lock)."""

    name: str

    @property
    def is_open(self) -> bool: ...

    async def open(self) -> None:
        """Open the link; opening an open link is a no-op. Raises Disconnected (or DeviceTimeout)."""

    async def close(self) -> None:
        """Close the link; closing a closed link is a no-op. Never raises."""

    async def write_line(self, line: str) -> None:
        """Send ``line`` followed by the terminator."""

    async def read_line(self, timeout_s: float) -> str:
        """Return the next complete line (terminator stripped); DeviceTimeout after ``timeout_s``."""

    async def drain_input(self) -> list[str]:
        """Discard everything already received and return it (split in lines, a partial one last)."""


def _decode(raw: bytes) -> str:
    # Latin-1 maps every byte to one character, so a garbage byte survives unchanged into the driver's
    # error message (shown escaped there) and a recorded line is byte-identical on replay.
    return raw.decode("latin-1")


def is_url(port: str) -> bool:
    """True for pyserial URLs such as ``socket://host:port`` or ``loop://``, False for device paths."""
    return "://" in port


class LineFramer:
    """Splits received bytes into lines: the framing rule every transport (and the replay) shares.

    A line ends at the last byte of ``eol`` (CR for the Anyfeed; LF for V+, whose CR LF leaves a CR that
    ``strip`` removes, so a bare LF is accepted too). A line longer than ``max_line_bytes`` is a
    :class:`ProtocolError`; the offending bytes are discarded so the link can resynchronise.
    """

    def __init__(self, device: str, eol: bytes = CR, *, max_line_bytes: int = MAX_LINE_BYTES) -> None:
        self.device = device
        self._end = eol[-1:]
        self._strip = eol[:-1]
        self.max_line_bytes = max_line_bytes
        self._buf = bytearray()

    def feed(self, data: bytes) -> None:
        self._buf += data

    def clear(self) -> None:
        self._buf.clear()

    def _line(self, raw: bytes) -> str:
        if self._strip:
            raw = raw.rstrip(self._strip)
        return _decode(raw)

    def pop(self) -> str | None:
        """The next complete line, or None when none is buffered yet."""
        idx = self._buf.find(self._end)
        if idx < 0:
            if len(self._buf) > self.max_line_bytes:
                size = len(self._buf)
                self._buf.clear()
                raise ProtocolError(
                    self.device, f"received {size} bytes without a line end (limit {self.max_line_bytes})"
                )
            return None
        raw = bytes(self._buf[:idx])
        del self._buf[: idx + 1]
        if len(raw) > self.max_line_bytes:
            raise ProtocolError(
                self.device, f"received a line of {len(raw)} bytes (limit {self.max_line_bytes})"
            )
        return self._line(raw)

    def take_all(self) -> list[str]:
        """Everything buffered as lines (an unterminated tail last), and an empty buffer."""
        raw, self._buf = bytes(self._buf), bytearray()
        parts = raw.split(self._end)
        if parts and parts[-1] == b"":
            parts.pop()
        return [self._line(p) for p in parts]


def encode_line(device: str, line: str, eol: bytes) -> bytes:
    """``line`` plus terminator as bytes; InvalidCommand (nothing sent) for non-ASCII or an embedded
    line end, which would put a second command on the wire."""
    if "\r" in line or "\n" in line:
        raise InvalidCommand(device, f"line {line!a} holds a line terminator; nothing sent")
    try:
        return line.encode("ascii") + eol
    except UnicodeEncodeError:
        raise InvalidCommand(device, f"line {line!a} is not ASCII; nothing sent") from None


def split_lines(raw: bytes, eol: bytes = CR) -> list[str]:
    """Split received bytes into decoded lines; an unterminated tail is kept as a last line."""
    framer = LineFramer("split", eol, max_line_bytes=len(raw) + 1)
    framer.feed(raw)
    return framer.take_all()


class SerialLineTransport:
    """pyserial line transport: 9600 8N1 without flow control unless told otherwise.

    ``port`` is a device path (opened with ``exclusive=True``, an advisory lock, so a second program
    cannot interleave commands on the same feeder) or any ``serial_for_url`` URL such as
    ``socket://127.0.0.1:4001``. ``eol`` is the line terminator on both directions (CR for the Anyfeed).
    """

    def __init__(
        self,
        port: str,
        *,
        name: str = "serial",
        baudrate: int = 9600,
        eol: bytes = CR,
        write_timeout_s: float = 2.0,
        max_line_bytes: int = MAX_LINE_BYTES,
    ) -> None:
        self.port = port
        self.name = name
        self.baudrate = baudrate
        self._eol = eol
        self.write_timeout_s = write_timeout_s
        self._ser: serial.SerialBase | None = None
        self._framer = LineFramer(name, eol, max_line_bytes=max_line_bytes)
        # One worker thread per open port: calls are executed in submission order.
        self._executor: concurrent.futures.ThreadPoolExecutor | None = None
        # Cancellation flag of the read now running in the worker (one per call, so a new read can never
        # clear the flag of an abandoned one still finishing in the thread).
        self._read_cancel: threading.Event | None = None

    def __repr__(self) -> str:
        return f"SerialLineTransport({self.port!r}, name={self.name!r})"

    @property
    def is_open(self) -> bool:
        return self._ser is not None and self._ser.is_open

    async def _call(self, fn, *args):
        if self._executor is None:
            self._executor = concurrent.futures.ThreadPoolExecutor(
                max_workers=1, thread_name_prefix=f"serial-{self.name}"
            )
        loop = asyncio.get_running_loop()
        return await loop.run_in_executor(self._executor, fn, *args)

    def _fail(self, what: str, exc: BaseException) -> Disconnected:
        return Disconnected(self.name, f"{what} {self.port}: {exc}")

    # -- blocking halves, run in the worker thread ------------------------------------------------------

    def _open_blocking(self) -> None:
        if self.is_open:
            return
        kwargs = {
            "baudrate": self.baudrate,
            "bytesize": serial.EIGHTBITS,
            "parity": serial.PARITY_NONE,
            "stopbits": serial.STOPBITS_ONE,
            "xonxoff": False,
            "rtscts": False,
            "dsrdtr": False,
            "timeout": POLL_S,
            "write_timeout": self.write_timeout_s,
        }
        if not is_url(self.port):
            kwargs["exclusive"] = True
        # A USB-serial adapter that was just unplugged or reset re-appears after a moment: wait for a missing
        # device node up to REAPPEAR_S before calling the link gone.
        deadline = time.monotonic() + REAPPEAR_S
        while True:
            try:
                self._ser = serial.serial_for_url(self.port, **kwargs)
                break
            except (serial.SerialException, OSError, ValueError) as exc:
                self._ser = None
                missing = isinstance(exc, FileNotFoundError) or getattr(exc, "errno", None) == errno.ENOENT
                if not (missing and time.monotonic() < deadline):
                    raise self._fail("cannot open", exc) from exc
                time.sleep(0.02)
        self._framer.clear()

    def _close_blocking(self) -> None:
        ser, self._ser = self._ser, None
        self._framer.clear()
        if ser is not None:
            # Closing a dead link: nothing left to release.
            with contextlib.suppress(serial.SerialException, OSError):
                ser.close()

    def _require_open(self) -> serial.SerialBase:
        if self._ser is None or not self._ser.is_open:
            raise Disconnected(self.name, f"port {self.port} is not open")
        return self._ser

    def _write_blocking(self, data: bytes) -> None:
        ser = self._require_open()
        try:
            ser.write(data)
            ser.flush()
        except (serial.SerialException, OSError) as exc:
            self._close_blocking()
            raise self._fail("write failed on", exc) from exc

    def _fill_blocking(self, ser: serial.SerialBase) -> None:
        """Wait up to POLL_S for at least one byte, then take whatever else is already there."""
        chunk = ser.read(1)
        if chunk:
            waiting = ser.in_waiting
            if waiting:
                chunk += ser.read(waiting)
            self._framer.feed(chunk)

    def _read_line_blocking(self, deadline: float, cancel: threading.Event) -> str | None:
        ser = self._require_open()
        while True:
            if cancel.is_set():
                return None  # the awaiting coroutine is gone: leave buffered data for the next reader
            line = self._framer.pop()
            if line is not None:
                return line
            if time.monotonic() >= deadline:
                raise DeviceTimeout(self.name, f"no complete line from {self.port}")
            try:
                self._fill_blocking(ser)
            except (serial.SerialException, OSError) as exc:
                self._close_blocking()
                raise self._fail("read failed on", exc) from exc

    def _drain_blocking(self) -> list[str]:
        ser = self._require_open()
        try:
            waiting = ser.in_waiting
            while waiting:
                self._framer.feed(ser.read(waiting))
                waiting = ser.in_waiting
        except (serial.SerialException, OSError) as exc:
            self._close_blocking()
            raise self._fail("read failed on", exc) from exc
        return self._framer.take_all()

    # -- async API ---------------------------------------------------------------------------------------

    async def open(self) -> None:
        await self._call(self._open_blocking)

    async def close(self) -> None:
        if self._read_cancel is not None:
            self._read_cancel.set()
        await self._call(self._close_blocking)
        executor, self._executor = self._executor, None
        if executor is not None:
            executor.shutdown(wait=False)  # the worker is idle now; let its thread end

    async def write_line(self, line: str) -> None:
        await self._call(self._write_blocking, encode_line(self.name, line, self._eol))

    async def read_line(self, timeout_s: float) -> str:
        deadline = time.monotonic() + max(0.0, timeout_s)
        cancel = self._read_cancel = threading.Event()
        try:
            line = await self._call(self._read_line_blocking, deadline, cancel)
        except asyncio.CancelledError:
            cancel.set()  # the worker notices within POLL_S and keeps the data buffered
            raise
        if line is None:  # abandoned by a concurrent close()
            raise Disconnected(self.name, f"port {self.port} closed while reading")
        return line

    async def drain_input(self) -> list[str]:
        return await self._call(self._drain_blocking)


class TcpLineTransport:
    """asyncio TCP client; lines end in CR LF both ways (a bare LF is accepted on receive).

    ``open()`` on an open link reconnects (a fresh connection is how a TCP peer is resynchronised).
    """

    READ_CHUNK = 4096

    def __init__(
        self,
        host: str,
        port: int,
        *,
        name: str = "tcp",
        eol: bytes = CRLF,
        connect_timeout_s: float = 2.0,
        max_line_bytes: int = MAX_LINE_BYTES,
        refused_hint: str = "is the server running?",
    ) -> None:
        self.host, self.port, self.name = host, port, name
        self.connect_timeout_s = connect_timeout_s
        self.refused_hint = refused_hint
        self._eol = eol
        self._framer = LineFramer(name, eol, max_line_bytes=max_line_bytes)
        self._reader: asyncio.StreamReader | None = None
        self._writer: asyncio.StreamWriter | None = None

    def __repr__(self) -> str:
        return f"TcpLineTransport({self.host!r}, {self.port}, name={self.name!r})"

    @property
    def is_open(self) -> bool:
        return self._writer is not None and not self._writer.is_closing()

    async def open(self) -> None:
        await self.close()
        where = f"{self.host}:{self.port}"
        try:
            self._reader, self._writer = await asyncio.wait_for(
                asyncio.open_connection(self.host, self.port), self.connect_timeout_s
            )
        except TimeoutError:
            raise DeviceTimeout(
                self.name, f"no TCP connection to {where} within {self.connect_timeout_s:g} s"
            ) from None
        except ConnectionRefusedError:
            raise Disconnected(
                self.name, f"connection to {where} refused: {self.refused_hint}", code="ECONNREFUSED"
            ) from None
        except OSError as exc:
            raise Disconnected(self.name, f"cannot connect to {where}: {exc}") from None

    async def write_line(self, line: str) -> None:
        data = encode_line(self.name, line, self._eol)
        if self._writer is None or self._writer.is_closing():
            raise Disconnected(self.name, "not connected")
        try:
            self._writer.write(data)
            await self._writer.drain()
        except (ConnectionError, OSError) as exc:
            await self.close()
            raise Disconnected(self.name, f"write failed: {exc}") from None

    async def _fill(self, timeout_s: float) -> None:
        if self._reader is None:
            raise Disconnected(self.name, "not connected")
        try:
            chunk = await asyncio.wait_for(self._reader.read(self.READ_CHUNK), timeout_s)
        except TimeoutError:
            raise  # (an OSError subclass): the caller's deadline, not a broken link
        except (ConnectionError, OSError) as exc:
            await self.close()
            raise Disconnected(self.name, f"read failed: {exc}") from None
        if not chunk:
            tail = self._framer.take_all()
            await self.close()
            partial = f" (partial line {tail[-1]!a})" if tail else ""
            raise Disconnected(self.name, f"connection closed by the peer{partial}", code="EOF")
        self._framer.feed(chunk)

    async def read_line(self, timeout_s: float) -> str:
        deadline = time.monotonic() + max(0.0, timeout_s)
        while True:
            line = self._framer.pop()
            if line is not None:
                return line
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise DeviceTimeout(self.name, f"no reply within {timeout_s:.1f} s")
            try:
                await self._fill(remaining)
            except TimeoutError:
                raise DeviceTimeout(self.name, f"no reply within {timeout_s:.1f} s") from None

    async def drain_input(self) -> list[str]:
        if self._reader is None:
            raise Disconnected(self.name, "not connected")
        # What the socket already holds arrives within a scheduler turn; a short wait takes it without
        # blocking on a silent peer.
        with contextlib.suppress(TimeoutError):
            while True:
                await self._fill(0.001)
        return self._framer.take_all()

    async def close(self) -> None:
        writer, self._writer, self._reader = self._writer, None, None
        self._framer.clear()
        if writer is not None:
            writer.close()
            with contextlib.suppress(TimeoutError, ConnectionError, OSError):
                await asyncio.wait_for(writer.wait_closed(), 1.0)


# --- transcripts ----------------------------------------------------------------------------------------


@dataclass(frozen=True)
class WireEvent:
    """One wire event: ``direction`` is ``"tx"`` (host to device), ``"rx"`` (device to host) or ``"drop"``
    (stale input discarded). ``t_s`` is seconds since recording began (None when not recorded).

    ``raw=True`` (replay and fuzzing only) makes an ``rx`` event a chunk of received bytes with its own line
    ends (``line`` holds them Latin-1 decoded), fed through the :class:`LineFramer` like real input.
    """

    direction: str
    line: str
    t_s: float | None = None
    raw: bool = False

    def __post_init__(self) -> None:
        if self.direction not in DIRECTIONS:
            raise ValueError(f"wire event direction {self.direction!r} is not one of {DIRECTIONS}")


def raw_rx(data: bytes) -> WireEvent:
    """An ``rx`` event of raw received bytes (for fuzzing: framing, limits and decoding all apply)."""
    return WireEvent("rx", data.decode("latin-1"), raw=True)


@dataclass(frozen=True)
class Mark:
    """A ``@`` note (the call that produced the following events) or, with ``outcome``, its ``=`` result."""

    text: str
    outcome: bool = False


TranscriptEntry = WireEvent | Mark


def _escape(line: str) -> str:
    return line.encode("unicode_escape").decode("ascii")


def _unescape(text: str) -> str:
    return text.encode("ascii").decode("unicode_escape")


def format_transcript(entries: Iterable[TranscriptEntry], header: str = "") -> str:
    out = [f"# {h}" if h else "#" for h in header.splitlines()]
    for e in entries:
        if isinstance(e, Mark):
            out.append(f"{'=' if e.outcome else '@'} {e.text}")
        else:
            t = "-" if e.t_s is None else f"{e.t_s:.4f}"
            out.append(f"{e.direction} {t} {_escape(e.line)}")
    return "\n".join(out) + "\n"


def parse_transcript(text: str, *, source: str = "transcript") -> list[TranscriptEntry]:
    """Entries of a transcript file (comments and blank lines skipped). ValueError names the line."""
    entries: list[TranscriptEntry] = []
    for n, raw in enumerate(text.splitlines(), 1):
        if not raw or raw.startswith("#"):
            continue
        kind, _, rest = raw.partition(" ")
        if kind in ("@", "="):
            entries.append(Mark(rest, outcome=kind == "="))
        elif kind in DIRECTIONS:
            t, sep, line = rest.partition(" ")
            try:
                t_s = None if t == "-" else float(t)
                entries.append(WireEvent(kind, _unescape(line if sep else ""), t_s))
            except (ValueError, UnicodeDecodeError) as exc:
                raise ValueError(f"{source} line {n}: {exc}") from None
        else:
            raise ValueError(f"{source} line {n}: unknown entry {raw[:40]!r}")
    return entries


def wire_events(entries: Iterable[TranscriptEntry]) -> list[WireEvent]:
    return [e for e in entries if isinstance(e, WireEvent)]


@dataclass
class TranscriptRecorder:
    """Collects wire events (through :class:`RecordingTransport`) and marks; writes the transcript format."""

    entries: list[TranscriptEntry] = field(default_factory=list)
    t0: float = field(default_factory=time.monotonic)

    def record(self, direction: str, line: str) -> None:
        self.entries.append(WireEvent(direction, line, round(time.monotonic() - self.t0, 6)))

    def mark(self, note: str) -> None:
        self.entries.append(Mark(note))

    def outcome(self, text: str) -> None:
        self.entries.append(Mark(text, outcome=True))

    @property
    def events(self) -> list[WireEvent]:
        return wire_events(self.entries)

    def lines(self, direction: str) -> list[str]:
        return [e.line for e in self.events if e.direction == direction]

    def text(self, header: str = "") -> str:
        return format_transcript(self.entries, header)

    def write(self, path: str | Path, header: str = "") -> None:
        """Write to a temporary name and rename, so a reader never sees half a transcript."""
        path = Path(path)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        tmp.write_text(self.text(header), encoding="ascii")
        os.replace(tmp, path)


class RecordingTransport:
    """Any :class:`LineTransport`, with every line sent, received and drained recorded."""

    def __init__(self, inner: LineTransport, recorder: TranscriptRecorder) -> None:
        self.inner = inner
        self.recorder = recorder
        self.name = inner.name

    def __repr__(self) -> str:
        return f"RecordingTransport({self.inner!r})"

    @property
    def is_open(self) -> bool:
        return self.inner.is_open

    async def open(self) -> None:
        await self.inner.open()

    async def close(self) -> None:
        await self.inner.close()

    async def write_line(self, line: str) -> None:
        self.recorder.record("tx", line)
        await self.inner.write_line(line)

    async def read_line(self, timeout_s: float) -> str:
        line = await self.inner.read_line(timeout_s)
        self.recorder.record("rx", line)
        return line

    async def drain_input(self) -> list[str]:
        lines = await self.inner.drain_input()
        for line in lines:
            self.recorder.record("drop", line)
        return lines


# --- scripted replay ------------------------------------------------------------------------------------


class ScriptMismatch(AssertionError):
    """The driver sent a line the recorded transcript did not have at that point."""


class ScriptedTransport:
    """Replays a recorded conversation: device lines are served in order, host lines are checked.

    ``write_line`` raises :class:`ScriptMismatch` unless the next scripted event is the same ``tx`` line
    (an ``rx`` the driver never read before it is skipped only if ``lenient_rx``). ``read_line`` returns
    the next received line; when the next event is a ``tx`` line (or the script is exhausted) the device
    was silent at that point of the recording, so it raises ``DeviceTimeout`` at once instead of waiting.
    ``drain_input`` returns the ``drop`` events at this point. Received text goes through the same
    :class:`LineFramer` as the real transports (``eol``/``max_line_bytes`` as theirs).
    ``sent`` lists every line the driver wrote, in order.
    """

    def __init__(
        self,
        script: Iterable[WireEvent | tuple[str, str]],
        *,
        name: str = "scripted",
        eol: bytes = CR,
        max_line_bytes: int = MAX_LINE_BYTES,
    ) -> None:
        self.name = name
        self._script = [s if isinstance(s, WireEvent) else WireEvent(*s) for s in script]
        self._pos = 0
        self._open = False
        self._eol = eol
        self._framer = LineFramer(name, eol, max_line_bytes=max_line_bytes)
        self.sent: list[str] = []

    @property
    def is_open(self) -> bool:
        return self._open

    @property
    def remaining(self) -> list[WireEvent]:
        return self._script[self._pos :]

    @property
    def done(self) -> bool:
        return self._pos == len(self._script)

    async def open(self) -> None:
        self._open = True

    async def close(self) -> None:
        self._open = False
        self._framer.clear()

    def _next(self) -> WireEvent | None:
        return self._script[self._pos] if self._pos < len(self._script) else None

    def _require_open(self) -> None:
        if not self._open:
            raise Disconnected(self.name, "scripted transport is not open")

    async def write_line(self, line: str) -> None:
        self._require_open()
        encode_line(self.name, line, self._eol)  # the same refusals as a real transport
        self.sent.append(line)
        nxt = self._next()
        if nxt is None or nxt.direction != "tx" or nxt.line != line:
            raise ScriptMismatch(f"{self.name}: sent {line!r} at event {self._pos}, transcript has {nxt!r}")
        self._pos += 1

    async def read_line(self, timeout_s: float) -> str:
        self._require_open()
        await asyncio.sleep(0)
        while True:
            line = self._framer.pop()
            if line is not None:
                return line
            nxt = self._next()
            if nxt is None or nxt.direction != "rx":
                raise DeviceTimeout(self.name, f"transcript has no device line at event {self._pos}")
            self._pos += 1
            data = nxt.line.encode("latin-1")
            self._framer.feed(data if nxt.raw else data + self._eol)

    async def drain_input(self) -> list[str]:
        self._require_open()
        drops: list[str] = self._framer.take_all()
        while (nxt := self._next()) is not None and nxt.direction == "drop":
            drops.append(nxt.line)
            self._pos += 1
        return drops
