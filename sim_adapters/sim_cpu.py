"""CPU time the simulator spends on the cell's behalf (rendering, part physics), per kind of work.

The twin meters its own methods with :func:`metered`; ``cell bench lot`` divides the totals by the parts
made to state what a simulated part costs. Thread CPU time: the close-up renders in the twin's own thread,
and the rest of the process (the cell, its vision, its trace) is not counted.
"""

from __future__ import annotations

import functools
import threading
import time
from dataclasses import dataclass, field


@dataclass
class SimCpu:
    """Seconds of thread CPU and calls, by kind of work (``render_feeder``, ``render_closeup``, ...)."""

    seconds: dict[str, float] = field(default_factory=dict)
    calls: dict[str, int] = field(default_factory=dict)
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    def add(self, kind: str, seconds: float) -> None:
        with self._lock:
            self.seconds[kind] = self.seconds.get(kind, 0.0) + seconds
            self.calls[kind] = self.calls.get(kind, 0) + 1

    def snapshot(self) -> dict[str, tuple[float, int]]:
        """kind -> (seconds, calls), a copy."""
        with self._lock:
            return {k: (s, self.calls[k]) for k, s in self.seconds.items()}


def metered(kind: str):
    """Decorate a method of an object with a ``sim_cpu`` (:class:`SimCpu`): its thread CPU time is added
    under ``kind``. Calls nested in another metered call are counted in both, so kinds must not nest."""

    def wrap(method):
        @functools.wraps(method)
        def run(self, *args, **kwargs):
            t0 = time.thread_time()
            try:
                return method(self, *args, **kwargs)
            finally:
                self.sim_cpu.add(kind, time.thread_time() - t0)

        return run

    return wrap
