"""Wall time per named stage of a vision call, for the stage profile of ``cell bench vision``.

A function that takes ``stages: Stages | None`` calls :meth:`Stages.lap` after each stage; with None it costs
nothing. Times accumulate over calls, so a profile is the sum over many frames divided by their number.
"""

from __future__ import annotations

import time


class Stages:
    def __init__(self) -> None:
        self.total_ms: dict[str, float] = {}
        self.calls = 0
        self._t = 0.0

    def start(self) -> None:
        self.calls += 1
        self._t = time.perf_counter()

    def lap(self, name: str) -> None:
        t = time.perf_counter()
        self.total_ms[name] = self.total_ms.get(name, 0.0) + (t - self._t) * 1e3
        self._t = t

    def mean_ms(self) -> dict[str, float]:
        """Mean time per call of each stage, in the order the stages ran."""
        n = max(self.calls, 1)
        return {k: round(v / n, 3) for k, v in self.total_ms.items()}
