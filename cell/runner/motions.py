"""The motions that move a washer: pick, inspect, place or reject, each written ahead to the trace."""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from adapters.protocols import Pose
from cell.core.workflow import Fault, Hold, Inspect, Pick, Place, Reject
from cell.vision_stack import InspectionView, Target
from vision.calibration import zyz_to_matrix

if TYPE_CHECKING:
    from structlog.typing import FilteringBoundLogger

    from cell.core.workflow import Workflow
    from cell.image_ring import ImageRing
    from cell.runner.alarms import AlarmBook
    from cell.runner.devices import Devices
    from cell.runner.lookahead import LookAhead
    from cell.runner.settings import CellPoses, RunSettings
    from cell.trace import TracePort
    from cell.vision_stack import FeederView, VisionStack


@dataclass(frozen=True)
class FinishedPart:
    """A part that reached the pallet or the reject bin, as the plant is told of it (``part_listeners``)."""

    part_id: str
    verdict: str  # "good" | "reject"
    defects: tuple[str, ...]
    destination: str  # as the core names it ("pallet P slot r,c", "reject bin")
    # None: no close-up of this part in this run (not inspectable, or inspected before a restart)
    tooth_count: int | None
    teeth: tuple[dict, ...]  # the close-up's per-tooth measurements, as traced in teeth_json
    t_done_s: float


class MotionRunner(Protocol):
    """What the washer motions use of the runner."""

    devices: Devices
    core: Workflow
    trace: TracePort
    settings: RunSettings
    poses: CellPoses
    vision: VisionStack
    images: ImageRing
    look: LookAhead
    alarm_book: AlarmBook
    recipe_name: str
    recipe_digest: str
    model_version: str | None
    last_feeder: tuple[np.ndarray, FeederView] | None
    last_inspection: tuple[np.ndarray, InspectionView, str] | None  # set: the close-up the screens show
    part_listeners: list[Callable[[FinishedPart], None]]
    on_progress: Callable[[Any], None] | None  # told the runner itself

    def time_scale(self) -> float: ...

    async def machine_action(self, action: Hold | Fault) -> None: ...


