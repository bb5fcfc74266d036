"""Putting a cell together from its config and a recipe: devices, calibration, vision, controller.

The only module that knows which adapter class serves which config ``kind``; everything else talks to the
device protocols.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

from cell.config import CellConfig, resolve_path
from cell.errors import ConfigError
from cell.image_ring import ImageRing
from cell.plan import RecipePlan
from cell.recipe import Geometry
from cell.runner import CellController, CellPoses, Devices, RunSettings
from cell.vision_stack import VisionStack
from vision.calibration import Calibration


def washer_geometry(g: Geometry):
    """A recipe's nominal part (``recipe.geometry`` or ``plan.geometry``) as the renderer's geometry
    (simulation only)."""
    from sim_adapters.render import WasherGeometry

    return WasherGeometry(
        od_mm=g.od_mm,
        id_mm=g.id_mm,
        root_d_mm=g.root_d_mm,
        thickness_mm=g.thickness_mm,
        tooth_count=g.tooth_count,
        pitch_deg=g.pitch_deg,
        notch_positions_deg=tuple(g.notch_positions_deg),
        tooth_width_mm=g.tooth_width_mm,
        tooth_length_mm=g.tooth_length_mm,
        bend_deg=g.bend_deg,
    )


def load_calibration(cfg: CellConfig, cfg_path: Path) -> Calibration:
    c = cfg.calibration
    if c.synthetic is not None:
        s = c.synthetic
        return Calibration.synthetic(
            image_size=tuple(s.image_size),
            px_per_mm=s.px_per_mm,
            feeder_frame_pose=tuple(s.feeder_frame),
            origin_px=tuple(s.origin_px),
        )
    path = resolve_path(cfg_path, c.file)
    return Calibration.load(path)


def run_settings(plan: RecipePlan, lot_id: str, target_parts: int) -> RunSettings:
    return RunSettings(
        lot_id=lot_id,
        target_parts=target_parts,
        pallet_rows=plan.pallet_rows,
        pallet_cols=plan.pallet_cols,
        pallet_pitch_x_mm=plan.pallet_pitch_x_mm,
        pallet_pitch_y_mm=plan.pallet_pitch_y_mm,
        reject_capacity=plan.reject_capacity,
        speed_pct=plan.speed_pct,
        approach_dz_mm=plan.approach_dz_mm,
        pick_dz_mm=plan.pick_dz_mm,
        grip_with_open=plan.grip_with_open,
        gripper_settle_s=plan.settle_s,
        max_flips_without_pick=plan.max_flips_without_pick,
        max_failed_picks=plan.max_failed_picks,
        max_vision_retries=plan.max_vision_retries,
        max_empty_dispenses=plan.max_empty_dispenses,
    )


def cell_poses(cfg: CellConfig) -> CellPoses:
    return CellPoses(
        safe=cfg.pose("safe"),
        inspection=cfg.pose("inspection"),
        pallet_origin=cfg.pose("pallet_origin"),
        reject_drop=cfg.pose("reject_drop"),
    )


@dataclass
class SimCell:
    """The twin and the in-process devices of a fully simulated cell."""

    twin: object
    clock: object
    devices: Devices


def build_sim_cell(
    cfg: CellConfig,
    plan: RecipePlan,
    calibration: Calibration,
    *,
    seed: int | None = None,
    hopper_parts: int | None = None,
    time_scale: float | None = None,
) -> SimCell:
    from sim_adapters.inproc import SimCamera, SimClock, SimFeeder, SimIO, SimRobot
    from sim_adapters.twin import Twin

    if cfg.simulation.served_twin:
        from sim_adapters.twin_link import connect_twin

        try:
            twin = connect_twin(cfg.simulation.twin_socket)
        except (OSError, EOFError) as exc:
            raise ConfigError(
                "simulation.twin_socket",
                f"no twin served at {cfg.simulation.twin_socket} ({exc}): start `cell sim twin --config ...` first",
            ) from None
    else:
        twin = Twin(twin_config(cfg, plan, calibration, seed=seed, hopper_parts=hopper_parts))
    clock = SimClock(cfg.simulation.time_scale if time_scale is None else time_scale)
    devices = Devices(
        feeder=SimFeeder(twin, clock),
        robot=SimRobot(twin, clock, home=cfg.pose("safe")),
        feeder_camera=SimCamera(twin, clock, "feeder"),
        inspection_camera=SimCamera(twin, clock, "inspection"),
        io=SimIO(twin),
    )
    return SimCell(twin, clock, devices)


def twin_config(
    cfg: CellConfig,
    plan: RecipePlan,
    calibration: Calibration,
    *,
    seed: int | None = None,
    hopper_parts: int | None = None,
    time_scale: float | None = None,
):
    from sim_adapters.twin import TwinConfig

    if plan.inspection_px_per_mm is None:
        raise ConfigError(
            f"{cfg.name}: calibration.inspection_px_per_mm",
            "not set: the simulated inspection camera renders the close-up at this scale",
        )
    sim, rd = cfg.simulation, cfg.poses.reject_drop
    return TwinConfig(
        geometry=washer_geometry(plan.geometry),
        calibration=calibration,
        feeder_frame=calibration.feeder_frame.as_tuple(),
        pallet_origin=tuple(cfg.poses.pallet_origin),
        pallet_rows=plan.pallet_rows,
        pallet_cols=plan.pallet_cols,
        pallet_pitch_x_mm=plan.pallet_pitch_x_mm,
        pallet_pitch_y_mm=plan.pallet_pitch_y_mm,
        reject_bin=(rd[0], rd[1], 60.0),
        inspection_pose=tuple(cfg.poses.inspection),
        hopper_parts=sim.hopper_parts if hopper_parts is None else hopper_parts,
        defect_rate=sim.defect_rate,
        seed=sim.seed if seed is None else seed,
        miss_rate=sim.miss_rate,
        drop_rate=sim.drop_rate,
        # The simulated rig is the one the config describes: the twin renders at the plan's scale.
        closeup_px_per_mm=plan.inspection_px_per_mm,
        grip_with_open=plan.grip_with_open,
        time_scale=sim.time_scale if time_scale is None else time_scale,
    )


def workspace_envelope(cfg: CellConfig):
    """The robot adapter's envelope: the cell's workspace box."""
    from adapters.vplus import WorkspaceEnvelope

    w = cfg.workspace
    return WorkspaceEnvelope(*w.x_mm, *w.y_mm, *w.z_mm)


def build_real_devices(cfg: CellConfig) -> Devices:
    """Real adapters for every device of ``cfg`` (the config must not contain simulated devices)."""
    d = cfg.devices
    if any(
        getattr(d, n).kind == "sim" for n in ("feeder", "robot", "feeder_camera", "inspection_camera", "io")
    ):
        raise ConfigError(cfg.name, "mixing in-process simulated and real devices is not supported")
    from adapters.anyfeed import FeederTiming, open_feeder
    from adapters.gige import GigECamera
    from adapters.modbus_io import IOMap, ModbusCellIO
    from adapters.vplus import VPlusRobot

    envelope = workspace_envelope(cfg)
    try:
        io_map = IOMap.from_dict({**d.io.map, "device_id": d.io.device_id}, where="devices.io.map")
    except ValueError as exc:
        raise ConfigError(cfg.name, str(exc)) from None
    return Devices(
        feeder=open_feeder(
            d.feeder.port,
            name="feeder",
            timing=FeederTiming(margin_s=d.feeder.timeout_margin_s, after_motion_s=d.feeder.settle_s),
        ),
        robot=VPlusRobot(d.robot.host, d.robot.port, legacy=d.robot.legacy, envelope=envelope, name="robot"),
        feeder_camera=GigECamera(
            d.feeder_camera.id,
            name="camera.feeder",
            exposure_us=d.feeder_camera.exposure_us,
            gain=d.feeder_camera.gain,
            timeout_s=d.feeder_camera.timeout_s,
        ),
        inspection_camera=GigECamera(
            d.inspection_camera.id,
            name="camera.inspection",
            exposure_us=d.inspection_camera.exposure_us,
            gain=d.inspection_camera.gain,
            timeout_s=d.inspection_camera.timeout_s,
        ),
        io=ModbusCellIO(d.io.host, d.io.port, io_map=io_map, name="io"),
    )


def model_cache_key(plan: RecipePlan, calibration: Calibration, n_images: int, seed: int) -> str:
    # The vision digest: a change of robot speed or feeder motions reuses the model. "hole-scaled": models
    # cached before the features were scaled by the hole radius are retrained; "tuned-folds": those trained
    # on one held-out split at the recipe's threshold, before cell.training; "frame-time": those chosen
    # before the choice weighed the deployed prediction time (vision.choice).
    blob = json.dumps(
        [
            plan.vision_digest,
            calibration.px_per_mm,
            list(calibration.image_size),
            n_images,
            seed,
            "hole-scaled",
            "tuned-folds",
            "frame-time",
        ]
    )
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def build_controller(
    devices: Devices,
    vision: VisionStack,
    plan: RecipePlan,
    cfg: CellConfig,
    trace,
    *,
    lot_id: str,
    parts: int,
    model_version: str | None,
    on_progress=None,
    operator=None,
    resume: bool = False,
    images: ImageRing | None = None,
) -> CellController:
    return CellController(
        devices,
        vision,
        plan.feeder_strategy(),
        cell_poses(cfg),
        run_settings(plan, lot_id, parts),
        trace,
        recipe_name=plan.recipe_name,
        recipe_digest=plan.recipe_digest,
        model_version=model_version,
        on_progress=on_progress,
        operator=operator,
        resume=resume,
        interlocks=cfg.interlocks.settings(),
        images=images,
    )
