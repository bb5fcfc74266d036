"""Drawing an identification (and orientations) over the feeder image, for operators and reports.

Colours (BGR): green = pickable and correct side up, red = pickable but incorrect, yellow = pickable with
orientation unknown (or no model), grey = not pickable (reasons written next to the box). Each washer gets
its index and, with orientations, its score.
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

from vision.errors import VisionInputError
from vision.identify import Identification

COLOURS_BGR = {
    "correct": (0, 200, 0),
    "incorrect": (0, 0, 230),
    "unknown": (0, 210, 230),
    "not_pickable": (150, 150, 150),
}


def _colour(pickable: bool, label: str | None) -> tuple[int, int, int]:
    if not pickable:
        return COLOURS_BGR["not_pickable"]
    return COLOURS_BGR.get(label or "unknown", COLOURS_BGR["unknown"])


def draw_identification(
    image: np.ndarray, identification: Identification, orientations: Sequence | None = None
) -> np.ndarray:
    """A BGR uint8 copy of ``image`` with one box per washer (``orientations`` aligned with the washers,
    objects with ``label`` and ``score``)."""
    if image.ndim == 2:
        out = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    elif image.ndim == 3 and image.shape[2] == 3:
        out = image.copy()
    else:
        raise VisionInputError(f"draw_identification: expected a grey or BGR image, got shape {image.shape}")
    if out.dtype != np.uint8:
        raise VisionInputError(f"draw_identification: expected uint8 pixels, got {out.dtype}")
    if tuple(out.shape[:2]) != tuple(identification.image_shape):
        raise VisionInputError(
            f"draw_identification: image is {out.shape[1]}x{out.shape[0]}, identification was made on "
            f"{identification.image_shape[1]}x{identification.image_shape[0]}"
        )
    if orientations is not None and len(orientations) != len(identification.washers):
        raise VisionInputError(
            f"draw_identification: {len(orientations)} orientations for {len(identification.washers)} washers"
        )
    scale = max(0.35, min(out.shape[:2]) / 1600.0)
    for i, w in enumerate(identification.washers):
        o = orientations[i] if orientations is not None else None
        colour = _colour(w.pickable, o.label if o is not None else None)
        cv2.rectangle(out, (w.left, w.top), (w.left + w.width - 1, w.top + w.height - 1), colour, 1)
        cv2.drawMarker(out, (round(w.x_px), round(w.y_px)), colour, cv2.MARKER_CROSS, 6, 1)
        text = str(w.index)
        if o is not None and o.score is not None:
            text += f" {o.score:.2f}"
        cv2.putText(
            out, text, (w.left, max(10, w.top - 3)), cv2.FONT_HERSHEY_SIMPLEX, scale, colour, 1, cv2.LINE_AA
        )
        if w.reasons:
            cv2.putText(
                out,
                ",".join(w.reasons),
                (w.left, min(out.shape[0] - 3, w.top + w.height + int(12 * scale / 0.35))),
                cv2.FONT_HERSHEY_SIMPLEX,
                scale,
                colour,
                1,
                cv2.LINE_AA,
            )
    return out


def draw_size_window(
    image: np.ndarray, identification: Identification, size_px: tuple[float, float]
) -> np.ndarray:
    """:func:`draw_identification` of ``image`` with the size window drawn to scale in its top-left corner (a
    blob is a single washer when its box side lies between the inner square, ``size_px[0]``, and the outer one,
    ``size_px[1]``) and a caption: the window and what was found, as a recipe's feeder fields are tuned."""
    out = draw_identification(image, identification)
    lo, hi = (float(v) for v in size_px)
    scale = max(0.4, min(out.shape[:2]) / 1400.0)
    text = (
        f"size window {lo:.0f}..{hi:.0f} px: {len(identification.washers)} found, "
        f"{len(identification.pickable)} pickable, {len(identification.clusters)} clusters"
    )
    (tw, th), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
    pad = 6
    cv2.rectangle(out, (0, 0), (tw + 2 * pad, th + base + 2 * pad), (40, 40, 40), -1)
    cv2.putText(out, text, (pad, pad + th), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), 1, cv2.LINE_AA)
    top = th + base + 3 * pad
    colour = (230, 120, 0)
    for side in (hi, lo):
        s = round(side)
        x0, y0 = pad + round((hi - side) / 2), top + round((hi - side) / 2)
        cv2.rectangle(out, (x0, y0), (x0 + s - 1, y0 + s - 1), colour, 1)
    return out
