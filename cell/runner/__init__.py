"""The runner: the loop that performs what the core decides, and the parts it composes (one job each).

``runner.CellController`` is the loop (safe points, Execute, suspended) and the face the session, the CLI,
the HMI and the PackTags servers hold; it composes ``commands.CommandQueue`` (the safe-point command queue),
``operator.OperatorDesk`` (the operator's actions; each row is performed by ``operator.perform``, the one
dispatch ``cell lot`` uses too), ``lookahead.LookAhead`` (feeder images and the look-ahead),
``alarms.AlarmBook``, ``motions.WasherMotions`` (pick, inspect, place) and ``acting.ActingStates`` (the
acting states' work and the reconcile). Each part names what it uses of the
runner in a Protocol of its own (``commands.QueueRunner`` ...), so no part imports the runner module. Below
them all: ``settings`` (the taught poses, the lot's run settings) and ``devices`` (the devices, timed).
"""

from cell.runner.motions import FinishedPart
from cell.runner.runner import STEPS, CellController, CellPoses, Devices, RunSettings, Stats, load_memory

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
