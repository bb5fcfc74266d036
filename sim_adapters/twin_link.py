"""Sharing one digital twin between simulator processes: a ``multiprocessing`` manager on a Unix socket.

The manager speaks pickle, so whoever can connect can run code in the serving process and, through the
proxies, in every client. It is therefore closed to everyone but the user who serves it:

* a fresh random key per serve, written next to the socket (``<socket>.key``, mode 0600, created exclusively:
  an existing file is never reused or overwritten); clients read it and refuse a key file that is not a
  regular file of their own user with no group or other permissions;
* the socket itself is created with mode 0600.

There is no fixed key in the program. Kept free of the twin's own imports (renderer, vision) so a camera,
robot or I/O simulator that only talks to a twin served elsewhere starts quickly.
"""

from __future__ import annotations

import contextlib
import os
import secrets
import stat
import threading
from multiprocessing.managers import BaseManager
from pathlib import Path
from typing import Any

KEY_SUFFIX = ".key"


class TwinLinkError(PermissionError):
    """The twin's key file is missing, foreign or readable by others: the link is refused."""


class _TwinManager(BaseManager):
    pass


def key_path(address: str) -> Path:
    return Path(address + KEY_SUFFIX)


def _new_key(address: str) -> bytes:
    key = secrets.token_bytes(32)
    path = key_path(address)
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o600)
    except FileExistsError:
        raise TwinLinkError(
            f"{path} exists: another twin is served here, or a stale key (remove it)"
        ) from None
    with os.fdopen(fd, "wb") as fh:
        fh.write(key.hex().encode())
    return key


def read_key(address: str) -> bytes:
    """The key of the twin served at ``address``; refuses a key file anyone but this user could have written
    or can read."""
    path = key_path(address)
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        raise TwinLinkError(f"{path}: no key file (is a twin served at {address}?)") from None
    if not stat.S_ISREG(st.st_mode) or st.st_uid != os.getuid() or st.st_mode & 0o077:
        raise TwinLinkError(f"{path}: must be a regular file of this user with mode 0600")
    return bytes.fromhex(path.read_text(encoding="ascii").strip())


def remove_twin_files(address: str) -> None:
    """Remove the socket and the key of a twin served by this user (never another user's files)."""
    for path in (Path(address), key_path(address)):
        with contextlib.suppress(FileNotFoundError):
            st = os.lstat(path)
            if st.st_uid == os.getuid() and (stat.S_ISSOCK(st.st_mode) or stat.S_ISREG(st.st_mode)):
                path.unlink()


def stop_twin(server, address: str) -> None:
    """Stop serving: end the accept loop, remove the socket (through the listener's own finalizer, which then
    does not run again at exit) and the key."""
    stop_event = getattr(server, "stop_event", None)
    if stop_event is not None:
        stop_event.set()
    # The manager's accept loop spins on a closed listener, so the socket stays open until this process exits;
    # removing its path is what makes it unreachable.
    unlink = getattr(getattr(getattr(server, "listener", None), "_listener", None), "_unlink", None)
    with contextlib.suppress(FileNotFoundError):
        if callable(unlink):
            unlink()
    remove_twin_files(address)


def serve_twin(twin: Any, address: str):
    """Serve ``twin`` on the Unix socket ``address`` from a daemon thread, with a fresh key; returns the server
    (:func:`stop_twin` ends it and cleans up)."""

    class _Serving(BaseManager):
        pass

    _Serving.register("get_twin", callable=lambda: twin)
    key = _new_key(address)
    old_umask = os.umask(0o177)  # the socket is created 0600
    try:
        server = _Serving(address=address, authkey=key).get_server()
    except BaseException:
        key_path(address).unlink(missing_ok=True)
        raise
    finally:
        os.umask(old_umask)

    def serve() -> None:
        with contextlib.suppress(SystemExit):  # serve_forever ends with sys.exit(0) once stopped
            server.serve_forever()

    threading.Thread(target=serve, name="twin-server", daemon=True).start()
    return server


def connect_twin(address: str) -> Any:
    """A proxy of the twin served at ``address``; its methods run in the serving process."""
    _TwinManager.register("get_twin")
    manager = _TwinManager(address=address, authkey=read_key(address))
    manager.connect()
    return manager.get_twin()
