"""How often a running event loop came round while a test awaited something: proof that the awaited work ran
elsewhere (a thread, a process) and the loop went on meanwhile."""

from __future__ import annotations

import asyncio
import contextlib


class LoopTicks:
    """``async with LoopTicks(period_s) as ticks: await work()``; then ``ticks.count`` is how many times a task
    of the loop ran (once per ``period_s``, or per turn of the loop with 0)."""

    def __init__(self, period_s: float = 0.0) -> None:
        self.period_s = period_s
        self.count = 0
        self._task: asyncio.Task | None = None

    async def _tick(self) -> None:
        while True:
            self.count += 1
            await asyncio.sleep(self.period_s)

    async def __aenter__(self) -> LoopTicks:
        self._task = asyncio.create_task(self._tick())
        return self

    async def __aexit__(self, *exc: object) -> None:
        self._task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await self._task