class WasherMotions:
    """Pick, inspect and release (pallet or reject bin) one washer: the intent is committed before the
    motion and settled after."""

    def __init__(self, runner: MotionRunner, log: FilteringBoundLogger) -> None:
        self.runner = runner  # this part uses only what its Protocol above lists
        self._log = log

    async def pick(self, action: Pick) -> None:
        d, s = self.runner.devices, self.runner.settings
        target: Target = action.target
        t0 = time.time()
        pose = target.robot_pose.offset(dz_mm=s.pick_dz_mm)
        record = self._pick_record(target, pose)
        # write-ahead: the reserved part id and what it would be recorded with, committed before the motion
        await self._intend(s.lot_id, action.part_id, "pick", detail=record)
        await d.robot.approach(pose, s.approach_dz_mm)
        await d.robot.move_to(pose, straight=True)
        await d.robot.gripper(open_=s.grip_with_open)
        if s.gripper_settle_s > 0:  # the fingers settle in the hole before the lift (recipe robot.settle_s)
            await asyncio.sleep(s.gripper_settle_s * max(self.runner.time_scale(), 0.0))
        await d.robot.depart(s.approach_dz_mm)
        inputs = await d.io.read_inputs()
        outcome = self.runner.core.picked(inputs.part_present)
        if not inputs.part_present:
            self.runner.trace.settle_intent("missed")
            self._log.warning(
                "cell.pick_failed", x_px=target.x_px, y_px=target.y_px, failed=self.runner.core.failed_picks
            )
            await d.robot.gripper(open_=not s.grip_with_open)
            if isinstance(outcome, Hold):
                await self.runner.machine_action(outcome)
            return
        attempts, flips, moves = outcome
        with self.runner.trace.transaction():
            self.runner.trace.new_part(
                s.lot_id,
                part_id=action.part_id,
                **record,
                pick_attempts=attempts,
                flips=flips,
                feeder_moves=moves,
            )
            self.runner.trace.settle_intent("picked")
            self.runner.trace.step(action.part_id, "identify", target.t_seen, target.t_seen)
            self.runner.trace.step(action.part_id, "pick", t0, time.time())
        # the arm has left the feeder: its next motion is decided now, so it overlaps the move to the rig
        seen = self.runner.last_feeder[1] if self.runner.last_feeder is not None else None
        picked_from = seen.counts if seen is not None and seen.image_ref == target.image_ref else None
        core = self.runner.core
        self.runner.look.start(core.counts_after_pick(picked_from) if picked_from is not None else None)

    def _pick_record(self, target: Target, pose: Pose) -> dict:
        return dict(
            recipe_name=self.runner.recipe_name,
            recipe_digest=self.runner.recipe_digest,
            model_version=self.runner.model_version,
            feeder_image_ref=target.image_ref,
            pick_px=(target.x_px, target.y_px),
            pick_feeder_mm=target.feeder_mm,
            pick_robot=list(pose.as_tuple()),
            orientation_label=target.orientation,
            orientation_score=target.score,
            status="picked",
        )

    async def inspect(self, action: Inspect) -> None:
        d = self.runner.devices
        t0 = time.time()
        await d.robot.move_to(self.runner.poses.inspection)
        await self.check_held()
        self.runner.look.start()  # unless started at the depart already
        self.runner.look.arm_clear()  # the arm is out of the feeder camera's view: the look-ahead may image it
        view: InspectionView | None = None
        last_error = "no washer found in the close-up"
        for attempt in range(self.runner.settings.max_vision_retries + 1):
            frame = await d.inspection_camera.grab(self.runner.settings.camera_timeout_s)
            t_v = time.perf_counter()
            view = await asyncio.to_thread(self.runner.vision.inspect, frame.image)
            self.runner.core.counts.vision_s += time.perf_counter() - t_v
            if view.ok_image:
                break
            last_error = view.error or last_error
            self._log.warning("cell.inspect_retry", attempt=attempt + 1, error=last_error)
        assert view is not None
        self.runner.last_inspection = (frame.image, view, action.part_id)
        if not view.ok_image:
            verdict, defects = "reject", ("not_inspectable",)
            self.runner.alarm_book.alarm(
                "INSPECTION_FAILED", "warning", f"part {action.part_id}: {last_error}"
            )
            self.runner.alarm_book.clear()
        else:
            verdict, defects = ("good" if view.verdict == "ok" else "reject"), tuple(view.defect_kinds)
        self.runner.core.inspected(verdict, defects)
        with self.runner.trace.transaction():
            self.runner.trace.update_part(
                action.part_id,
                verdict=verdict,
                defects=view.defects_json if view.ok_image else [{"kind": "not_inspectable"}],
                teeth=view.teeth_json,
                tooth_count=view.tooth_count,
                status="inspected",
            )
            self.runner.trace.step(action.part_id, "inspect", t0, time.time())
        self.runner.images.closeup(action.part_id, frame.image, view, verdict)

    async def release(self, action: Place | Reject) -> None:
        d, s = self.runner.devices, self.runner.settings
        t0 = time.time()
        part = self.runner.core.in_flight
        assert part is not None
        intent = action.intent
        # write-ahead: where the washer is about to go, committed before the motion
        await self._intend(s.lot_id, part.part_id, intent.kind, pallet_id=intent.pallet_id, slot=intent.slot)
        if isinstance(action, Place):
            pose = self.slot_pose(*action.slot)
            await d.robot.approach(pose, s.approach_dz_mm)
            await d.robot.move_to(pose, straight=True)
            await self.check_held()
            await d.robot.gripper(open_=not s.grip_with_open)
            await d.robot.depart(s.approach_dz_mm)
        else:
            await d.robot.move_to(self.runner.poses.reject_drop)
            await self.check_held()
            await d.robot.gripper(open_=not s.grip_with_open)
        inputs = await d.io.read_inputs()
        verdict = part.verdict
        fault = self.runner.core.released(inputs.part_present)
        if isinstance(fault, Fault):
            await self.runner.machine_action(fault)
            return
        fields: dict = {"status": "done", "t_done": time.time(), "verdict": verdict}
        if isinstance(action, Place):
            fields |= {
                "pallet_id": str(action.pallet_id),
                "slot_row": action.slot[0],
                "slot_col": action.slot[1],
            }
        else:
            fields["reject_bin"] = "reject"
        with self.runner.trace.transaction():
            self.runner.trace.settle_intent("placed" if isinstance(action, Place) else "rejected")
            self.runner.trace.update_part(part.part_id, **fields)
            self.runner.trace.step(part.part_id, "palletize", t0, time.time(), detail=part.destination)
        self._log.info(
            "cell.part_done",
            part=part.part_id,
            verdict=verdict,
            defects=list(part.defects),
            destination=part.destination,
        )
        if self.runner.part_listeners:
            last = self.runner.last_inspection
            view = last[1] if last is not None and last[2] == part.part_id else None
            done = FinishedPart(
                part.part_id,
                verdict,
                tuple(part.defects),
                part.destination or "",
                view.tooth_count if view is not None else None,
                tuple(view.teeth_json) if view is not None else (),
                fields["t_done"],
            )
            for listener in self.runner.part_listeners:
                listener(done)
        if self.runner.on_progress:
            self.runner.on_progress(self.runner)

    async def check_held(self) -> None:
        """Before the washer in hand is imaged or let go of: is it still there? (The core decides.)"""
        inputs = await self.runner.devices.io.read_inputs()
        fault = self.runner.core.held_check(inputs.part_present)
        if fault is not None:
            if self.runner.trace.physical_state().open_intent is not None:
                self.runner.trace.settle_intent("not_done")  # the fingers never opened over the destination
            await self.runner.machine_action(fault)

    def slot_pose(self, row: int, col: int) -> Pose:
        o = self.runner.poses.pallet_origin
        R = zyz_to_matrix(o.yaw_deg, o.pitch_deg, o.roll_deg)
        dx, dy, dz = R @ np.array(
            [col * self.runner.settings.pallet_pitch_x_mm, row * self.runner.settings.pallet_pitch_y_mm, 0.0]
        )
        return o.offset(dx, dy, dz)

    async def _intend(self, *args, **kwargs) -> int:
        """Write-ahead: the intent is durable (synced) before the motion; the event loop runs on meanwhile."""
        return await self.runner.trace.intend_async(*args, **kwargs)
