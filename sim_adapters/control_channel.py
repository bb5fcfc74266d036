"""The simulators' network control channel: JSON lines on a loopback TCP port, each carrying the run's token.

A simulator that opens a control port (``anyfeed_sim``, ``vplus_sim``) makes a fresh random token when it
starts and tells only its parent: in its JSON ready line on stdout (``"control_token"``, a pipe the parent
holds) and, with ``--control-token-file PATH``, in a new file of mode 0600 (created exclusively, never an
existing path; removed again at exit). Every control line is a JSON object with ``"token"``; a line without
the right token is answered ``{"ok": false, "error": "control: missing or wrong token"}`` and the connection
is closed, so knobs and shutdown need the token, not just a reachable port. The port binds 127.0.0.1 only.

The camera and I/O simulators (``gige_sim``, ``modbus_sim``) take their knobs on stdin: only the process
that started them holds that pipe, so they need no token.

A parent sends a knob with :func:`send_control` (``port``, ``token``, the JSON object without the token).
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import inspect
import json
import os
import secrets
import socket
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import Any

import structlog

LOOPBACK = "127.0.0.1"
TOKEN_FIELD = "control_token"
REFUSED = {"ok": False, "error": "control: missing or wrong token"}
#: Longest control line read (the largest knob is a few numbers).
MAX_LINE_BYTES = 16 * 1024

log = structlog.get_logger("sim.control")

Handler = Callable[[dict[str, Any]], dict[str, Any] | Awaitable[dict[str, Any]]]


def new_token() -> str:
    return secrets.token_hex(16)


def write_token_file(path: str | Path, token: str) -> Path:
    """Write ``token`` to a new file at ``path`` (mode 0600; an existing path is refused, symlinks too)."""
    p = Path(path)
    try:
        fd = os.open(p, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o600)
    except FileExistsError:
        raise FileExistsError(f"{p}: exists; the control token goes only into a new file") from None
    with os.fdopen(fd, "w", encoding="ascii") as fh:
        fh.write(token + "\n")
    return p


def remove_token_file(path: Path | None, token: str) -> None:
    """Remove the token file this process wrote (only while it still holds this run's token)."""
    if path is None:
        return
    with contextlib.suppress(OSError):
        if not path.is_symlink() and path.read_text(encoding="ascii").strip() == token:
            path.unlink()


def token_ok(message: dict[str, Any], token: str) -> bool:
    given = message.get("token")
    return isinstance(given, str) and hmac.compare_digest(given.encode(), token.encode())


async def start_control_server(
    handler: Handler, token: str, port: int = 0, *, name: str = "sim"
) -> asyncio.base_events.Server:
    """Serve ``handler`` on ``127.0.0.1:port``: it gets each authenticated JSON object (token removed) and
    returns the JSON reply; a ``ValueError``/``TypeError``/``KeyError`` it raises is answered as an error."""
    bound = log.bind(sim=name)

    async def handle(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        peer = writer.get_extra_info("peername")
        try:
            while line := await reader.readline():
                try:
                    message = json.loads(line)
                except ValueError:
                    message = None
                if not isinstance(message, dict) or not token_ok(message, token):
                    bound.warning("control.refused", peer=str(peer))
                    writer.write((json.dumps(REFUSED) + "\n").encode())
                    await writer.drain()
                    return
                message.pop("token")
                try:
                    reply = handler(message)
                    if inspect.isawaitable(reply):
                        reply = await reply
                except (ValueError, TypeError, KeyError) as exc:
                    reply = {"ok": False, "error": str(exc)}
                writer.write((json.dumps(reply) + "\n").encode())
                await writer.drain()
        except (ConnectionError, OSError, ValueError):  # ValueError: a line over the reader's limit
            pass  # the peer went away or overran the line limit: this connection ends, the server goes on
        finally:
            writer.close()

    return await asyncio.start_server(handle, LOOPBACK, port, reuse_address=True, limit=MAX_LINE_BYTES)


def send_control(
    port: int, token: str, payload: dict[str, Any] | str, *, timeout_s: float = 5.0
) -> dict[str, Any]:
    """Send one control object (a dict, or its JSON text) to the simulator on ``127.0.0.1:port``; its reply."""
    message = json.loads(payload) if isinstance(payload, str) else dict(payload)
    if not isinstance(message, dict):
        raise ValueError("a control message is a JSON object")
    message["token"] = token
    with socket.create_connection((LOOPBACK, int(port)), timeout=timeout_s) as s:
        s.sendall(json.dumps(message).encode() + b"\n")
        reply = s.makefile("r", encoding="utf-8").readline()
    if not reply:
        raise ConnectionError(f"control port {port}: no reply")
    return json.loads(reply)


def add_token_file_argument(parser) -> None:
    parser.add_argument(
        "--control-token-file",
        metavar="PATH",
        help="also write the control channel's token to this new file (mode 0600) for the parent",
    )
