"""Production images: reject close-ups and a sample of feeder frames, each with its overlay, kept in a
bounded ring on disk and referenced from the trace DB (schema 4, table ``images``).

Files
-----
One folder (cell config ``images.dir``) holds pairs ``<stem>.png`` (the camera image as grabbed, grey) and
``<stem>.overlay.jpg`` (what vision saw: ``vision.overlay`` for feeder frames, ``vision.overlay_inspection``
for close-ups). Stems start with the UTC time and a sequence number, so name order is age order; the
ring deletes the oldest pairs until the folder's pairs fit in ``images.max_mb``, including pairs left by
earlier lots. Every ``images.feeder_every_n``-th feeder frame is kept (0: none) and every reject close-up.

Threads
-------
The control loop only hands an image over (:meth:`ImageRing.feeder_frame`, :meth:`ImageRing.closeup`): a
queue put that never waits; with the queue full (a slow disk) the image is dropped and counted. A writer
thread draws the overlay, encodes and writes both files (temp file + rename) and evicts. The trace is
single-threaded, so the thread reports back through a second queue and the control loop records what
was written or evicted the next time it hands an image over, and at :meth:`ImageRing.close`. A row
therefore points to files that exist or is marked evicted (``t_evicted``). A write that fails (full disk,
unwritable folder) raises one alarm, ``IMAGE_STORE_FAILED`` (warning), for the ring's life; the lot goes
on, and later images are still tried.
"""

from __future__ import annotations

import contextlib
import dataclasses
import queue
import re
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import structlog

from vision.imageio import encode_image, write_bytes_atomic

if TYPE_CHECKING:
    from cell.trace.port import TracePort

log = structlog.get_logger("cell.image_ring")

ALARM_CODE = "IMAGE_STORE_FAILED"
OVERLAY_SUFFIX = ".overlay.jpg"
_STEM = re.compile(r"^\d{8}T\d{6}\.\d{6}-\d{6}-")
_STOP = object()


@dataclasses.dataclass(frozen=True)
class _Job:
    kind: str  # "reject_closeup" | "feeder"
    stem: str
    image: np.ndarray
    overlay: Callable[[], np.ndarray] | None
    lot_id: str | None
    part_id: str | None
    frame_ref: str | None


@dataclasses.dataclass
class RingCounts:
    kept: int = 0
    dropped: int = 0  # the writer's queue was full
    failed: int = 0
    evicted: int = 0


