"""Who may look and who may command: the users of the cell config (``users:``), checked alike by the web HMI
and the OPC UA server.

Passwords are stored as scrypt hashes (``scrypt:N:r:p:salt:hash``, made by :func:`hash_password` /
``cell hmi hash-password``); the config never holds a password. What each role may do is the table
:data:`RIGHTS`: ``operator`` commands (PackML commands, mode, the physical actions, acknowledgements) and
queues and cancels production orders, ``engineer`` authors, qualifies and approves recipes (the HMI's Recipes
area) but commands nothing, ``viewer`` only reads. ``python -m cell.auth`` prints the table.
"""

from __future__ import annotations

import hashlib
import hmac
import secrets
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

#: Each right: what it lets a user do, and how a refusal to someone without it reads.
RIGHT_TEXT: dict[str, tuple[str, str]] = {
    "command": (
        "command the cell (PackML commands, mode, the physical actions, acknowledgements)",
        "the cell is commanded by an operator",
    ),
    "order": (
        "queue and cancel production orders (the Lot page, the MES API, cell lot start / cancel)",
        "orders are given and cancelled by an operator",
    ),
    "author": (
        "author, qualify and approve recipes (the Recipes area)",
        "recipes are changed by an engineer",
    ),
}
#: role -> its rights. One table of who may do what, read by the HMI, the MES API and OPC UA.
RIGHTS: dict[str, frozenset[str]] = {
    "operator": frozenset({"command", "order"}),
    "engineer": frozenset({"author"}),
    "viewer": frozenset(),
}
ROLES = tuple(RIGHTS)


def format_rights() -> str:
    """:data:`RIGHTS` as a table, one row per right (``python -m cell.auth``)."""
    return "\n".join(
        f"{right:<8} {', '.join(r for r in ROLES if right in RIGHTS[r]) or '-':<10} {what}"
        for right, (what, _) in RIGHT_TEXT.items()
    )


_N, _R, _P = 2**14, 8, 1  # scrypt cost: ~20 ms per check on one core, 16 MiB


@dataclass(frozen=True)
class User:
    name: str
    role: str

    def may(self, right: str) -> bool:
        """Whether this user's role has ``right`` (a key of :data:`RIGHT_TEXT`)."""
        if right not in RIGHT_TEXT:
            raise KeyError(f"no right {right!r} (rights: {', '.join(RIGHT_TEXT)})")
        return right in RIGHTS[self.role]

    @property
    def may_command(self) -> bool:
        return self.may("command")

    @property
    def may_order(self) -> bool:
        """Queue and cancel production orders (an operator's right)."""
        return self.may("order")

    @property
    def may_author(self) -> bool:
        """Edit, qualify and approve recipes (an engineer's right, not an operator's)."""
        return self.may("author")


def hash_password(password: str, *, salt: bytes | None = None) -> str:
    salt = salt if salt is not None else secrets.token_bytes(16)
    digest = hashlib.scrypt(password.encode(), salt=salt, n=_N, r=_R, p=_P, dklen=32)
    return f"scrypt:{_N}:{_R}:{_P}:{salt.hex()}:{digest.hex()}"


def verify_password(password: str, stored: str) -> bool:
    try:
        _, n, r, p, salt, digest = stored.split(":")
        got = hashlib.scrypt(
            password.encode(), salt=bytes.fromhex(salt), n=int(n), r=int(r), p=int(p), dklen=len(digest) // 2
        )
    except (ValueError, TypeError):
        return False
    return hmac.compare_digest(got.hex(), digest)


class Users:
    """The configured users (``cfg.users``: objects with ``name``, ``role``, ``password_hash``)."""

    def __init__(self, entries: Sequence) -> None:
        self._entries = {e.name: e for e in entries}

    def __bool__(self) -> bool:
        return bool(self._entries)

    def may_command(self, name: str | None) -> bool:
        entry = self._entries.get(name or "")
        return entry is not None and User(entry.name, entry.role).may_command

    def check(self, name: str | None, password: str | None) -> User | None:
        """The user if ``name`` / ``password`` match, else None (same work for an unknown name)."""
        entry = self._entries.get(name or "")
        ok = verify_password(
            password or "", entry.password_hash if entry else hash_password("", salt=b"x" * 16)
        )
        return User(entry.name, entry.role) if entry is not None and ok else None


def clip(text: str | None, n: int = 32) -> str | None:
    """A client-supplied field as logged: at most ``n`` characters (a 10 MB user name is not 10 MB of log)."""
    if text is None or len(text) <= n:
        return text
    return f"{text[:n]}...(+{len(text) - n})"


class LoginThrottle:
    """Failed logins counted per user name and per client address (the HMI's, the OPC UA server's).

    After ``max_failures`` failures within ``window_s`` the name, or the address, is locked for ``lockout_s``:
    its attempts are refused without checking the password (no scrypt work, no guessing). A success clears the
    name's count. :meth:`failed` says when a lockout begins, so that the caller logs it once per window.
    """

    MAX_KEYS = 10_000  # bounded memory under a flood of invented names

    def __init__(
        self,
        max_failures: int = 5,
        window_s: float = 60.0,
        lockout_s: float = 60.0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.max_failures, self.window_s, self.lockout_s = max_failures, window_s, lockout_s
        self._clock = clock
        self._failures: dict[str, list[float]] = {}
        self._locked_until: dict[str, float] = {}

    @staticmethod
    def _keys(user: str | None, client: str | None) -> list[str]:
        keys = [f"user:{clip(user or '', 64)}"]
        if client:
            keys.append(f"addr:{client}")
        return keys

    def locked(self, user: str | None, client: str | None) -> float:
        """Seconds left of a lockout of this name or address (0.0: not locked)."""
        now = self._clock()
        return max([0.0] + [self._locked_until.get(k, 0.0) - now for k in self._keys(user, client)])

    def failed(self, user: str | None, client: str | None) -> list[str]:
        """Count a failure; returns the keys (``user:NAME`` / ``addr:IP``) whose lockout it starts."""
        now = self._clock()
        self._prune(now)
        started = []
        for key in self._keys(user, client):
            times = [t for t in self._failures.get(key, []) if now - t < self.window_s] + [now]
            self._failures[key] = times
            if len(times) >= self.max_failures and self._locked_until.get(key, 0.0) <= now:
                self._locked_until[key] = now + self.lockout_s
                self._failures[key] = []
                started.append(key)
        return started

    def succeeded(self, user: str | None) -> None:
        self._failures.pop(f"user:{clip(user or '', 64)}", None)

    def _prune(self, now: float) -> None:
        if len(self._failures) + len(self._locked_until) < self.MAX_KEYS:
            return
        self._failures = {k: v for k, v in self._failures.items() if v and now - v[-1] < self.window_s}
        self._locked_until = {k: t for k, t in self._locked_until.items() if t > now}
        while len(self._failures) >= self.MAX_KEYS:  # still full: forget the oldest
            self._failures.pop(next(iter(self._failures)))


if __name__ == "__main__":
    print(format_rights())
