"""Round trips of the real V+ adapter (``adapters.vplus``) over loopback TCP against either V+ server: the
protocol simulator ``sim_adapters.vplus_sim`` or cellserver.V2 run by the interpreter ``sim_adapters.vplus_vm``.
"""

from __future__ import annotations

import asyncio
import logging
import math
import statistics
import time
from typing import Any

import structlog

from adapters.protocols import Pose
from adapters.vplus import VPlusRobot
from sim_adapters.vplus_sim import VPlusSim
from sim_adapters.vplus_vm import VPlusVM

__all__ = ["bench_roundtrip"]


def _summary(samples_s: list[float]) -> tuple[float, float]:
    ms = sorted(s * 1000.0 for s in samples_s)
    p95 = ms[min(len(ms) - 1, int(math.ceil(0.95 * len(ms))) - 1)]
    return statistics.median(ms), p95


async def _bench(n: int, interpreter: bool) -> dict:
    sim: Any = VPlusVM(time_scale=0.0) if interpreter else VPlusSim(time_scale=0.0)
    await sim.start()
    robot = VPlusRobot("127.0.0.1", sim.port)
    try:
        await robot.connect()
        pose_s, move_s = [], []
        for _ in range(n):
            t = time.perf_counter()
            await robot.pose()
            pose_s.append(time.perf_counter() - t)
        targets = (Pose(400.0, 0.0, 300.0), Pose(450.0, 50.0, 250.0))
        for i in range(n):
            t = time.perf_counter()
            await robot.move_to(targets[i % 2])
            move_s.append(time.perf_counter() - t)
    finally:
        await robot.close()
        await sim.stop()
    pose_med, pose_p95 = _summary(pose_s)
    move_med, move_p95 = _summary(move_s)
    return {
        "n": n,
        "get_pose_median_ms": round(pose_med, 3),
        "get_pose_p95_ms": round(pose_p95, 3),
        "move_break_median_ms": round(move_med, 3),
        "move_break_p95_ms": round(move_p95, 3),
    }


def bench_roundtrip(n: int = 200, *, interpreter: bool = False) -> dict:
    """Round trips through the real adapter over loopback TCP at ``time_scale=0``: ``get_pose`` and
    ``move_to`` + ``break``. Returns median/p95 in ms (adapter and simulator share one event loop; with
    ``interpreter`` the server is cellserver.V2 in ``sim_adapters.vplus_vm``, on a thread of its own)."""
    if n < 1:
        raise ValueError(f"n = {n} must be >= 1")
    # Per-line debug logs would dominate a sub-millisecond round trip: measure with warnings only and put
    # the caller's logging configuration back afterwards.
    saved = structlog.get_config()
    structlog.configure(wrapper_class=structlog.make_filtering_bound_logger(logging.WARNING))
    try:
        return asyncio.run(_bench(n, interpreter))
    finally:
        structlog.configure(**saved)
