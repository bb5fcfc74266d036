"""The compiled inner loops of the vision (``vision/_kernels.c``), imported in this one place so that a
checkout whose extension was never built says how to build it instead of failing deep in an import."""

from __future__ import annotations

try:
    from vision._kernels import (
        block_mean4,
        component_table,
        fit_concentric,
        forest_leaves,
        line_morph,
        polar_maps,
    )
except ImportError as exc:  # a checkout whose extension was never built (tested)
    raise ImportError(
        "vision/_kernels.c is not compiled: install the package (sh scripts/setup.sh, or "
        "pip install -e . with gcc and the Python headers)"
    ) from exc

__all__ = ["block_mean4", "component_table", "fit_concentric", "forest_leaves", "line_morph", "polar_maps"]
