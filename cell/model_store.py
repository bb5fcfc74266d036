"""Where a cell's orientation classifier comes from: the model an approved recipe version pinned, the cell's
trained model file, or (simulated cells) one trained at start-up on rendered feeder scenes and cached by what it
depends on."""

from __future__ import annotations

import contextlib
import fcntl
import os
from collections.abc import Iterator
from pathlib import Path

import structlog

from cell.config import CellConfig, resolve_path
from cell.errors import ConfigError, InputError
from cell.plan import RecipePlan
from vision.calibration import Calibration
from vision.errors import VisionInputError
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


def pin_refusal(pin) -> str | None:
    """Why the model an approval pinned (a :class:`cell.recipe_release.ModelPin`) cannot be used, or None."""
    from vision.orientation import file_sha256

    path = Path(pin.file)
    if not path.is_file():
        return f"the model its approval pinned, {path}, is missing: qualify and approve it again"
    got = file_sha256(path)
    if got != pin.sha256:
        return (
            f"the model its approval pinned, {path}, has sha256 {got[:12]}..., not the pinned "
            f"{pin.sha256[:12]}... (another or a changed file): qualify and approve it again"
        )
    return None


def pinned_model(pin, plan: RecipePlan, where: str) -> tuple[OrientationModel, str]:
    """The model an approval pinned (``pin``: a :class:`cell.recipe_release.ModelPin`), checked against its
    sha256 and the plan's vision digest; :class:`InputError` naming ``where`` (the recipe's field) and the file if
    it is missing or another."""
    why = pin_refusal(pin)
    if why is not None:
        raise InputError(where, why)
    path = Path(pin.file)
    try:
        model = OrientationModel.load(path, expect_recipe_digest=plan.vision_digest, expect_sha256=pin.sha256)
    except VisionInputError as exc:
        raise InputError(where, f"the model its approval pinned is refused: {exc}") from None
    return model, model_version(model, path)


def obtain_model(
    cfg: CellConfig, cfg_path: Path, plan: RecipePlan, calibration: Calibration, *, release=None
) -> tuple[OrientationModel, str]:
    """The orientation model of this cell and recipe plan, and its version string for the trace. ``release``:
    the approved :class:`cell.recipe_release.RecipeVersion` the lot runs; the model its approval pinned comes
    before the cell config's (:func:`pinned_model`)."""
    if release is not None and release.model_pin is not None:
        return pinned_model(release.model_pin, plan, "vision.orientation.model")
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
    path.parent.mkdir(parents=True, exist_ok=True)
    # Two processes that need the same model (two simulated cells starting at once) train it once: the second
    # waits for the first and loads its file.
    with _training_lock(path):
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
        model.save(path)
    return model, model_version(model, path)


@contextlib.contextmanager
def _training_lock(path: Path) -> Iterator[None]:
    """Hold the cache entry ``path`` (an OS lock on ``path.lock``, released when the process ends)."""
    fd = os.open(f"{path}.lock", os.O_RDWR | os.O_CREAT | getattr(os, "O_CLOEXEC", 0), 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)
