"""Trains the orientation classifier: the one path of ``cell vision train`` and of a cell's own model.

Both build the features from a :class:`TrainingSetup`: the identification, the feature parameters (aligned to
the camera's principal point when there is one: the calibration's, or the rendered camera's for rendered
scenes) and the threshold policy; :func:`setup_for_plan` derives it from a compiled recipe plan, so the
command line and the cell train on the same features for the same recipe and camera. :func:`train` compares
the classifiers on grouped folds with the threshold tuned there (``vision.orientation``), and
:func:`next_steps` says what to change when no classifier qualifies.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from cell.plan import RecipePlan
from vision.features import FeatureParams
from vision.identify import IdentifyParams
from vision.orientation import (
    GATE_MAX_UNKNOWN_FRAC,
    GATE_MIN_F,
    MIN_IMAGES_PER_CLASS,
    ComparisonTable,
    OrientationModel,
    TrainingSet,
    build_training_set,
    images_per_class,
)

#: The renderer's default frame (rows, cols): the lab's 1024x768 feeder camera.
RENDER_SIZE_RC = (768, 1024)
#: washers in a rendered training scene, where they fit (sim_adapters.render.washers_that_fit)
SCENE_WASHERS = 60
#: An image whose held-out answers disagree with its labels this often is named in the advice.
SUSPECT_LABEL_FRAC = 0.25


def rendered_principal_point(size_rc: tuple[int, int] = RENDER_SIZE_RC) -> tuple[float, float]:
    """The principal point of the renderer's camera (``sim_adapters.render``: an ideal pinhole looking
    straight down through the image centre), px."""
    h, w = size_rc
    return ((w - 1) / 2.0, (h - 1) / 2.0)


@dataclass(frozen=True)
class TrainingSetup:
    """What a classifier is trained with. ``min_confidence``: the threshold when ``tune`` is off (given on
    the command line), and where fewer than 2 folds leave nothing to tune on."""

    identify: IdentifyParams
    features: FeatureParams
    min_confidence: float
    recipe_digest: str | None = None
    tune: bool = True


def setup_for_plan(plan: RecipePlan, *, fixed_confidence: float | None = None) -> TrainingSetup:
    """The setup of a compiled recipe plan: its feeder identification, its features (aligned to the plan's
    principal point), the recipe's ``min_confidence`` as the fallback threshold, its vision digest.
    ``fixed_confidence``: no tuning, this threshold."""
    return TrainingSetup(
        identify=plan.feeder_identify(),
        features=plan.features,
        min_confidence=plan.min_confidence if fixed_confidence is None else float(fixed_confidence),
        recipe_digest=plan.vision_digest,
        tune=fixed_confidence is None,
    )


def setup_without_recipe(
    identify: IdentifyParams,
    principal_point_xy_px: tuple[float, float] | None,
    *,
    fixed_confidence: float | None = None,
) -> TrainingSetup:
    """A setup without a recipe: the default feature grid, aligned to ``principal_point_xy_px`` (phase
    features off without one), 0.9 as the fallback threshold."""
    return TrainingSetup(
        identify=identify,
        features=FeatureParams.for_camera(principal_point_xy_px),
        min_confidence=0.9 if fixed_confidence is None else float(fixed_confidence),
        recipe_digest=None,
        tune=fixed_confidence is None,
    )


def training_set(
    setup: TrainingSetup, images: Sequence[np.ndarray], labels: Sequence[Any], names: Sequence[str]
) -> TrainingSet:
    """The features and labels of every labelled, pickable washer (one group per image)."""
    return build_training_set(images, labels, setup.identify, setup.features, names=names)


def train(setup: TrainingSetup, data: TrainingSet, *, seed: int, description: str) -> OrientationModel:
    """Compare the classifiers on grouped folds of ``data`` (threshold tuned there unless fixed), refit the
    one the rule ranks first on all images. ``model.comparison`` says whether it qualifies."""
    return OrientationModel.fit(
        data,
        identify_params=setup.identify,
        min_confidence=setup.min_confidence,
        recipe_digest=setup.recipe_digest,
        seed=seed,
        description=description,
        tune=setup.tune,
    )


def synthetic_scenes(
    n_images: int,
    seed: int,
    *,
    geometry=None,
    px_per_mm: float = 2.9,
    n_washers: int | None = None,
    lighting: str = "mixed",
    size_rc: tuple[int, int] = RENDER_SIZE_RC,
) -> tuple[list, list, Any]:
    """Rendered training scenes: both orientations in every image, truth labels.

    ``lighting="mixed"`` alternates the backlit and front-lit presets and moves the lamp, its gain and the
    ambient level per image (seeded), so the model does not learn one light; ``"backlit"`` renders every
    image with the backlit preset. ``n_washers`` per image: 60, or as many as fit apart where the washers are
    large in the image (a 26 mm washer at 3.2 px/mm: 37). Returns (images, truths, geometry); the default
    geometry is a 16.4 mm KArtridge washer."""
    from sim_adapters.render import Lighting, random_feeder_scene, washers_that_fit
    from sim_adapters.washer_model import WasherGeometry

    geometry = geometry or WasherGeometry.kartridge(16.4)
    if n_washers is None:
        n_washers = min(SCENE_WASHERS, washers_that_fit(geometry, px_per_mm, size_rc))
    rng = np.random.default_rng(seed)
    images, truths = [], []
    for k in range(n_images):
        if lighting == "backlit" or (lighting == "mixed" and k % 2 == 0):
            base = Lighting.backlit()
        else:
            base = Lighting.frontlit_grey()
        if lighting == "mixed":
            lx, ly, lz = base.lamp_xyz_mm
            ang = rng.uniform(0, 2 * np.pi)
            dist = np.hypot(lx, ly) * rng.uniform(0.6, 1.3)
            base = dataclasses.replace(
                base,
                lamp_xyz_mm=(
                    float(dist * np.cos(ang)),
                    float(dist * np.sin(ang)),
                    float(lz * rng.uniform(0.8, 1.25)),
                ),
                lamp_gain=float(base.lamp_gain * rng.uniform(0.7, 1.3)),
                ambient=float(base.ambient * rng.uniform(0.8, 1.2)),
            )
        img, truth = random_feeder_scene(
            int(seed * 100003 + k),
            n_washers,
            geometry,
            px_per_mm=px_per_mm,
            lighting=base,
            n_touching_pairs=2,
            n_border_cut=2,
            debris=4,
            size_rc=size_rc,
        )
        images.append(img)
        truths.append(truth)
    return images, truths, geometry


def next_steps(
    table: ComparisonTable, data: TrainingSet, setup: TrainingSetup, *, synthetic_images: int | None = None
) -> list[str]:
    """What to change when no classifier qualifies, most likely cause first (empty when one does). The
    words name the command line's flags: ``cell vision train`` prints them after its refusal."""
    if table.qualified:
        return []
    best = table.row(table.chosen)
    out: list[str] = []
    if setup.features.align == "none":
        out.append(
            "the features have no principal point (align none: the parallax and shading cues are off): "
            "give the feeder camera's calibration with --config CELL.yaml, or --principal-point X Y (px)"
        )
    per_class = images_per_class(data)
    if synthetic_images is not None:
        out.append(
            f"render more scenes: --synthetic {max(2 * synthetic_images, 16)} (now {synthetic_images}), or "
            "another set with --seed"
        )
    else:
        few = [f"{k} {name}" for name, k in per_class.items() if k < 2 * MIN_IMAGES_PER_CLASS]
        if few:
            out.append(
                "add labelled images: at least "
                f"{2 * MIN_IMAGES_PER_CLASS} per side (now {', '.join(few)}), e.g. more --correct / --incorrect"
            )
        if best.worst_fp_picked > 0:
            out.append(
                "upside-down washers were picked on a held-out image: add images of the 'incorrect' side "
                "(--incorrect, or 'incorrect' rows in --labels)"
            )
    suspects = [e for e in table.image_errors if e.n_wrong / e.n_washers >= SUSPECT_LABEL_FRAC]
    for e in suspects[:3]:
        out.append(
            f"check the labels of {e.image}: labelled {e.label}, but {e.n_wrong} of its {e.n_washers} "
            f"washers were classified otherwise by a model not trained on it"
        )
    unsure = best.worst_unknown_frac > GATE_MAX_UNKNOWN_FRAC or not best.worst_f_picked >= GATE_MIN_F
    if unsure and best.f >= GATE_MIN_F and best.worst_fp_picked == 0:
        out.append(
            f"{best.name} separates the held-out washers (plain F {best.f:.3f}) but is unsure on some "
            "images: more images like those of its worst fold help most"
        )
    return out
