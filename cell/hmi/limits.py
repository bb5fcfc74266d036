"""The HMI's bounds against hostile clients, as one ASGI layer in front of the app: allowed Host names,
request bodies (413 from the Content-Length or the streamed size, before the app sees a byte), requests in
flight per client address, and the security headers on every response (pages, static files, camera images).

A few routes take a larger body (an image upload of the Recipes area, ``max_upload_bytes``): their body is not
read here but streamed to the app, counted as it streams, and cut off with :class:`BodyTooLarge` at the limit,
so the app can spool it to a file without holding it in memory or reading past the limit.

Header sizes are bounded here and below this layer, by the HTTP parser (``cell.hmi.server``), for headers
that trickle in. Each refusal costs a
few microseconds of the event loop, so a flood of them cannot delay the runner's safe points.
"""

from __future__ import annotations

import re
import time
from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass

import structlog

log = structlog.get_logger("cell.hmi")

SECURITY_HEADERS = {
    "Content-Security-Policy": "default-src 'self'; img-src 'self'; style-src 'self'; script-src 'self'; "
    "frame-ancestors 'none'; form-action 'self'",
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "same-origin",
    "Cache-Control": "no-store",
}
LOG_WINDOW_S = 60.0
_RAW_HEADERS = [(k.lower().encode("latin-1"), v.encode("latin-1")) for k, v in SECURITY_HEADERS.items()]


@dataclass(frozen=True)
class Bounds:
    """``hosts``: Host names accepted besides the server's own address (and the loopback names when it binds
    loopback or every address), e.g. the name the plant's DNS gives the cell PC."""

    hosts: frozenset[str] = frozenset()
    max_body_bytes: int = 16 * 1024
    max_requests_per_client: int = 16
    max_header_bytes: int = 16 * 1024
    max_upload_bytes: int = 8 * 1024 * 1024  # the body of an upload route (an image of a few MB)


def allowed_hosts(listen_host: str, port: int, extra: Iterable[str] = ()) -> frozenset[str]:
    """The Host values a browser sends for this server: the bound address, the loopback names when it binds
    loopback (or every address), and the configured names; each with and without the port."""
    names = {listen_host.lower(), *(h.lower() for h in extra)}
    if listen_host in ("127.0.0.1", "::1", "localhost", "0.0.0.0", "::"):
        names |= {"127.0.0.1", "localhost", "::1"}
    names -= {"0.0.0.0", "::"}
    out = set()
    for n in names:
        bare = f"[{n}]" if ":" in n and not n.startswith("[") else n
        out |= {bare, f"{bare}:{port}"}
    return frozenset(out)


class _TooLarge(Exception):
    pass


class BodyTooLarge(Exception):
    """Raised by ``receive()`` of an upload route when the body streams past its limit (the app answers 413)."""

    def __init__(self, limit: int) -> None:
        super().__init__(f"request body over {limit} bytes")
        self.limit = limit


