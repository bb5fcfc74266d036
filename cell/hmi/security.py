"""Logins of the web HMI: server-side sessions behind an HttpOnly, SameSite=Strict cookie, a CSRF token per
session that every state-changing POST must carry, and a same-origin check of POSTs.

The session store is in memory (a restart logs everyone out, which is what a cell restart should do).
"""

from __future__ import annotations

import hmac
import secrets
import time
from dataclasses import dataclass
from urllib.parse import urlsplit

from cell.auth import User

COOKIE = "cell_session"


@dataclass
class Session:
    user: User
    csrf: str
    expires_s: float  # monotonic


class Sessions:
    def __init__(self, timeout_s: float, clock=time.monotonic) -> None:
        self.timeout_s = timeout_s
        self._clock = clock
        self._by_id: dict[str, Session] = {}

    def create(self, user: User) -> str:
        sid = secrets.token_urlsafe(32)
        self._by_id[sid] = Session(user, secrets.token_urlsafe(32), self._clock() + self.timeout_s)
        return sid

    def get(self, sid: str | None) -> Session | None:
        s = self._by_id.get(sid or "")
        if s is None:
            return None
        if s.expires_s < self._clock():
            del self._by_id[sid]
            return None
        return s

    def drop(self, sid: str | None) -> None:
        self._by_id.pop(sid or "", None)


def csrf_ok(session: Session | None, token: str | None) -> bool:
    return session is not None and token is not None and hmac.compare_digest(session.csrf, token)


def same_origin(headers, host: str | None) -> bool:
    """A POST from another site is refused: its Origin (or, lacking that, Referer) must name this host.
    Browsers send one of them on every cross-site POST; a request with neither comes from a non-browser
    client, which the CSRF token still has to pass."""
    origin = headers.get("origin") or headers.get("referer")
    if not origin:
        return True
    if origin == "null":
        return False
    return urlsplit(origin).netloc == host


def own_path(referer: str | None, pages: tuple[str, ...]) -> str:
    """Where a plain form post is sent back to: the path of its Referer when that is one of the HMI's pages
    (``/``, ``/PAGE``, ``/parts/ID``, ``/recipes/NAME``), else ``/``. Never another site: ``//evil.example/x`` is a path a
    browser reads as a host."""
    path = urlsplit(referer or "/").path
    parts = path.split("/")
    ok = (
        path == "/"
        or (len(parts) == 2 and parts[1] in pages)
        or (len(parts) == 3 and parts[1] in ("parts", "recipes") and parts[2] not in ("", ".", ".."))
    )
    return path if ok and "\\" not in path else "/"
