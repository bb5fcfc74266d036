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
from cell.controller import CellController, CellPoses, Devices, RunSettings
from cell.errors import ConfigError
from cell.recipe import Recipe
from cell.recipe_vision import inspect_params_from_recipe, params_from_recipe
from cell.strategy import FeederStrategy
from cell.vision_stack import VisionStack
from vision.calibration import Calibration
from vision.identify import IdentifyParams
from vision.teeth import InspectParams, ToothNominal


def identify_params(recipe: Recipe, px_per_mm: float | None) -> IdentifyParams:
    """The feeder-vision parameters of ``recipe`` at a camera scale of ``px_per_mm``."""
    return params_from_recipe(recipe, px_per_mm)[0]


def inspect_params(recipe: Recipe, px_per_mm: float | None = None) -> InspectParams:
    return inspect_params_from_recipe(recipe, px_per_mm)[0]


def tooth_nominal(recipe: Recipe, px_per_mm: float | None = None) -> ToothNominal:
    return inspect_params_from_recipe(recipe, px_per_mm)[1]


def washer_geometry(recipe: Recipe):
    """The recipe's nominal part as the renderer's geometry (simulation only)."""
    from sim_adapters.render import WasherGeometry

    g = recipe.geometry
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


def run_settings(recipe: Recipe, lot_id: str, target_parts: int) -> RunSettings:
    f, r, p = recipe.feeder, recipe.robot, recipe.pallet
    return RunSettings(
        lot_id=lot_id,
        target_parts=target_parts,
        pallet_rows=p.rows,
        pallet_cols=p.cols,
        pallet_pitch_x_mm=p.pitch_x_mm,
        pallet_pitch_y_mm=p.pitch_y_mm,
        reject_capacity=p.reject_capacity,
        speed_pct=r.speed_pct,
        approach_dz_mm=r.approach_dz_mm,
        pick_dz_mm=r.pick_dz_mm + recipe.geometry.thickness_mm / 2,
        grip_with_open=r.grip_with == "open",
        max_flips_without_pick=f.max_flips_without_pick,
        max_failed_picks=f.max_failed_picks,
        max_vision_retries=f.max_vision_retries,
        max_empty_dispenses=f.max_empty_dispenses,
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
    recipe: Recipe,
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
        twin = Twin(twin_config(cfg, recipe, calibration, seed=seed, hopper_parts=hopper_parts))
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
    recipe: Recipe,
    calibration: Calibration,
    *,
    seed: int | None = None,
    hopper_parts: int | None = None,
):
    from sim_adapters.twin import TwinConfig

    sim, p = cfg.simulation, recipe.pallet
    rd = cfg.poses.reject_drop
    return TwinConfig(
        geometry=washer_geometry(recipe),
        calibration=calibration,
        feeder_frame=calibration.feeder_frame.as_tuple(),
        pallet_origin=tuple(cfg.poses.pallet_origin),
        pallet_rows=p.rows,
        pallet_cols=p.cols,
        pallet_pitch_x_mm=p.pitch_x_mm,
        pallet_pitch_y_mm=p.pitch_y_mm,
        reject_bin=(rd[0], rd[1], 60.0),
        inspection_pose=tuple(cfg.poses.inspection),
        hopper_parts=sim.hopper_parts if hopper_parts is None else hopper_parts,
        defect_rate=sim.defect_rate,
        seed=sim.seed if seed is None else seed,
        miss_rate=sim.miss_rate,
        drop_rate=sim.drop_rate,
        closeup_px_per_mm=cfg.calibration.inspection_px_per_mm or 29.5,
        grip_with_open=recipe.robot.grip_with == "open",
    )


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
    from adapters.vplus import VPlusRobot, WorkspaceEnvelope

    w = cfg.workspace
    envelope = WorkspaceEnvelope(*w.x_mm, *w.y_mm, *w.z_mm)
    try:
        io_map = IOMap.from_dict({**d.io.map, "device_id": d.io.device_id}, where="devices.io.map")
    except ValueError as exc:
        raise ConfigError(cfg.name, str(exc)) from None
    return Devices(
        feeder=open_feeder(
            d.feeder.port, name="feeder", timing=FeederTiming(margin_s=d.feeder.timeout_margin_s)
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


def model_cache_key(recipe: Recipe, calibration: Calibration, n_images: int, seed: int) -> str:
    # "hole-scaled": models cached before the features were scaled by the hole radius are retrained.
    blob = json.dumps(
        [recipe.digest, calibration.px_per_mm, list(calibration.image_size), n_images, seed, "hole-scaled"]
    )
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def build_controller(
    devices: Devices,
    vision: VisionStack,
    recipe: Recipe,
    cfg: CellConfig,
    trace,
    *,
    lot_id: str,
    parts: int,
    model_version: str | None,
    on_progress=None,
    operator=None,
    resume: bool = False,
) -> CellController:
    return CellController(
        devices,
        vision,
        FeederStrategy.from_recipe(recipe),
        cell_poses(cfg),
        run_settings(recipe, lot_id, parts),
        trace,
        recipe_name=recipe.name,
        recipe_digest=recipe.digest,
        model_version=model_version,
        on_progress=on_progress,
        operator=operator,
        resume=resume,
        interlocks=cfg.interlocks.settings(),
    )