class Bounded:
    """ASGI middleware: ``Bounded(app, bounds)``. The server's own address comes from each request's scope
    (the port of a ``port=0`` server is known only once bound). ``upload_paths``: regular expressions of the
    POST paths whose body may be up to ``bounds.max_upload_bytes``, streamed to the app."""

    def __init__(
        self, app, bounds: Bounds, *, upload_paths: tuple[str, ...] = (), clock=time.monotonic
    ) -> None:
        self.app = app
        self.bounds = bounds
        self._uploads = [re.compile(p) for p in upload_paths]
        self.in_flight: Counter[str] = Counter()
        self._clock = clock
        self._logged: dict[tuple[int, str], float] = {}  # (status, client) -> when last logged
        self._hosts: dict[tuple, frozenset[str]] = {}  # the server's (host, port) -> the Host values allowed

    def _refusal(self, status: int, client: str, text: str):
        """A refusal is logged once per minute per status and client: a flood does not flood the log."""
        now = self._clock()
        if len(self._logged) > 1000:
            self._logged = {k: t for k, t in self._logged.items() if now - t < LOG_WINDOW_S}
        if now - self._logged.get((status, client), -LOG_WINDOW_S) >= LOG_WINDOW_S:
            self._logged[(status, client)] = now
            log.warning("hmi.request_refused", status=status, reason=text, client=client)
        return _refuse(status, text)

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        client = scope["client"][0] if scope.get("client") else "?"
        headers = dict(scope["headers"])  # the last of a repeated header wins; fine for the ones checked
        host = headers.get(b"host", b"").decode("latin-1").lower()
        server = tuple(scope.get("server") or ("", 0))
        if server not in self._hosts:
            self._hosts[server] = allowed_hosts(str(server[0]), int(server[1]), self.bounds.hosts)
        if host not in self._hosts[server]:
            # DNS rebinding: a page of evil.example served at our address must not reach us
            await self._refusal(421, client, "unknown host name")(send)
            return
        if self.in_flight[client] >= self.bounds.max_requests_per_client:
            await self._refusal(429, client, "too many requests in flight from this address")(send)
            return
        if sum(len(k) + len(v) for k, v in scope["headers"]) > self.bounds.max_header_bytes:
            # the parser bounds headers that trickle in; a block that came whole is measured here
            await self._refusal(431, client, "request headers too large")(send)
            return
        self.in_flight[client] += 1
        try:
            await self._bounded(scope, receive, send, headers, client)
        finally:
            self.in_flight[client] -= 1
            if self.in_flight[client] <= 0:
                del self.in_flight[client]

    def _is_upload(self, scope) -> bool:
        return scope["method"] == "POST" and any(p.fullmatch(scope["path"]) for p in self._uploads)

    async def _bounded(self, scope, receive, send, headers, client: str) -> None:
        upload = self._is_upload(scope)
        limit = self.bounds.max_upload_bytes if upload else self.bounds.max_body_bytes
        length = headers.get(b"content-length")
        if length is not None:
            try:
                n = int(length)
            except ValueError:
                await self._refusal(400, client, "bad Content-Length")(send)
                return
            if n > limit:
                # answered before the body is read; the server then closes the connection
                await self._refusal(413, client, f"request body over {limit} bytes")(send)
                return
        if upload:  # streamed on to the app, counted; the app spools it (never held in memory whole)
            await self.app(scope, _counted(receive, limit), self._with_headers(send))
            return
        # Read the (small) body here, counting what streams in without a Content-Length, then replay it.
        try:
            body = await _read_body(receive, limit) if scope["method"] not in ("GET", "HEAD") else None
        except _TooLarge:
            await self._refusal(413, client, f"request body over {limit} bytes")(send)
            return
        if body is not None:
            replayed = False

            async def replay():
                nonlocal replayed
                if replayed:
                    return await receive()  # http.disconnect, when the client goes
                replayed = True
                return {"type": "http.request", "body": body, "more_body": False}

            app_receive = replay
        else:
            app_receive = receive

        await self.app(scope, app_receive, self._with_headers(send))

    @staticmethod
    def _with_headers(send):
        async def send_with_headers(message):
            if message["type"] == "http.response.start":
                have = {k.lower() for k, _ in message.get("headers", [])}
                extra = [(k, v) for k, v in _RAW_HEADERS if k not in have]
                message = {**message, "headers": [*message.get("headers", []), *extra]}
            await send(message)

        return send_with_headers


def _counted(receive, limit: int):
    """``receive`` that raises :class:`BodyTooLarge` once the body has streamed past ``limit`` bytes."""
    size = 0

    async def counted():
        nonlocal size
        message = await receive()
        if message["type"] == "http.request":
            size += len(message.get("body", b""))
            if size > limit:
                raise BodyTooLarge(limit)
        return message

    return counted


async def _read_body(receive, limit: int) -> bytes:
    chunks, size = [], 0
    while True:
        message = await receive()
        if message["type"] == "http.disconnect":
            break
        chunk = message.get("body", b"")
        size += len(chunk)
        if size > limit:
            raise _TooLarge
        chunks.append(chunk)
        if not message.get("more_body", False):
            break
    return b"".join(chunks)


def _refuse(status: int, text: str):
    """The ASGI reply (``await _refuse(...)(send)``): plain text, and the connection closed after it."""
    body = text.encode()

    async def reply(send) -> None:
        await send(
            {
                "type": "http.response.start",
                "status": status,
                "headers": [
                    (b"content-type", b"text/plain; charset=utf-8"),
                    (b"content-length", str(len(body)).encode()),
                    (b"connection", b"close"),
                    *_RAW_HEADERS,
                ],
            }
        )
        await send({"type": "http.response.body", "body": body})

    return reply
