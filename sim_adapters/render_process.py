"""Renders the twin's camera frames in a process of its own, so the simulator's rendering runs on another
core than the cell it feeds (a real cell's cameras and their scenes are no load on the cell's computer).

Two worker processes (``spawn``: the cell has threads when its twin starts, and a forked child would inherit
their locks), one for the feeder's frames and one for close-ups, each taking its jobs in the order they are
submitted. The first owns the render noise generator, continuing from the state
of the twin's own, and the feeder frames and empty-fixture frames draw from it in that order,
so a frame is the very image the in-process twin would render. Close-ups draw from a generator of their own
per part, as in-process. Each job returns its image and the worker's CPU seconds for it (the twin's
``sim_cpu`` meters them under the same kinds as in-process).
"""

from __future__ import annotations

import multiprocessing
import time
from concurrent.futures import Future, ProcessPoolExecutor

import numpy as np

#: the worker process's render noise generator (set by _start in the worker; the parent never has one)
_worker_rng: list[np.random.Generator] = []


def _start(rng_state: dict) -> None:
    import sim_adapters.render  # noqa: F401 - imported once here, not inside the first timed frame

    rng = np.random.default_rng()
    rng.bit_generator.state = rng_state
    _worker_rng.append(rng)


def _feeder(poses, geometry, px_per_mm, lighting, size_rc) -> tuple[np.ndarray, float]:
    from sim_adapters.render import render_feeder

    t0 = time.process_time()
    img, _truth = render_feeder(
        poses, geometry, px_per_mm=px_per_mm, lighting=lighting, size_rc=size_rc, rng=_worker_rng[0]
    )
    return img, time.process_time() - t0


def _empty_fixture() -> tuple[np.ndarray, float]:
    from sim_adapters.render import render_empty_fixture

    t0 = time.process_time()
    return render_empty_fixture(_worker_rng[0]), time.process_time() - t0


def _closeup(geometry, defects, px_per_mm, rotation_deg, seed, uid) -> tuple[np.ndarray, float]:
    from sim_adapters.render import render_closeup

    t0 = time.process_time()
    img, _truth = render_closeup(
        geometry,
        defects=defects,
        px_per_mm=px_per_mm,
        rotation_deg=rotation_deg,
        rng=np.random.default_rng((seed, uid)),
        memo=not defects,  # as in-process: the memo lives in the worker, which renders every close-up
    )
    return img, time.process_time() - t0


class RenderProcess:
    """The render workers of one twin: one for the frames that draw from the render noise generator (feeder,
    empty fixture), one for close-ups, so a frame the cell waits for never queues behind close-ups prepared
    ahead. Every method submits a job and returns its ``Future`` of ``(image, cpu_s)``; each worker runs its
    jobs one at a time in submission order."""

    def __init__(self, rng_state: dict) -> None:
        """``rng_state``: the twin's render noise generator's state (``bit_generator.state``), which the
        worker's generator continues from."""
        self._frames = _worker(rng_state)
        self._closeups = _worker(rng_state)  # draws from per-part generators only
        for pool in (self._frames, self._closeups):
            pool.submit(int).result()  # up, its imports done, before the first frame

    def feeder(self, poses, geometry, px_per_mm: float, lighting, size_rc: tuple[int, int]) -> Future:
        return self._frames.submit(_feeder, poses, geometry, px_per_mm, lighting, size_rc)

    def empty_fixture(self) -> Future:
        return self._frames.submit(_empty_fixture)

    def closeup(
        self, geometry, defects, px_per_mm: float, rotation_deg: float, seed: int, uid: int
    ) -> Future:
        return self._closeups.submit(_closeup, geometry, defects, px_per_mm, rotation_deg, seed, uid)

    def close(self) -> None:
        for pool in (self._frames, self._closeups):
            pool.shutdown(wait=True, cancel_futures=True)


def _worker(rng_state: dict) -> ProcessPoolExecutor:
    return ProcessPoolExecutor(
        max_workers=1,
        mp_context=multiprocessing.get_context("spawn"),
        initializer=_start,
        initargs=(rng_state,),
    )