class ImageRing:
    """See the module docstring. ``ImageRing.off()`` keeps nothing (a cell config without ``images``)."""

    def __init__(
        self,
        folder: str | Path | None,
        *,
        max_bytes: int,
        feeder_every_n: int,
        trace: TracePort,
        lot_id: str | None,
        queue_size: int = 16,
        clock: Callable[[], float] = time.time,
    ) -> None:
        self.folder = Path(folder) if folder is not None else None
        self.max_bytes = int(max_bytes)
        self.feeder_every_n = int(feeder_every_n)
        self.trace = trace
        self.lot_id = lot_id
        self.counts = RingCounts()
        self._clock = clock
        self._seq = 0
        self._feeder_seen = 0
        self._alarmed = False
        self._jobs: queue.Queue = queue.Queue(maxsize=queue_size)
        self._done: queue.Queue = queue.Queue()
        self._thread: threading.Thread | None = None
        self._log = log.bind(lot=lot_id, folder=str(self.folder))
        if self.folder is not None:
            self._thread = threading.Thread(target=self._run, name="image-ring", daemon=True)
            self._thread.start()

    @classmethod
    def off(cls) -> ImageRing:
        return cls(None, max_bytes=0, feeder_every_n=0, trace=None, lot_id=None)

    @classmethod
    def from_config(cls, section: Any, cfg_path: Path, trace: TracePort, lot_id: str) -> ImageRing:
        """The ring of a cell config's ``images`` section (None: off); ``dir`` is relative to the config."""
        if section is None:
            return cls.off()
        from cell.config import resolve_path

        return cls(
            resolve_path(cfg_path, section.dir),
            max_bytes=int(section.max_mb * 1e6),
            feeder_every_n=section.feeder_every_n,
            trace=trace,
            lot_id=lot_id,
        )

    # ------------------------------------------------------------------ called by the control loop
    def feeder_frame(self, image: np.ndarray, view: Any) -> None:
        """Keep every ``feeder_every_n``-th feeder frame (the first of a lot included) with its overlay."""
        if self.folder is None:
            return
        self._record()
        self._feeder_seen += 1
        if self.feeder_every_n <= 0 or (self._feeder_seen - 1) % self.feeder_every_n:
            return
        from vision.overlay import draw_identification

        orientations = view.orientations or None
        self._submit(
            "feeder",
            image,
            lambda: draw_identification(image, view.identification, orientations),
            part_id=None,
            frame_ref=view.image_ref,
        )

    def closeup(self, part_id: str, image: np.ndarray, view: Any, verdict: str) -> None:
        """Keep the close-up of a rejected part (with the inspection drawn on it where there is one)."""
        if self.folder is None:
            return
        self._record()
        if verdict != "reject":
            return
        inspection = getattr(view, "inspection", None)
        overlay = None
        if inspection is not None:
            from vision.overlay_inspection import draw_inspection

            def overlay() -> np.ndarray:
                return draw_inspection(image, inspection)

        self._submit("reject_closeup", image, overlay, part_id=part_id, frame_ref=None)

    def flush(self, timeout_s: float = 30.0) -> None:
        """Wait until the writer has handled every queued image, then record the results (tests, close)."""
        if self._thread is not None and self._thread.is_alive():
            t_end = time.monotonic() + timeout_s
            while self._jobs.unfinished_tasks and time.monotonic() < t_end:
                time.sleep(0.005)
        self._record()

    def close(self) -> None:
        if self._thread is not None and self._thread.is_alive():
            self._jobs.put(_STOP)
            self._thread.join()
        self._record()

    # ------------------------------------------------------------------ control-loop side
    def _submit(self, kind: str, image: np.ndarray, overlay, *, part_id, frame_ref) -> None:
        self._seq += 1
        t = self._clock()
        ref = re.sub(r"[^A-Za-z0-9_.-]+", "_", part_id or frame_ref or "")
        stamp = time.strftime("%Y%m%dT%H%M%S", time.gmtime(t)) + f".{int(t % 1 * 1e6):06d}"
        stem = f"{stamp}-{self._seq:06d}-{kind}-{ref}"
        job = _Job(kind, stem, image, overlay, self.lot_id, part_id, frame_ref)
        try:
            self._jobs.put_nowait(job)
        except queue.Full:
            self.counts.dropped += 1
            self._log.warning("image_ring.dropped", kind=kind, ref=ref, reason="writer queue full")

    def _record(self) -> None:
        """Write what the thread reported into the trace (runs in the control loop's thread)."""
        while True:
            try:
                what, payload = self._done.get_nowait()
            except queue.Empty:
                return
            if what == "kept":
                job, nbytes = payload
                self.counts.kept += 1
                self.trace.add_image(
                    job.lot_id,
                    job.kind,
                    f"{job.stem}.png",
                    nbytes=nbytes,
                    overlay_path=f"{job.stem}{OVERLAY_SUFFIX}" if job.overlay is not None else None,
                    part_id=job.part_id,
                    frame_ref=job.frame_ref,
                )
            elif what == "evicted":
                self.counts.evicted += len(payload)
                self.trace.evict_images(payload)
            else:  # "failed"
                self.counts.failed += 1
                self._log.warning("image_ring.write_failed", error=payload)
                if not self._alarmed:
                    self._alarmed = True
                    self.trace.raise_alarm(
                        self.lot_id,
                        code=ALARM_CODE,
                        category="warning",
                        message=f"production images are not being kept in {self.folder}: {payload}; "
                        "the lot goes on",
                    )

    # ------------------------------------------------------------------ writer thread
    def _run(self) -> None:
        kept: OrderedDict[str, int] | None = None  # stem -> bytes of its pair, oldest first
        while True:
            job = self._jobs.get()
            try:
                if job is _STOP:
                    return
                if kept is None:
                    kept = self._scan()
                files = self._encode(job)
                nbytes = sum(len(data) for _, data in files)
                if nbytes > self.max_bytes:
                    raise OSError(f"one image pair of {nbytes} bytes does not fit in images.max_mb")
                # Room first, then the new pair: the folder never holds more than max_bytes of pairs.
                evicted = self._evict(kept, self.max_bytes - nbytes)
                if evicted:
                    self._done.put(("evicted", evicted))
                self._write(files)
                kept[job.stem] = nbytes
                self._done.put(("kept", (job, nbytes)))
            except Exception as exc:  # noqa: BLE001 - reported to the control loop as one alarm
                self._done.put(("failed", f"{type(exc).__name__}: {exc}"))
            finally:
                self._jobs.task_done()

    def _scan(self) -> OrderedDict[str, int]:
        """The pairs already in the folder (earlier lots), oldest first."""
        assert self.folder is not None
        self.folder.mkdir(parents=True, exist_ok=True)
        sizes: dict[str, int] = {}
        for p in self.folder.iterdir():
            name = p.name
            stem = (
                name[: -len(OVERLAY_SUFFIX)] if name.endswith(OVERLAY_SUFFIX) else name.removesuffix(".png")
            )
            if stem != name and _STEM.match(stem) and p.is_file():
                sizes[stem] = sizes.get(stem, 0) + p.stat().st_size
        return OrderedDict(sorted(sizes.items()))

    def _encode(self, job: _Job) -> list[tuple[Path, bytes]]:
        assert self.folder is not None
        files = [(self.folder / f"{job.stem}.png", encode_image(job.image, ".png"))]
        if job.overlay is not None:
            files.append((self.folder / f"{job.stem}{OVERLAY_SUFFIX}", encode_image(job.overlay(), ".jpg")))
        return files

    @staticmethod
    def _write(files: list[tuple[Path, bytes]]) -> None:
        try:
            for path, data in files:
                write_bytes_atomic(path, data)
        except BaseException:
            for path, _ in files:  # a pair is kept whole or not at all
                with contextlib.suppress(OSError):
                    path.unlink(missing_ok=True)
            raise

    def _evict(self, kept: OrderedDict[str, int], budget: int) -> list[str]:
        """Delete the oldest pairs until the kept ones fit in ``budget`` bytes; their ``.png`` names."""
        assert self.folder is not None
        total = sum(kept.values())
        gone = []
        while kept and total > budget:
            stem, nbytes = kept.popitem(last=False)
            for p in (self.folder / f"{stem}.png", self.folder / f"{stem}{OVERLAY_SUFFIX}"):
                p.unlink(missing_ok=True)
            total -= nbytes
            gone.append(f"{stem}.png")
        return gone
