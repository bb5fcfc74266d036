"""The one timing model of the simulated devices, shared by the in-process simulators (``inproc``) and the
wire-level simulators (``anyfeed_sim``, ``vplus_sim``).

Every duration here is modelled device time in seconds, before any ``time_scale``: the simulators decide how
to spend it (the in-process ones sleep it scaled in one piece, the wire ones split it over the protocol's
replies). Nothing here was measured on the real devices (protocols.md §1.7 gives no motion durations): these
are assumptions, kept in one place so that both simulators of the same device agree.

Feeder (Anyfeed SX240)
    A motion answers busy after ``FEEDER_ACK_S``, moves for ``reps * t_rep(speed) * factor(action)`` and the
    second motor reports done ``FEEDER_DONE_GAP_S`` after the first. ``t_rep`` falls linearly from
    ``T_REP_SLOW_S`` at speed 1 to ``T_REP_FAST_S`` at speed 10. Dispense and purge also run the bulk
    container or the purge gate: ``DISPENSE_PURGE_FACTOR`` longer per repetition. Homing ``FEEDER_INIT_S``,
    reset ``FEEDER_RESET_S``.

Robot (Adept V+)
    A Cartesian motion lasts the longer of the straight-line translation at ``ROBOT_V_MM_S`` and the largest
    angle change at ``ROBOT_V_DEG_S``, both velocities scaled by ``speed_pct / 100``, plus ``ROBOT_SETTLE_S``.
    A joint motion: the largest joint change at ``ROBOT_V_DEG_S`` (scaled), plus the settle. Opening or
    closing the gripper takes ``GRIPPER_S``. The wire simulator accepts other velocities (``v_mm_s``,
    ``v_deg_s``) as an override for tests that need long or short motions.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

# -- feeder ------------------------------------------------------------------------------------------------
FEEDER_ACK_S = 0.05  # command echo and the two busy tokens
T_REP_SLOW_S = 0.6  # one repetition at speed 1
T_REP_FAST_S = 0.15  # one repetition at speed 10
DISPENSE_PURGE_FACTOR = 1.6  # the bulk container / purge gate adds to every repetition
FEEDER_DONE_GAP_S = 0.01  # the two motors finish their motions a little apart
FEEDER_INIT_S = 1.0
FEEDER_RESET_S = 0.5
FEEDER_SPEED_MIN, FEEDER_SPEED_MAX = 1, 10

# -- robot -------------------------------------------------------------------------------------------------
ROBOT_V_MM_S = 1000.0  # at speed 100 %
ROBOT_V_DEG_S = 360.0  # at speed 100 %
ROBOT_SETTLE_S = 0.05
GRIPPER_S = 0.08


def t_rep_s(speed: int) -> float:
    """One repetition of a feeder motion at ``speed`` (clamped to 1..10)."""
    frac = (min(max(int(speed), FEEDER_SPEED_MIN), FEEDER_SPEED_MAX) - FEEDER_SPEED_MIN) / (
        FEEDER_SPEED_MAX - FEEDER_SPEED_MIN
    )
    return T_REP_SLOW_S + frac * (T_REP_FAST_S - T_REP_SLOW_S)


def feeder_motion_s(action: str, reps: int, speed: int) -> float:
    """Time the feeder moves for one motion (between busy and the first done report). ``action`` is an
    ``adapters.protocols.FeederAction`` value (a str enum, so the enum itself works too)."""
    factor = DISPENSE_PURGE_FACTOR if str(action) in ("dispense", "purge") else 1.0
    return max(1, int(reps)) * t_rep_s(speed) * factor


def feeder_command_s(action: str, reps: int, speed: int) -> float:
    """Whole motion command, from sending it to the last done report."""
    return FEEDER_ACK_S + feeder_motion_s(action, reps, speed) + FEEDER_DONE_GAP_S


def _speed_scale(speed_pct: float) -> float:
    return max(float(speed_pct), 1.0) / 100.0


def robot_motion_s(
    start: Sequence[float],
    target: Sequence[float],
    speed_pct: float,
    *,
    v_mm_s: float = ROBOT_V_MM_S,
    v_deg_s: float = ROBOT_V_DEG_S,
) -> float:
    """Cartesian motion between two 6-vectors (x, y, z mm, yaw, pitch, roll deg), settle included."""
    scale = _speed_scale(speed_pct)
    lin = math.dist(start[:3], target[:3]) / (v_mm_s * scale)
    rot = max((abs(a - b) for a, b in zip(start[3:], target[3:], strict=True)), default=0.0) / (
        v_deg_s * scale
    )
    return ROBOT_SETTLE_S + max(lin, rot)


def robot_joint_motion_s(
    start: Sequence[float], target: Sequence[float], speed_pct: float, *, v_deg_s: float = ROBOT_V_DEG_S
) -> float:
    """Joint motion: the largest joint change at the scaled joint velocity, settle included."""
    d = max((abs(a - b) for a, b in zip(start, target, strict=True)), default=0.0)
    return ROBOT_SETTLE_S + d / (v_deg_s * _speed_scale(speed_pct))
