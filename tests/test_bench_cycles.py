"""`cell bench throughput`'s production cycles: the window from the first grip to the last, the robot's motions,
gripper and dwell in it, and the feeder waits inside that window apart from those of the lot's start."""

from __future__ import annotations

from types import SimpleNamespace

from cell.bench.cell import _cycles


def _session(settle_s: float) -> SimpleNamespace:
    settings = SimpleNamespace(grip_with_open=False, gripper_settle_s=settle_s)
    return SimpleNamespace(controller=SimpleNamespace(settings=settings))


def test_the_cycle_window_counts_only_the_feeder_waits_between_the_first_grip_and_the_last():
    # (start, end, gripper open or None for a motion, feeder waits so far): 3 s waited at the start, before
    # the first grip; 0.5 s within the cycles
    timeline = [
        (0.0, 1.0, None, 3.0),  # the lot's start: to the feeder, after the first dispense and image
        (1.0, 1.5, False, 3.0),  # grip 1 (ends at 1.5: the window's start)
        (1.5, 4.0, None, 3.0),
        (4.0, 4.5, True, 3.0),
        (5.0, 7.0, None, 3.5),  # the robot waited 0.5 s (4.5 -> 5.0) for the feeder's image
        (7.0, 7.5, False, 3.5),  # grip 2 (ends at 7.5)
        (7.5, 10.0, None, 3.5),
        (10.0, 10.5, True, 3.5),
        (10.5, 13.0, None, 3.5),
        (13.0, 13.5, False, 3.5),  # grip 3: the window is 1.5 .. 13.5
    ]
    out = _cycles(_session(settle_s=0.1), timeline, time_scale=1.0)
    assert out["cycles"] == 2 and out["cycle_s"] == 6.0
    busy = 2.5 + 0.5 + 2.0 + 0.5 + 2.5 + 0.5 + 2.5 + 0.5  # motions and grips inside 1.5 .. 13.5
    assert out["robot_bound_cycle_s"] == round((busy + 2 * 0.1) / 2, 3)
    assert out["cycle_ratio"] == round((busy + 0.2) / 12.0, 3)
    assert out["feeder_wait_s_in_cycles"] == 0.5  # the 3 s of the start are not the cycle's
    assert out["feeder_wait_share_of_cycles"] == round(0.5 / 12.0, 4)


def test_at_a_time_scale_the_waits_are_in_the_cells_own_seconds():
    timeline = [(0.0, 0.1, False, 0.0), (0.1, 0.5, None, 0.0), (0.6, 0.7, False, 0.1)]
    out = _cycles(_session(settle_s=0.0), timeline, time_scale=0.5)
    assert out["feeder_wait_s_in_cycles"] == 0.2 and out["feeder_wait_share_of_cycles"] == round(0.1 / 0.6, 4)


def test_fewer_than_two_grips_make_no_cycle():
    assert _cycles(_session(settle_s=0.1), [(0.0, 1.0, False, 0.0)], time_scale=1.0) == {}
