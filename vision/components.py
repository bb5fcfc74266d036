"""Connected components of a binary mask as the paper's component table (section IV-B):
``(left, top, width, height, area, x_center, y_center)`` per 8-connected component, background excluded.

The numbers and the order are those of ``cv2.connectedComponentsWithStats`` (row ``i`` is its label
``i + 1``), computed without a label image: ``vision/_kernels.c`` cuts the mask into horizontal runs,
unites the runs that touch and sums their statistics, in about a quarter of OpenCV's time on a feeder
frame (issue 9, speed). ``tests/test_vision_fast_path.py`` compares it with OpenCV on random masks.
"""

from __future__ import annotations

import numpy as np

from vision import kernels

#: One row per component; packed, the record layout ``vision/_kernels.c`` writes (36 bytes).
TABLE_DTYPE = np.dtype(
    [
        ("left", np.int32),
        ("top", np.int32),
        ("width", np.int32),
        ("height", np.int32),
        ("area", np.int32),
        ("x_center", np.float64),
        ("y_center", np.float64),
    ]
)


def component_table(mask: np.ndarray) -> np.ndarray:
    """The component table of a 2-D mask (non-zero = foreground), a structured array of ``TABLE_DTYPE``."""
    mask = np.asarray(mask)
    if mask.dtype != np.uint8 and mask.dtype != np.bool_:
        mask = mask != 0  # a cast to uint8 would drop 256 or 0.5, which are non-zero
    mask = np.ascontiguousarray(mask, dtype=np.uint8)
    if mask.ndim != 2 or mask.size == 0:
        raise ValueError(f"component_table: expected a non-empty 2-D mask, got shape {mask.shape}")
    return np.frombuffer(kernels.component_table(mask, mask.shape[0], mask.shape[1]), TABLE_DTYPE)
