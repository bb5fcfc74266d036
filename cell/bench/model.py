"""The deployed orientation model on the bench: the model a cell deploys (or a model file), timed on a frame.

:func:`deployed_model` obtains the model the way the cell does (``cell.model_store.obtain_model``: the
config's pinned file, or for a simulated cell the model trained through ``cell.training`` on rendered scenes
and cached under ``out/models``), or loads the file given. :func:`cell_frame` renders a feeder frame of the
cell (its calibration's camera and scale, the recipe's washer, the backlight of the simulated cell) with
:data:`~vision.choice.FRAME_WASHERS` washers, or 10 % fewer until they fit, and measures their features with the
model's own parameters. :func:`bench_model` times the model's prediction of exactly that many washers (the
measured washers' feature rows repeated in turn where fewer fit in the frame) per frame and per washer:
what the cell runs (``OrientationModel.predict_features``), its classifier alone, and scikit-learn's own
``predict_proba`` of the same pipeline, and checks the two give the same bits.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from vision.choice import FRAME_BUDGET_MS, FRAME_WASHERS
from vision.orientation import OrientationModel


@dataclass(frozen=True)
class DeployedModel:
    """A model and where it came from: ``source`` says how it was obtained, ``version`` as the trace has it."""

    model: OrientationModel
    source: str
    version: str
    plan: Any  # cell.plan.RecipePlan of the cell and recipe
    calibration: Any  # vision.calibration.Calibration of the cell's feeder camera


@dataclass(frozen=True)
class CellFrame:
    """A rendered feeder frame of the cell and the features of its washers as the model measures them."""

    image: np.ndarray
    identification: Any  # vision.identify.Identification
    rows: np.ndarray  # float32 feature rows of the measured washers (finite)
    n_rendered: int


def deployed_model(
    config: str = "sim", recipe: str = "ka-real", model_path: str | None = None
) -> DeployedModel:
    """The model cell ``config`` deploys for ``recipe`` (trained or loaded as ``cell run`` does), or the
    model file ``model_path`` (its own parameters; the cell's camera for the frame)."""
    from cell import assemble
    from cell.config import load_config
    from cell.model_store import model_version, obtain_model
    from cell.plan import plan_for_cell
    from cell.recipe import load_recipe

    cfg, cfg_path = load_config(config)
    calibration = assemble.load_calibration(cfg, cfg_path)
    plan = plan_for_cell(load_recipe(recipe), cfg, calibration)
    if model_path is not None:
        path = Path(model_path)
        model = OrientationModel.load(path)
        return DeployedModel(model, f"model file {path}", model_version(model, path), plan, calibration)
    if cfg.model.file is not None:
        source = f"cell {cfg.name}: its pinned model file {cfg.model.file}"
    else:
        source = (
            f"cell {cfg.name}: trained through cell.training on {cfg.model.train_synthetic_images} rendered "
            f"scenes (seed {cfg.model.seed}), as the cell trains it, or its cached copy"
        )
    model, version = obtain_model(cfg, cfg_path, plan, calibration)
    return DeployedModel(model, f"{source}, recipe {plan.recipe_name}", version, plan, calibration)


def cell_frame(deployed: DeployedModel, seed: int = 0, n_washers: int = FRAME_WASHERS) -> CellFrame:
    """A frame of the cell's feeder camera with ``n_washers`` washers of the recipe (10 % fewer in turn where
    they do not fit), identified and measured with the model's parameters."""
    from cell.assemble import washer_geometry
    from sim_adapters.render import random_feeder_scene
    from vision.features import feature_radii, polar_features
    from vision.identify import identify

    w, h = deployed.calibration.image_size
    geometry = washer_geometry(deployed.plan.geometry)
    n = n_washers
    while True:
        try:
            image, _ = random_feeder_scene(
                seed, n, geometry, px_per_mm=deployed.calibration.px_per_mm, size_rc=(h, w)
            )
            break
        except ValueError:  # the parts do not fit: 10 % fewer (each try costs a placement search)
            if n <= 1:
                raise
            n = max(1, int(n * 0.9))
    model = deployed.model
    ident = identify(image, model.identify_params or deployed.plan.feeder_identify())
    ws = ident.washers
    radii, _ = feature_radii(
        np.array([x.radius_px for x in ws]), np.array([x.hole_radius_px for x in ws]), model.feature_params
    )
    X, _ = polar_features(image, np.array([(x.x_px, x.y_px) for x in ws]), radii, model.feature_params)
    X = np.asarray(X, np.float32)
    return CellFrame(image, ident, X[np.isfinite(X).all(axis=1)], n)


def _timings_ms(fn: Callable[[], Any], repeats: int) -> dict[str, float]:
    """Wall median and 95th percentile, and the least CPU time, of ``fn`` over ``repeats`` runs (after 2)."""
    for _ in range(2):
        fn()
    wall, cpu = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        cpu.append(time.process_time() - c0)
        wall.append(time.perf_counter() - t0)
    wall.sort()
    p95 = wall[min(len(wall) - 1, int(round(0.95 * (len(wall) - 1))))]
    return {
        "median": round(statistics.median(wall) * 1e3, 4),
        "p95": round(p95 * 1e3, 4),
        "cpu_min": round(min(cpu) * 1e3, 4),
        "n": repeats,
    }


def _per_washer_us(t: dict[str, float], n: int) -> dict[str, float]:
    return {k: round(v * 1e3 / n, 3) for k, v in t.items() if k != "n"}


def bench_model(deployed: DeployedModel, frame: CellFrame, repeats: int = 50) -> dict[str, Any]:
    """The model's prediction of a :data:`FRAME_WASHERS`-washer frame: per frame (ms) and per washer (µs)."""
    import sklearn

    from vision.fast_proba import fast_path_name

    model = deployed.model
    if not len(frame.rows):
        raise ValueError("bench_model: no washer of the rendered frame could be measured")
    rows = np.ascontiguousarray(frame.rows[np.arange(FRAME_WASHERS) % len(frame.rows)])
    predict = _timings_ms(lambda: model.predict_features(rows), repeats)
    with sklearn.config_context(assume_finite=True):  # as predict_features calls them
        classifier = _timings_ms(lambda: model._proba(rows), repeats)
        reference = _timings_ms(lambda: model.pipeline.predict_proba(rows), max(5, repeats // 5))
        same_bits = bool(np.array_equal(model._proba(rows), model.pipeline.predict_proba(rows)))
    table = model.comparison
    return {
        "source": deployed.source,
        "version": deployed.version,
        "classifier": model.classifier,
        "evaluated_as": fast_path_name(model.pipeline),
        "qualified": table.qualified if table is not None else None,
        "min_confidence": model.min_confidence,
        "frame": {
            "washers": FRAME_WASHERS,
            "rendered": frame.n_rendered,
            "identified": len(frame.identification.washers),
            "measured": int(len(frame.rows)),
            "image": f"{frame.image.shape[1]}x{frame.image.shape[0]}",
            "px_per_mm": deployed.calibration.px_per_mm,
        },
        "predict_ms": predict,
        "predict_us_per_washer": _per_washer_us(predict, FRAME_WASHERS),
        "classifier_ms": classifier,
        "sklearn_predict_proba_ms": reference,
        "speedup_vs_sklearn": round(reference["cpu_min"] / max(classifier["cpu_min"], 1e-6), 1),
        "same_bits_as_sklearn": same_bits,
        "budget_ms": FRAME_BUDGET_MS,
        "comparison": table.format_table() if table is not None else None,
    }


def format_model_bench(r: dict[str, Any]) -> list[str]:
    """The lines ``cell bench vision`` prints for :func:`bench_model`'s result."""
    f = r["frame"]
    p, c, s = r["predict_ms"], r["classifier_ms"], r["sklearn_predict_proba_ms"]
    qualified = {True: "qualifies", False: "does NOT qualify", None: "no comparison in the file"}[
        r["qualified"]
    ]
    return [
        f"  deployed model: {r['classifier']} ({r['evaluated_as']}; {qualified}; threshold {r['min_confidence']:g})",
        f"    from {r['source']}",
        f"    version {r['version']}",
        f"    frame: {f['washers']} washers, the feature rows of the {f['measured']} measured of {f['rendered']} "
        f"rendered on a {f['image']} cell frame at {f['px_per_mm']:g} px/mm, in turn",
        f"    {'predict (the cell)':26s} median {p['median']:8.3f}  p95 {p['p95']:8.3f}  cpu min {p['cpu_min']:8.3f}"
        f" ms/frame  (target <= {r['budget_ms']:g} ms)",
        f"    {'':26s} median {r['predict_us_per_washer']['median']:8.2f}  "
        f"p95 {r['predict_us_per_washer']['p95']:8.2f}  cpu min {r['predict_us_per_washer']['cpu_min']:8.2f}"
        " µs/washer",
        f"    {'  of which the classifier':26s} median {c['median']:8.3f}  p95 {c['p95']:8.3f}  "
        f"cpu min {c['cpu_min']:8.3f} ms/frame",
        f"    {'scikit-learn predict_proba':26s} median {s['median']:8.3f}  p95 {s['p95']:8.3f}  "
        f"cpu min {s['cpu_min']:8.3f} ms/frame ({r['speedup_vs_sklearn']:g}x the deployed path's cpu)",
        f"    same bits as scikit-learn on this frame: {'yes' if r['same_bits_as_sklearn'] else 'NO'}",
    ]
