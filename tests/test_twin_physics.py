"""The twin's feeder physics: vectorised settling keeps the rigid-disc constraints, washers driven into the
front wall pile up, and the motions the decision table uses against piles clear them; nothing appears or
disappears. Also the one timing model of the simulators."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

from sim_adapters import timing
from sim_adapters.twin import OVERLAP_TOL_MM, PILED, Twin, settle_discs

R_MM = 10.0
SURFACE = (250.0, 180.0)


def _check_constraints(xy: np.ndarray, layer: np.ndarray, r: float = R_MM, surface=SURFACE) -> None:
    w, h = surface
    assert set(np.unique(layer)) <= {0, PILED}
    assert (xy[:, 0] >= r - 1e-9).all() and (xy[:, 0] <= w - r + 1e-9).all()
    assert (xy[:, 1] >= r - 1e-9).all() and (xy[:, 1] <= h - r + 1e-9).all()
    plate, piled = xy[layer == 0], xy[layer == PILED]
    if len(plate) > 1:
        d = np.hypot(*(plate[:, None, :] - plate[None, :, :]).transpose(2, 0, 1))
        np.fill_diagonal(d, np.inf)
        assert d.min() >= 2 * r - OVERLAP_TOL_MM - 1e-9, f"overlap on the plate: {2 * r - d.min():.3f} mm"
    if len(piled):
        d = np.hypot(*(piled[:, None, :] - plate[None, :, :]).transpose(2, 0, 1))
        assert (d < 2 * r).any(1).all(), "a piled washer lies on nothing"


@pytest.mark.parametrize(("n", "seed"), [(1, 0), (12, 1), (60, 2), (90, 3)])
def test_settle_keeps_discs_apart_inside_walls_and_conserves_them(n, seed):
    rng = np.random.default_rng(seed)
    # dropped anywhere, some outside the walls, many on top of each other
    xy = rng.uniform([-20, -20], [SURFACE[0] + 20, SURFACE[1] + 20], (n, 2))
    xy[: n // 3] = xy[0] + rng.normal(0, 3, (n // 3, 2)) if n >= 3 else xy[: n // 3]
    out_xy, out_layer = settle_discs(xy, np.zeros(n, int), R_MM, SURFACE)
    assert out_xy.shape == (n, 2) and out_layer.shape == (n,)
    _check_constraints(out_xy, out_layer)
    # settling a settled scene keeps it settled; one with no pile does not move at all
    again_xy, again_layer = settle_discs(out_xy, out_layer, R_MM, SURFACE)
    _check_constraints(again_xy, again_layer)
    if (out_layer == 0).all():
        assert np.allclose(again_xy, out_xy, atol=1e-9) and (again_layer == 0).all()


def test_settle_stacks_what_cannot_fit_on_the_plate():
    # 160 discs of 20 mm cannot lie side by side on 250 x 180 mm (at most ~108 in a square grid, ~120 hex)
    rng = np.random.default_rng(5)
    xy = rng.uniform([0, 0], SURFACE, (160, 2))
    out_xy, out_layer = settle_discs(xy, np.zeros(160, int), R_MM, SURFACE)
    _check_constraints(out_xy, out_layer)
    assert (out_layer >= 1).sum() >= 160 - 125
    assert (out_layer == 0).sum() >= 80  # the plate is well used before washers climb


def test_unsupported_pile_washers_fall_down():
    xy = np.array([[50.0, 50.0], [150.0, 90.0]])
    out_xy, out_layer = settle_discs(xy, np.array([0, PILED]), R_MM, SURFACE)  # the second lies on nothing
    assert out_layer.tolist() == [0, 0]
    _check_constraints(out_xy, out_layer)


@pytest.fixture
def twin():
    from cell.assemble import load_calibration, twin_config
    from cell.config import load_config
    from cell.plan import plan_for_cell
    from cell.recipe import load_recipe

    cfg, path = load_config("sim")
    calibration = load_calibration(cfg, path)
    plan = plan_for_cell(load_recipe("ka-real"), cfg, calibration)
    t = Twin(twin_config(cfg, plan, calibration, seed=3, hopper_parts=200))
    t.prerender_closeups = False
    return t


def _surface_xy_layer(twin):
    parts = twin.surface_parts()
    return np.array([[p.x_mm, p.y_mm] for p in parts]).reshape(-1, 2), np.array([p.layer for p in parts], int)


def test_washers_driven_into_the_front_wall_pile_up_and_feeding_back_clears_them(twin):
    r = twin.config.geometry.od_mm / 2
    w, _h = twin.config.surface_mm
    for _ in range(8):
        twin.feeder_action("dispense", 3, 5)
    n = twin.where()["surface"]
    assert n >= 30
    for _ in range(12):
        twin.feeder_action("feed-forward", 2, 5)
    xy, layer = _surface_xy_layer(twin)
    _check_constraints(xy, layer, r, twin.config.surface_mm)
    assert (layer >= 1).sum() >= 3, "washers pushed against the front wall must pile up"
    assert xy[layer >= 1, 0].min() > w / 2, "the piles are at the front wall"
    assert len(xy) == n and twin.conservation()["ok"]
    # feeding backward: the piles come down and spread away from the wall
    twin.feeder_action("feed-backward", 2, 5)
    xy, layer = _surface_xy_layer(twin)
    assert (layer == 0).all() and len(xy) == n
    _check_constraints(xy, layer, r, twin.config.surface_mm)


def test_flip_and_purge_clear_piles_and_purged_washers_are_accounted(twin):
    for _ in range(8):
        twin.feeder_action("dispense", 3, 5)
    for _ in range(12):
        twin.feeder_action("feed-forward", 2, 5)
    assert twin.surface_layers().get(1, 0) >= 1
    twin.feeder_action("flip", 2, 6)
    assert set(twin.surface_layers()) == {0}
    before = twin.conservation()
    twin.feeder_action("purge", 12, 5)  # 12 reps: the whole surface goes out through the rear gate
    after = twin.conservation()
    assert after["ok"] and after["total"] == before["total"]
    assert after["surface"] == 0 and after["purged"] == before["purged"] + before["surface"]


def test_twin_indexes_agree_with_the_parts_list(twin):
    twin.feeder_action("dispense", 6, 5)
    surf = twin.surface_parts()
    assert {p.uid for p in surf} == {p.uid for p in twin.parts if p.location == "surface"}
    assert twin.where()["hopper"] == sum(1 for p in twin.parts if p.location == "hopper")
    twin.add_to_hopper(5)
    assert twin.conservation()["total"] == 205


def test_in_process_and_wire_simulators_share_one_timing_model():
    from adapters.protocols import FeederAction, Pose
    from sim_adapters.inproc import SimClock, SimFeeder, SimRobot
    from sim_adapters.vplus_sim import VPlusSim

    class _NoTwin:
        def feeder_action(self, *a):
            pass

        def robot_at(self, *a):
            pass

    async def scenario():
        clock = SimClock(0.0)
        feeder = SimFeeder(_NoTwin(), clock)
        await feeder.init()
        res = await feeder.run(FeederAction.DISPENSE, 4, 3)
        assert res.duration_s == pytest.approx(timing.feeder_command_s("dispense", 4, 3))
        robot = SimRobot(_NoTwin(), clock, home=Pose(0.0, 0.0, 300.0, 0.0, 180.0, 0.0))
        await robot.connect()
        await robot.state()
        await robot.set_speed(40)
        t0 = clock.device_time_s
        await robot.move_to(Pose(300.0, 400.0, 300.0, 90.0, 180.0, 0.0))
        return clock.device_time_s - t0

    inproc_s = asyncio.run(scenario())
    a, b = (0.0, 0.0, 300.0, 0.0, 180.0, 0.0), (300.0, 400.0, 300.0, 90.0, 180.0, 0.0)
    wire = VPlusSim(time_scale=0.5, speed_pct=40)
    assert inproc_s == pytest.approx(timing.robot_motion_s(a, b, 40))
    assert wire._duration_s(a, b) == pytest.approx(0.5 * inproc_s)
    # 500 mm straight line at 1000 mm/s x 40 % = 1.25 s; the 90 deg turn takes 0.625 s
    assert inproc_s == pytest.approx(timing.ROBOT_SETTLE_S + 1.25)
    # dispense and purge run the bulk container / gate: longer per repetition than the other motions
    assert timing.feeder_motion_s("purge", 2, 5) > timing.feeder_motion_s("flip", 2, 5)
