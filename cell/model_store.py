"""Where a cell's orientation classifier comes from: a trained model file, or (simulated cells) one trained
at start-up on rendered feeder scenes and cached by what it depends on."""

from __future__ import annotations

from pathlib import Path

import structlog

from cell.config import CellConfig, resolve_path
from cell.errors import ConfigError
from cell.plan import RecipePlan
from vision.calibration import Calibration
from vision.orientation import OrientationModel

log = structlog.get_logger("cell.model_store")
CACHE_DIR = Path("out/models")


def model_version(model: OrientationModel, path: Path | None) -> str:
    """A short, stable identity of the model for the trace: file stem + classifier + creation time."""
    stem = path.stem if path else "memory"
    return f"{stem}:{model.classifier}:{model.created}"


def rendered_scenes(
    plan: RecipePlan, calibration: Calibration, n_images: int, seed: int
) -> tuple[list, list]:
    """Feeder scenes of the plan's part rendered with the calibration's camera under the simulated cell's
    backlight, both orientations in each, and their truths (what a cell trains on, and the Recipes area
    labels from)."""
    from cell.assemble import washer_geometry
    from cell.training import synthetic_scenes

    w, h = calibration.image_size
    images, truths, _ = synthetic_scenes(
        n_images,
        seed,
        geometry=washer_geometry(plan.geometry),
        px_per_mm=calibration.px_per_mm,
        lighting="backlit",
        size_rc=(h, w),
    )
    return images, truths


def train_synthetic(plan: RecipePlan, calibration: Calibration, n_images: int, seed: int) -> OrientationModel:
    """Train on ``n_images`` rendered feeder scenes (both orientations in every image, truth labels) through
    :mod:`cell.training`, the path ``cell vision train`` takes: grouped folds over the images, the threshold
    tuned there. The scenes are rendered with the calibration's camera under the simulated cell's backlight;
    the identification and the features (aligned to the calibration's principal point) are the plan's."""
    from cell.training import setup_for_plan, train, training_set

    images, truths = rendered_scenes(plan, calibration, n_images, seed)
    setup = setup_for_plan(plan)
    names = [f"synthetic seed {seed} #{k}" for k in range(n_images)]
    data = training_set(setup, images, truths, names)
    return train(
        setup, data, seed=seed, description=f"{n_images} rendered feeder scenes (backlit), seed {seed}"
    )


def obtain_model(
    cfg: CellConfig, cfg_path: Path, plan: RecipePlan, calibration: Calibration
) -> tuple[OrientationModel, str]:
    """The orientation model of this cell and recipe plan, and its version string for the trace."""
    if cfg.model.file is not None:
        path = resolve_path(cfg_path, cfg.model.file)
        if cfg.model.sha256 is None:
            raise ConfigError(
                f"{cfg_path}: model.sha256",
                f"not set: pin the model file {path} with its sha256 (printed by `cell vision train`)",
            )
        model = OrientationModel.load(
            path, expect_recipe_digest=plan.vision_digest, expect_sha256=cfg.model.sha256
        )
        return model, model_version(model, path)
    from cell.assemble import model_cache_key

    n, seed = cfg.model.train_synthetic_images, cfg.model.seed
    path = CACHE_DIR / f"{plan.recipe_name}-{model_cache_key(plan, calibration, n, seed)}.model"
    if path.exists():
        try:
            model = OrientationModel.load(path, expect_recipe_digest=plan.vision_digest)
            return model, model_version(model, path)
        except Exception as exc:  # noqa: BLE001 - a stale cache entry is retrained, never trusted
            log.warning("model_store.cache_refused", path=str(path), error=str(exc))
    log.info("model_store.training", recipe=plan.recipe_name, images=n, seed=seed)
    model = train_synthetic(plan, calibration, n, seed)
    failures = model.comparison.gate_failures() if model.comparison else []
    if failures:  # simulated cells only: the lot runs, but the log says the model would not qualify
        log.warning("model_store.not_qualified", classifier=model.classifier, reasons=failures)
    path.parent.mkdir(parents=True, exist_ok=True)
    model.save(path)
    return model, model_version(model, path)
