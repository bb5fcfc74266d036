"""The camera pictures of the HMI: the runner's last feeder image with the identify overlay and its last
close-up with the teeth overlay, drawn by the vision package's own overlay code and encoded as JPEG.

Drawing and encoding run in a worker thread (tens of ms per picture); each picture is kept until the runner
has a newer image, so many browsers cost one encoding per image.
"""

from __future__ import annotations

import asyncio

import cv2
import numpy as np

from vision.overlay import draw_identification
from vision.overlay_inspection import draw_inspection

JPEG_QUALITY = 85


def _jpeg(image: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    if not ok:  # pragma: no cover - OpenCV encodes any uint8 image
        raise RuntimeError("JPEG encoding failed")
    return buf.tobytes()


def feeder_picture(image: np.ndarray, view) -> bytes:
    return _jpeg(draw_identification(image, view.identification, view.orientations or None))


def closeup_picture(image: np.ndarray, view) -> bytes:
    if view.inspection is None:  # the close-up could not be inspected: the bare image says why
        return _jpeg(image)
    return _jpeg(draw_inspection(image, view.inspection))


class Pictures:
    """Cached overlay JPEGs of one controller."""

    def __init__(self, controller) -> None:
        self.controller = controller
        self._cache: dict[str, tuple[np.ndarray, bytes]] = {}

    def _source(self, which: str):
        c = self.controller
        last = c.last_feeder if which == "feeder" else c.last_inspection
        if last is None:
            return None
        return last[0], last[1], (feeder_picture if which == "feeder" else closeup_picture)

    def label(self, which: str) -> str | None:
        """What the last picture shows (the feeder image's reference, the close-up's part), None before any."""
        c = self.controller
        if which == "feeder":
            return c.last_feeder[1].image_ref if c.last_feeder is not None else None
        return c.last_inspection[2] if c.last_inspection is not None else None

    async def jpeg(self, which: str) -> bytes | None:
        src = self._source(which)
        if src is None:
            return None
        image, view, draw = src
        cached = self._cache.get(which)
        if cached is not None and cached[0] is image:
            return cached[1]
        data = await asyncio.to_thread(draw, image, view)
        self._cache[which] = (image, data)
        return data
