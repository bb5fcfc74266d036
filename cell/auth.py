"""Who may look and who may command: the users of the cell config (``users:``), checked alike by the web HMI
and the OPC UA server.

Passwords are stored as scrypt hashes (``scrypt:N:r:p:salt:hash``, made by :func:`hash_password` /
``cell hmi hash-password``); the config never holds a password. Roles: ``operator`` commands (PackML
commands, mode, the physical actions, acknowledgements), ``viewer`` only reads.
"""

from __future__ import annotations

import hashlib
import hmac
import secrets
from collections.abc import Sequence
from dataclasses import dataclass

ROLES = ("operator", "viewer")
_N, _R, _P = 2**14, 8, 1  # scrypt cost: ~20 ms per check on one core, 16 MiB


@dataclass(frozen=True)
class User:
    name: str
    role: str

    @property
    def may_command(self) -> bool:
        return self.role == "operator"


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
