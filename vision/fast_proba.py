"""The deployed classifier's ``predict_proba`` compiled from a fitted pipeline: the calibrated AdaBoost of
stumps (``vision.stumps``) and the calibrated random forest (``vision.forest``) as arrays, the same bits as
scikit-learn; None for every other model, which keeps scikit-learn's own path.

Both are the ``CalibratedClassifierCV(..., method="sigmoid", ensemble=False)`` that
``vision.orientation.make_classifier`` builds: one calibrated classifier, one Platt sigmoid on the base
model's class-1 score. The pipeline's transforms before it (none for these two) are applied as fitted.
:func:`frame_ms` times what a model deploys on one feeder frame, for the classifier choice.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from vision.choice import FRAME_WASHERS
from vision.platt import PlattSigmoid

__all__ = ["compile_proba", "deployed_proba", "fast_path_name", "frame_ms"]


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
    transforms, or None."""
    from vision.forest import forest_vote
    from vision.stumps import stump_ensemble

    unwrapped = _calibrated_base(pipeline)
    if unwrapped is None:
        return None
    transforms, base, sigmoid = unwrapped
    model = stump_ensemble(base, sigmoid) or forest_vote(base, base.classes_, sigmoid)
    return (transforms, model) if model is not None else None


def fast_path_name(pipeline) -> str:
    """How ``pipeline`` is evaluated when deployed: "stumps as arrays", "forest as arrays" or "scikit-learn"."""
    from vision.forest import ForestVote

    compiled = _compiled_model(pipeline)
    if compiled is None:
        return "scikit-learn"
    return "forest as arrays" if isinstance(compiled[1], ForestVote) else "stumps as arrays"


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
