"""The look-ahead: feeder motions go on while the robot is away and stop once the robot is back for the view."""

from __future__ import annotations

import asyncio
from dataclasses import MISSING, dataclass, field, fields
from types import SimpleNamespace

import structlog

from cell.core.strategy import Action, Decision, FeederCounts
from cell.core.workflow import Counts
from cell.runner.lookahead import LookAhead
from cell.runner.settings import RunSettings

FLIP = Decision(Action.FLIP, 1, 5, 3, "no correct washer: flip")


@dataclass
class Core:
    """The workflow's look-ahead questions: a flip for each of the first ``flips`` images, then a pick."""

    flips: int
    counts: Counts = field(default_factory=Counts)
    last_decision: Decision | None = None

    def background_decision(self, counts: FeederCounts) -> Decision | None:
        return FLIP if self.flips > 0 else None

    def fed(self, decision: Decision) -> None:
        self.flips -= 1
        self.counts.feeder_actions["flip"] = self.counts.feeder_actions.get("flip", 0) + 1


class Feeder:
    def __init__(self, motion_s: float) -> None:
        self.motion_s = motion_s
        self.motions: list[str] = []

    async def run(self, action, reps, speed):
        await asyncio.sleep(self.motion_s)
        self.motions.append(str(action))


class Camera:
    name = "camera.feeder"

    def __init__(self) -> None:
        self.frames = 0

    async def grab(self, timeout_s: float):
        self.frames += 1
        return SimpleNamespace(image=None, frame_id=self.frames)


class Vision:
    def see_feeder(self, image, frame_id):
        return SimpleNamespace(counts=FeederCounts(total=3, incorrect=3), frame_id=frame_id)


def look_ahead(flips: int, motion_s: float, background_feeder_actions: int = 6):
    defaults = {f.name: f.default for f in fields(RunSettings) if f.default is not MISSING}
    settings = SimpleNamespace(**(defaults | {"background_feeder_actions": background_feeder_actions}))
    runner = SimpleNamespace(
        devices=SimpleNamespace(feeder=Feeder(motion_s), feeder_camera=Camera()),
        core=Core(flips),
        settings=settings,
        vision=Vision(),
        images=SimpleNamespace(feeder_frame=lambda image, view: None),
        alarm_book=None,
        last_feeder=None,
    )
    return runner, LookAhead(runner, structlog.get_logger())


def test_motions_go_on_while_the_robot_is_away_until_the_table_asks_for_a_pick():
    async def trip():
        runner, la = look_ahead(flips=4, motion_s=0.01)
        la.start()
        la.arm_clear()
        await asyncio.sleep(0.5)  # the robot's trip to the rig and the pallet: longer than four flips
        view = await la.see()
        return runner, view

    runner, view = asyncio.run(trip())
    assert runner.devices.feeder.motions == ["flip"] * 4  # all four while the robot was away (not two)
    assert runner.core.counts.background_feeder_actions == 4
    assert view.frame_id == 5  # the image after the last flip: the one the next pick is decided from
    assert runner.core.counts.lookahead_used == 1


def test_no_motion_starts_in_the_background_once_the_robot_is_back():
    async def trip():
        runner, la = look_ahead(flips=5, motion_s=0.2)
        la.start()
        la.arm_clear()
        await asyncio.sleep(0.1)  # the robot comes back while the first flip runs
        view = await la.see()
        return runner, view

    runner, view = asyncio.run(trip())
    # the running flip completes (never cut short); then the image, and the main path decides from it
    assert runner.devices.feeder.motions == ["flip"]
    assert view.frame_id == 2
    assert runner.core.flips == 4
    assert 0.05 < runner.core.counts.feeder_wait_s < 1.0  # the robot waited for the rest of that flip


def test_the_motions_of_one_trip_are_bounded():
    async def trip():
        runner, la = look_ahead(flips=10, motion_s=0.0, background_feeder_actions=3)
        la.start()
        la.arm_clear()
        await asyncio.sleep(0.2)
        return runner, await la.see()

    runner, view = asyncio.run(trip())
    assert runner.devices.feeder.motions == ["flip"] * 3
    assert view.frame_id == 4
