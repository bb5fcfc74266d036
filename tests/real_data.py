"""Where the real images from the paper's cell are: ``../shared/data/real`` beside the repository, or the folder
``CELL_REAL_DATA_DIR`` names. They are never copied into the repository."""

from __future__ import annotations

import os
from pathlib import Path

REAL = Path(
    os.environ.get("CELL_REAL_DATA_DIR")
    or Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real"
)
