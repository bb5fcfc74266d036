"""The twin's frames rendered in processes of their own (``Twin.render_elsewhere``) are the very frames it
renders in-process: the feeder's, the empty fixture's (both from the render noise generator, in order) and a
held washer's close-up; the simulated camera waits for them without holding up the event loop."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest
from loop_ticks import LoopTicks

from sim_adapters.inproc import SimCamera, SimClock
from sim_adapters.twin import Twin


def _twin() -> Twin:
    from cell.assemble import load_calibration, twin_config
    from cell.config import load_config
    from cell.plan import plan_for_cell
    from cell.recipe import load_recipe

    cfg, path = load_config("sim")
    calibration = load_calibration(cfg, path)
    plan = plan_for_cell(load_recipe("ka-real"), cfg, calibration)
    return Twin(twin_config(cfg, plan, calibration, seed=5, hopper_parts=40))


def _scenes(t: Twin) -> list[np.ndarray]:
    """Frames of one pick: the feeder, the empty fixture, a washer held at the rig, the feeder after."""
    frames = [t.render("inspection")]  # the empty fixture first: it draws from the noise generator too
    t.feeder_action("dispense", 3, 5)
    frames.append(t.render("feeder"))
    part = t.surface_parts()[0]
    on_part = t._feeder_R @ np.array([part.x_mm, part.y_mm, t.config.geometry.thickness_mm / 2]) + t._feeder_t
    t.robot_at((*on_part, 0.0, 180.0, 0.0))
    t.robot_gripper(t.config.grip_with_open)
    assert t.held_part() is not None
    t.robot_at(t.config.inspection_pose)
    frames.append(t.render("inspection"))
    frames.append(t.render("feeder"))
    return frames


@pytest.mark.slow  # two worker processes start (a second or two each)
def test_frames_rendered_elsewhere_are_the_frames_rendered_in_process():
    here, there = _twin(), _twin()
    there.render_elsewhere()
    try:
        expected, got = _scenes(here), _scenes(there)
        for i, (a, b) in enumerate(zip(expected, got, strict=True)):
            assert a.shape == b.shape and np.array_equal(a, b), f"frame {i} differs"
        kinds = there.sim_cpu.snapshot()
        assert kinds["render_feeder"][1] == 2 and kinds["render_closeup"][1] >= 1, kinds

        async def grab() -> tuple[np.ndarray, int]:
            camera = SimCamera(there, SimClock(0.0), "feeder")
            await camera.open()
            async with LoopTicks() as ticks:
                frame = await camera.grab()
            return frame.image, ticks.count

        image, ticks = asyncio.run(grab())
        assert np.array_equal(image, here.render("feeder"))
        assert ticks > 1, "the event loop stood still while the frame was rendered"
    finally:
        there.close()
