"""What a runner is given besides its devices: the cell's taught poses and the lot's run settings."""

from __future__ import annotations

from dataclasses import dataclass

from adapters.protocols import Pose
from cell.core.workflow import WorkflowSettings


@dataclass(frozen=True)
class CellPoses:
    """Taught poses of the cell (robot world frame)."""

    safe: Pose  # clear of the feeder camera's field of view
    inspection: Pose  # the held washer in front of the close-up camera
    pallet_origin: Pose  # slot (row 0, col 0); +x along columns, +y along rows in the pallet frame
    reject_drop: Pose  # above the reject bin


@dataclass(frozen=True)
class RunSettings:
    lot_id: str
    target_parts: int
    pallet_rows: int
    pallet_cols: int
    pallet_pitch_x_mm: float
    pallet_pitch_y_mm: float
    reject_capacity: int
    speed_pct: int
    approach_dz_mm: float
    pick_dz_mm: float  # gripper height above the feeder plane when gripping
    grip_with_open: bool  # inner-hole grip: opening the fingers holds the part
    max_flips_without_pick: int
    max_failed_picks: int
    max_vision_retries: int
    max_empty_dispenses: int
    gripper_settle_s: float = 0.0  # wait after gripping a part before lifting it (scaled with sim time)
    #: the devices' time factor where no in-process clock gives it: 1 for a real cell; a wire-level simulated
    #: cell's served twin gives its simulators' (cell.sim.wire_cell.served_time_scale)
    device_time_scale: float = 1.0
    starved_retry_s: float = 2.0
    camera_timeout_s: float = 2.0
    lookahead: bool = True
    background_feeder_actions: int = 6  # at most this many feeder motions per trip while the robot is away

    def workflow(self) -> WorkflowSettings:
        return WorkflowSettings(
            lot_id=self.lot_id,
            target_parts=self.target_parts,
            pallet_rows=self.pallet_rows,
            pallet_cols=self.pallet_cols,
            reject_capacity=self.reject_capacity,
            max_flips_without_pick=self.max_flips_without_pick,
            max_failed_picks=self.max_failed_picks,
            max_empty_dispenses=self.max_empty_dispenses,
        )
