"""The feeder's images and motions, and the look-ahead that images the feeder while the robot is away."""

from __future__ import annotations

import asyncio
import contextlib
import time
from typing import TYPE_CHECKING, Protocol

from adapters.errors import DeviceError
from cell.core.strategy import Decision, FeederCounts
from cell.vision_stack import FeederView

if TYPE_CHECKING:
    import numpy as np
    from structlog.typing import FilteringBoundLogger

    from cell.core.workflow import Workflow
    from cell.image_ring import ImageRing
    from cell.runner.alarms import AlarmBook
    from cell.runner.devices import Devices
    from cell.runner.settings import RunSettings
    from cell.vision_stack import VisionStack


class LookRunner(Protocol):
    """What the look-ahead uses of the runner."""

    devices: Devices  # the feeder and its camera
    core: Workflow
    settings: RunSettings
    vision: VisionStack
    images: ImageRing
    alarm_book: AlarmBook
    last_feeder: tuple[np.ndarray, FeederView] | None  # set: what the operator's camera page shows


class LookAhead:
    """The feeder view and feeder motions; while the robot carries a part away, the next feeder image is taken
    (and a feeder motion the table asks for is run) in the background."""

    def __init__(self, runner: LookRunner, log: FilteringBoundLogger) -> None:
        self.runner = runner  # this part uses only what its Protocol above lists
        self._log = log
        self._task: asyncio.Task | None = None
        self._arm_clear = asyncio.Event()  # set once the arm is out of the feeder camera's view
        self._robot_back = asyncio.Event()  # set once the robot is back and asks for the view

    def log_decision(self, view: FeederView) -> None:
        counts, decision = self.runner.core.feeder_counts(view.counts), self.runner.core.last_decision
        if decision is None:
            return
        self._log.info(
            "cell.decision",
            action=decision.action.value,
            rule=decision.rule_index,
            rule_text=decision.rule_text,
            **{
                k: getattr(counts, k)
                for k in ("pickable_correct", "correct", "incorrect", "unknown", "total")
            },
        )

    async def feed(self, decision: Decision) -> None:
        await self.settle()  # the surface is about to change: a look-ahead image would be stale
        await self._run_feeder(decision, robot_waits=True)

    async def _run_feeder(self, decision: Decision, *, robot_waits: bool = False) -> None:
        t0 = time.perf_counter()
        await self.runner.devices.feeder.run(decision.feeder_action, decision.reps, decision.speed)
        if robot_waits:
            self.runner.core.counts.feeder_wait_s += time.perf_counter() - t0
        self.runner.core.fed(decision)

    async def see(self, fresh: bool = False) -> FeederView | None:
        """The current feeder view: the look-ahead result if one is ready, else a new image (with retries)."""
        if not fresh and self._task is not None:
            self._robot_back.set()  # no further feeder motion in the background: the main path decides now
            task, self._task = self._task, None
            try:
                t0 = time.perf_counter()
                view = await task
                self.runner.core.counts.feeder_wait_s += time.perf_counter() - t0
                self.runner.core.counts.lookahead_used += 1
                return view
            except DeviceError as exc:
                if exc.device != self.runner.devices.feeder_camera.name:
                    raise  # a feeder fault during background feeding is a fault of the cell
                self._log.warning("cell.lookahead_failed", error=str(exc))
                self.runner.alarm_book.recovered(exc)
        retries = self.runner.settings.max_vision_retries
        for attempt in range(retries + 1):
            try:
                return await self._grab_and_see()
            except DeviceError as exc:
                if attempt == retries or exc.kind in ("disconnected",):
                    raise
                self._log.warning("cell.feeder_image_retry", attempt=attempt + 1, error=str(exc))
                self.runner.alarm_book.recovered(exc)
        return None

    async def _grab_and_see(self) -> FeederView:
        frame = await self.runner.devices.feeder_camera.grab(self.runner.settings.camera_timeout_s)
        t0 = time.perf_counter()
        view = await asyncio.to_thread(self.runner.vision.see_feeder, frame.image, frame.frame_id)
        self.runner.core.counts.vision_s += time.perf_counter() - t0
        self.runner.last_feeder = (frame.image, view)  # what the operator's camera page shows
        self.runner.images.feeder_frame(frame.image, view)
        return view

    def start(self, after_pick: FeederCounts | None = None) -> None:
        if self.runner.settings.lookahead and self._task is None:
            self._arm_clear, self._robot_back = asyncio.Event(), asyncio.Event()
            self._task = asyncio.create_task(
                self._prepare_next(after_pick, self._arm_clear, self._robot_back)
            )

    def arm_clear(self) -> None:
        """The arm is out of the feeder camera's view (at the inspection rig): the look-ahead may image."""
        self._arm_clear.set()

    async def _prepare_next(
        self, after_pick: FeederCounts | None, arm_clear: asyncio.Event, robot_back: asyncio.Event
    ) -> FeederView | None:
        """Runs while the robot is away from the feeder (inspection, pallet): image the feeder and, while the
        decision table asks for a feeder motion, perform it now instead of when the robot is back.

        Motions go on, one after the other, until the table asks for a pick or the robot is back (``robot_back``:
        from then on the main path decides from the last image, as it would have without a look-ahead). A motion
        run early is never a loss: the robot would have waited for the same motion, decided from the same image.
        ``background_feeder_actions`` bounds them per trip, and the table's flip budget holds as on the main
        path (``Workflow.background_decision``).

        Started right after the depart from the feeder (``after_pick``: the counts of the image the washer was
        picked from, less that washer). The first feeder motion is decided from those counts, so it runs while
        the arm travels to the inspection rig; the arm hides part of the surface until then, and an image taken
        now would show it, so no image is taken before ``arm_clear`` (the arm is at the rig). Honest limits: a
        pick can nudge its neighbours, which those counts do not know; a wrong guess costs one feeder motion,
        never a wrong pick, because every pick is decided from an image taken after the last feeder motion."""
        if after_pick is not None and self.runner.settings.background_feeder_actions > 0:
            decision = self.runner.core.background_decision(after_pick)
            if decision is not None:
                self._log.info(
                    "cell.background_feeder",
                    action=decision.action.value,
                    rule=decision.rule_index,
                    early=True,
                )
                await self._run_feeder(decision)
                self.runner.core.counts.background_feeder_actions += 1
                # not taken from the budget: that counts the motions decided from images while the robot is
                # away, and this one used the move to the rig, which had none
        await arm_clear.wait()
        if self._task is not asyncio.current_task():
            return None  # dropped (a hold, a stop) before the arm was clear: no image of an arm, no decision
        for _ in range(self.runner.settings.background_feeder_actions):
            view = await self._grab_and_see()
            if robot_back.is_set():
                return view
            decision = self.runner.core.background_decision(view.counts)
            if decision is None:
                return view
            self._log.info("cell.background_feeder", action=decision.action.value, rule=decision.rule_index)
            await self._run_feeder(decision)
            self.runner.core.counts.background_feeder_actions += 1
        return await self._grab_and_see()

    async def settle(self) -> None:
        """Let a running look-ahead finish (a feeder motion is never cut short); its image is dropped."""
        task, self._task = self._task, None
        if task is not None:
            self._arm_clear.set()  # never wait for the arm: the image is dropped (a motion still completes)
            try:
                await task
            except DeviceError as exc:  # its image is dropped anyway; the failure is not hidden
                self.runner.alarm_book.recovered(exc)

    async def cancel(self) -> None:
        task, self._task = self._task, None
        if task is not None:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError, DeviceError, Exception):
                await task
