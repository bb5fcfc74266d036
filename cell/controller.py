"""The runner's former address: ``cell.controller`` names what ``cell.runner`` holds, for code not yet moved."""

from cell.runner import (
    STEPS,
    CellController,
    CellPoses,
    Devices,
    FinishedPart,
    RunSettings,
    Stats,
    load_memory,
)

__all__ = [
    "STEPS",
    "CellController",
    "CellPoses",
    "Devices",
    "FinishedPart",
    "RunSettings",
    "Stats",
    "load_memory",
]
