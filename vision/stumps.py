"""The deployed AdaBoost model evaluated as arrays: its stumps as one gather, one compare and a running sum.

scikit-learn predicts an ``AdaBoostClassifier`` by calling each of its 100 trees in turn, then the Platt
calibration on top (``CalibratedClassifierCV(..., method="sigmoid", ensemble=False)``, see
``vision.orientation.make_classifier``): about 18 ms for a feeder frame of any size, most of it per-call
overhead. The same arithmetic on arrays takes well under a millisecond. :func:`stump_ensemble` reads the fitted
parameters once (``vision.fast_proba.compile_proba`` wraps it) into arrays that give **the same bits** as the
pipeline's ``predict_proba`` (the sums run in scikit-learn's order: stump by stump, left to right), or
``None`` for any other model, which then keeps scikit-learn's own path.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from vision.platt import PlattSigmoid

__all__ = ["StumpEnsemble", "stump_ensemble"]


@dataclass(frozen=True)
class StumpEnsemble:
    """A binary AdaBoost (SAMME) of depth-1 trees with one Platt sigmoid: every array has one entry a stump.

    A stump sends a row left when ``x[feature] <= threshold`` and votes for class 1 where its leaf says so;
    a stump without a split (a pure node) has ``feature`` -1 and votes its one leaf.
    """

    feature: np.ndarray  # int64, -1: no split
    threshold: np.ndarray  # float64
    left_is_1: np.ndarray  # bool: the left leaf's class is classes_[1]
    right_is_1: np.ndarray  # bool
    weight: np.ndarray  # float64, AdaBoost's estimator weights
    weight_sum: float  # estimator_weights_.sum(), as scikit-learn takes it
    sigmoid: PlattSigmoid

    #: the arrays and their types, as a model file stores them (vision.fast_proba.deployed_form); weight_sum
    #: is stored as a 0-d array
    ARRAYS: ClassVar[dict[str, type]] = {
        "feature": np.int64,
        "threshold": np.float64,
        "left_is_1": np.bool_,
        "right_is_1": np.bool_,
        "weight": np.float64,
        "weight_sum": np.float64,
    }

    def decision(self, X: np.ndarray) -> np.ndarray:
        """AdaBoost's ``decision_function`` of the rows of ``X`` (float64, one value a row)."""
        n = len(X)
        split = self.feature >= 0
        cols = np.where(split, self.feature, 0)
        goes_left = X[:, cols] <= self.threshold  # (n, stumps); float32 promoted to float64 as the trees do
        votes_1 = np.where(goes_left, self.left_is_1, self.right_is_1)
        votes_1[:, ~split] = self.left_is_1[~split]
        w = np.broadcast_to(self.weight, (n, len(self.weight)))
        # scikit-learn: per stump, column 0 gets +w where the vote is class 0 else -w, column 1 the opposite;
        # summed stump by stump (cumsum keeps that order), divided by the weight sum, column 0 negated, added
        col0 = np.cumsum(np.where(votes_1, -w, w), axis=1)[:, -1] if len(self.weight) else np.zeros(n)
        col1 = np.cumsum(np.where(votes_1, w, -w), axis=1)[:, -1] if len(self.weight) else np.zeros(n)
        col0 = col0 / self.weight_sum
        col1 = col1 / self.weight_sum
        return -col0 + col1

    def predict_proba(self, X: np.ndarray) -> np.ndarray:
        """(n, 2) probabilities of classes_[0] and classes_[1], as ``CalibratedClassifierCV`` gives them."""
        return self.sigmoid.proba(self.decision(X))


def _stumps(ada, classes) -> tuple[np.ndarray, ...] | None:
    feature, threshold, left_1, right_1 = [], [], [], []
    for tree in ada.estimators_:
        t = tree.tree_
        if t.max_depth > 1 or list(tree.classes_) != list(classes):
            return None
        leaf_class = np.argmax(t.value[:, 0, :], axis=1)  # ties go to the first class, as predict does
        if t.children_left[0] == -1:  # a pure node: no split
            feature.append(-1)
            threshold.append(0.0)
            left_1.append(leaf_class[0] == 1)
            right_1.append(leaf_class[0] == 1)
        else:
            feature.append(int(t.feature[0]))
            threshold.append(float(t.threshold[0]))
            left_1.append(leaf_class[t.children_left[0]] == 1)
            right_1.append(leaf_class[t.children_right[0]] == 1)
    return (
        np.array(feature, np.int64),
        np.array(threshold, np.float64),
        np.array(left_1, bool),
        np.array(right_1, bool),
    )


def stump_ensemble(ada, sigmoid: PlattSigmoid) -> StumpEnsemble | None:
    """The arrays of a fitted binary ``AdaBoostClassifier`` of depth-1 trees (the base of the calibrated
    pipeline ``make_classifier("AdaBoostClassifier")`` builds, unwrapped by ``vision.fast_proba``); None for
    any other estimator."""
    from sklearn.ensemble import AdaBoostClassifier

    if type(ada) is not AdaBoostClassifier or len(ada.classes_) != 2:
        return None
    arrays = _stumps(ada, ada.classes_)
    if arrays is None:
        return None
    weights = np.asarray(ada.estimator_weights_[: len(ada.estimators_)], np.float64)
    return StumpEnsemble(
        *arrays, weight=weights, weight_sum=float(ada.estimator_weights_.sum()), sigmoid=sigmoid
    )
