"""The hub as the HMI sees it from its own thread: snapshots built on the runner's loop (consistent, and at
most :data:`SNAPSHOT_MAX_RATE_HZ` of them whatever the clients ask), waits woken from the runner's loop, and
commands and operator actions handed to the runner's loop, where the hub queues them for its safe points."""

from __future__ import annotations

import asyncio
import contextlib
import threading
import time

from cell.core.packml import Command, UnitMode
from cell.ports.hub import Hub
from cell.ports.snapshot import PackTags

#: Snapshots built per second at most for the HMI (unless something changed): a flood of page loads and
#: /api/packtags requests costs the runner's loop at most this many.
SNAPSHOT_MAX_RATE_HZ = 10.0
_CALL_TIMEOUT_S = 10.0


class HubBridge:
    """``Hub``'s face for a client in another thread (the web HMI): ``snapshot``, ``wait``, ``command``,
    ``physical``. ``controller`` is for reads of what the runner replaces whole (the last images, the lot's
    settings); nothing calls the controller through it."""

    def __init__(self, hub: Hub, runner_loop: asyncio.AbstractEventLoop) -> None:
        self._hub = hub
        self._loop = runner_loop
        self.controller = hub.controller
        self._lock = threading.Lock()
        self._cached: tuple[int, float, PackTags] | None = None  # (version, built at, snapshot)
        self._waiters: set[tuple[asyncio.AbstractEventLoop, asyncio.Event]] = set()
        hub.listeners.append(self._changed)  # called on the runner's loop

    @property
    def version(self) -> int:
        return self._hub.version

    def _run(self, fn, *args):
        """``fn(*args)`` on the runner's loop; its result here (this thread waits, the runner does not)."""

        async def call():
            return fn(*args)

        return asyncio.run_coroutine_threadsafe(call(), self._loop).result(_CALL_TIMEOUT_S)

    def snapshot(self) -> PackTags:
        with self._lock:
            cached = self._cached
            now = time.monotonic()
            if (
                cached is not None
                and cached[0] == self._hub.version
                and now - cached[1] < 1 / SNAPSHOT_MAX_RATE_HZ
            ):
                return cached[2]
            tags = self._run(self._hub.snapshot)
            self._cached = (self._hub.version, now, tags)
            return tags

    def _changed(self) -> None:
        for loop, event in list(self._waiters):
            with contextlib.suppress(RuntimeError):  # that loop has closed
                loop.call_soon_threadsafe(event.set)

    async def wait(self, version: int, timeout_s: float | None = None) -> int:
        """As :meth:`Hub.wait`, in the caller's loop."""
        if self._hub.version != version:
            return self._hub.version
        waiter = (asyncio.get_running_loop(), asyncio.Event())
        self._waiters.add(waiter)
        try:
            if self._hub.version == version:
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(waiter[1].wait(), timeout_s)
        finally:
            self._waiters.discard(waiter)
        return self._hub.version

    async def command(self, cmd: Command | UnitMode, source: str) -> str | None:
        future = asyncio.run_coroutine_threadsafe(self._hub.command(cmd, source), self._loop)
        return await asyncio.wrap_future(future)

    def physical(self, action: str, source: str, *args) -> None:
        self._run(self._hub.physical, action, source, *args)
