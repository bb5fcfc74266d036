"""The deployed classifier's ``predict_proba`` compiled from a fitted pipeline: the calibrated AdaBoost of
stumps (``vision.stumps``), the calibrated random forest and the plain decision tree (``vision.forest``) as
arrays, the same bits as scikit-learn; None for every other model, which keeps scikit-learn's own path.
A model file stores these arrays beside its pipeline (:func:`deployed_form`), so that a cell loads and runs
its classifier without importing scikit-learn or skops, which took about 2 s of every cell's start-up.

Both are the ``CalibratedClassifierCV(..., method="sigmoid", ensemble=False)`` that
``vision.orientation.make_classifier`` builds: one calibrated classifier, one Platt sigmoid on the base
model's class-1 score. The pipeline's transforms before it (none for these two) are applied as fitted.
:func:`frame_ms` times what a model deploys on one feeder frame, for the classifier choice.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, fields

import numpy as np

from vision.choice import FRAME_WASHERS
from vision.platt import PlattSigmoid

__all__ = [
    "DeployedForm",
    "compile_proba",
    "deployed_form",
    "deployed_proba",
    "fast_path_name",
    "form_proba",
    "frame_ms",
]


def _calibrated_base(pipeline) -> tuple[list, object, PlattSigmoid] | None:
    """(transforms, base estimator, sigmoid) of a pipeline ending in a binary sigmoid-calibrated classifier
    with one calibrated classifier; None for anything else."""
    from sklearn.calibration import CalibratedClassifierCV

    steps = getattr(pipeline, "steps", None)
    if not steps:
        return None
    final = steps[-1][1]
    if not isinstance(final, CalibratedClassifierCV) or final.method != "sigmoid":
        return None
    fitted = getattr(final, "calibrated_classifiers_", None)
    if not fitted or len(fitted) != 1 or len(final.classes_) != 2:
        return None
    calibrated = fitted[0]
    base = calibrated.estimator
    if len(calibrated.calibrators) != 1 or list(base.classes_) != list(final.classes_):
        return None
    sig = calibrated.calibrators[0]
    return [step for _name, step in steps[:-1]], base, PlattSigmoid(a=float(sig.a_), b=float(sig.b_))


def _compiled_model(pipeline):
    """The array model of ``pipeline``'s calibrated base (a StumpEnsemble or a ForestVote) and its
    transforms, or of its one uncalibrated tree (a TreeProba); or None."""
    from vision.forest import forest_vote, tree_proba
    from vision.stumps import stump_ensemble

    steps = getattr(pipeline, "steps", None)
    if steps and len(steps) == 1 and (tree := tree_proba(steps[0][1])) is not None:
        return [], tree
    unwrapped = _calibrated_base(pipeline)
    if unwrapped is None:
        return None
    transforms, base, sigmoid = unwrapped
    model = stump_ensemble(base, sigmoid) or forest_vote(base, base.classes_, sigmoid)
    return (transforms, model) if model is not None else None


def fast_path_name(pipeline) -> str:
    """How ``pipeline`` is evaluated when deployed: "stumps as arrays", "forest as arrays", "tree as arrays"
    or "scikit-learn"."""
    compiled = _compiled_model(pipeline)
    if compiled is None:
        return "scikit-learn"
    return f"{_kind(compiled[1])} as arrays"


def compile_proba(pipeline) -> Callable[[np.ndarray], np.ndarray] | None:
    """A function equal to ``pipeline.predict_proba`` for the calibrated binary AdaBoost of stumps and the
    calibrated binary random forest that ``make_classifier`` builds; None for every other model."""
    compiled = _compiled_model(pipeline)
    if compiled is None:
        return None
    transforms, model = compiled

    def predict_proba(X: np.ndarray) -> np.ndarray:
        for step in transforms:
            X = step.transform(X)
        return model.predict_proba(np.asarray(X))

    return predict_proba


@dataclass(frozen=True)
class DeployedForm:
    """A compiled model as named arrays, what a model file stores beside the pipeline so that a cell loads and
    runs its classifier without scikit-learn: ``kind`` "stumps" or "forest"; ``classes`` the pipeline's
    ``classes_``; ``arrays`` the model's :attr:`ARRAYS` plus the sigmoid's ``sigmoid_a`` and ``sigmoid_b``."""

    kind: str
    classes: tuple[int, ...]
    arrays: dict[str, np.ndarray]


def _kinds() -> dict[str, type]:
    from vision.forest import ForestVote, TreeProba
    from vision.stumps import StumpEnsemble

    return {"stumps": StumpEnsemble, "forest": ForestVote, "tree": TreeProba}


def _kind(model) -> str:
    return next(k for k, cls in _kinds().items() if isinstance(model, cls))


def _calibrated(cls: type) -> bool:
    """Whether the compiled model ``cls`` ends in a Platt sigmoid (stored as ``sigmoid_a``, ``sigmoid_b``)."""
    return "sigmoid" in {f.name for f in fields(cls)}


def deployed_form(pipeline) -> DeployedForm | None:
    """The compiled model of ``pipeline`` as arrays, for a pipeline whose calibrated classifier has no
    transforms before it (the two :func:`compile_proba` compiles, as ``make_classifier`` builds them); None
    for every other model, which is then always loaded and run by scikit-learn."""
    compiled = _compiled_model(pipeline)
    if compiled is None or compiled[0]:
        return None
    model = compiled[1]
    arrays = {name: np.asarray(getattr(model, name), dtype) for name, dtype in model.ARRAYS.items()}
    if _calibrated(type(model)):
        arrays["sigmoid_a"] = np.asarray(model.sigmoid.a, np.float64)
        arrays["sigmoid_b"] = np.asarray(model.sigmoid.b, np.float64)
    return DeployedForm(_kind(model), tuple(pipeline.classes_.tolist()), arrays)


def form_proba(form: DeployedForm) -> Callable[[np.ndarray], np.ndarray]:
    """The ``predict_proba`` of a stored :class:`DeployedForm`; ``ValueError`` naming what is missing or of
    the wrong shape (a forest's node links are checked again by the kernel on every call)."""
    cls = _kinds().get(form.kind)
    if cls is None:
        raise ValueError(f"deployed kind {form.kind!r}: not one of {', '.join(_kinds())}")
    if len(form.classes) != 2:
        raise ValueError(f"deployed classes {list(form.classes)}: a binary model has two")
    sigmoid_names = ("sigmoid_a", "sigmoid_b") if _calibrated(cls) else ()
    need = {*cls.ARRAYS, *sigmoid_names}
    if set(form.arrays) != need:
        raise ValueError(f"deployed {form.kind} arrays {sorted(form.arrays)}: expected {sorted(need)}")
    values: dict = {}
    for name, dtype in cls.ARRAYS.items():
        a = form.arrays[name]
        if a.dtype != np.dtype(dtype) or a.ndim != (0 if name == "weight_sum" else 1):
            raise ValueError(
                f"deployed {form.kind} array {name}: {a.dtype}{a.shape}, expected {np.dtype(dtype)}"
            )
        values[name] = float(a) if a.ndim == 0 else np.ascontiguousarray(a)
    for name in sigmoid_names:
        if form.arrays[name].ndim != 0 or form.arrays[name].dtype != np.float64:
            raise ValueError(
                f"deployed {form.kind} {name}: {form.arrays[name].dtype}{form.arrays[name].shape}"
            )
    sizes = {len(v) for k, v in values.items() if k not in ("roots", "weight_sum")}
    if len(sizes) != 1:
        raise ValueError(f"deployed {form.kind} arrays of different lengths {sorted(sizes)}")
    if sigmoid_names:
        values["sigmoid"] = PlattSigmoid(a=float(form.arrays["sigmoid_a"]), b=float(form.arrays["sigmoid_b"]))
    return cls(**values).predict_proba


def deployed_proba(pipeline) -> Callable[[np.ndarray], np.ndarray]:
    """What a deployed model predicts with: the compiled function where there is one, else the pipeline's own
    ``predict_proba``."""
    return compile_proba(pipeline) or pipeline.predict_proba


def frame_ms(
    proba: Callable[[np.ndarray], np.ndarray], rows: np.ndarray, n_washers: int = FRAME_WASHERS
) -> float:
    """CPU ms of ``proba`` on one frame of ``n_washers`` feature rows (``rows`` repeated in turn to fill it),
    as ``OrientationModel.predict_features`` calls it (finite rows, float32): the least of several runs after
    a warm-up, so that other work on the machine weighs little (CPU time, not wall time)."""
    import sklearn

    if not len(rows):
        return float("nan")
    frame = np.ascontiguousarray(np.asarray(rows, np.float32)[np.arange(n_washers) % len(rows)])
    best = float("inf")
    spent = 0.0
    with sklearn.config_context(assume_finite=True):
        proba(frame)
        for k in range(FRAME_MAX_RUNS):
            t0 = time.process_time()
            proba(frame)
            dt = time.process_time() - t0
            best, spent = min(best, dt), spent + dt
            if k + 1 >= FRAME_MIN_RUNS and spent >= FRAME_MIN_SPENT_S:
                break
    return best * 1e3


#: Runs of :func:`frame_ms`: at least this many, more until this much CPU time is spent, at most this many.
FRAME_MIN_RUNS = 3
FRAME_MIN_SPENT_S = 0.01
FRAME_MAX_RUNS = 30
