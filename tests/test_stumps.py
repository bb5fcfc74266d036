"""The deployed AdaBoost model evaluated as arrays (vision.stumps) gives the same bits as scikit-learn."""

from __future__ import annotations

import numpy as np
import pytest

from vision.fast_proba import compile_proba
from vision.orientation import make_classifier


def _data(seed: int, n: int = 160, d: int = 16):
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(n, d)).astype(np.float32)
    y = (X[:, 3] + 0.5 * X[:, 7] - 0.3 * X[:, 11] + rng.normal(scale=0.5, size=n) > 0).astype(int)
    return X, y


# a second seed in the whole suite only
@pytest.mark.parametrize("seed", [0, pytest.param(1, marks=pytest.mark.slow)])
def test_the_compiled_stumps_equal_scikit_learn_bit_for_bit(seed):
    X, y = _data(seed)
    pipe = make_classifier("AdaBoostClassifier", seed).fit(X[:110], y[:110])
    fast = compile_proba(pipe)
    assert fast is not None
    new = X[110:]
    # rows that sit exactly on a threshold go left, as in the trees
    ada = pipe.steps[-1][1].calibrated_classifiers_[0].estimator
    tree = ada.estimators_[0].tree_
    on = new[:5].copy()
    on[:, tree.feature[0]] = np.float32(tree.threshold[0])
    for rows in (new, on, new[:1]):
        assert np.array_equal(fast(rows), pipe.predict_proba(rows))
    assert fast(new[:0]).shape == (0, 2)


def test_labels_other_than_0_and_1():
    X, y = _data(3)
    labels = np.where(y == 1, 7, -2)
    pipe = make_classifier("AdaBoostClassifier", 0).fit(X, labels)
    fast = compile_proba(pipe)
    assert np.array_equal(fast(X[:50]), pipe.predict_proba(X[:50]))


@pytest.mark.parametrize("name", ["SVC", "KNeighborsClassifier", "GaussianNB"])
def test_other_models_keep_scikit_learns_path(name):
    X, y = _data(4, n=60)
    assert compile_proba(make_classifier(name, 0).fit(X, y)) is None


def test_three_classes_keep_scikit_learns_path():
    X, y = _data(5, n=60)
    y3 = y + (X[:, 0] > 1).astype(int)
    assert compile_proba(make_classifier("AdaBoostClassifier", 0).fit(X, y3)) is None


def test_a_stump_without_a_split_votes_its_one_leaf():
    from vision.platt import PlattSigmoid
    from vision.stumps import StumpEnsemble

    m = StumpEnsemble(
        feature=np.array([-1, 0]),
        threshold=np.array([0.0, 0.5]),
        left_is_1=np.array([True, False]),
        right_is_1=np.array([True, True]),
        weight=np.array([1.0, 3.0]),
        weight_sum=4.0,
        sigmoid=PlattSigmoid(a=-2.0, b=0.0),
    )
    X = np.array([[0.0], [1.0]], np.float32)
    # row 0: +1 (pure stump) - 3 (goes left, class 0) -> 2 * (1 - 3) / 4 = -1; row 1: 2 * (1 + 3) / 4 = 2
    assert np.allclose(m.decision(X), [-1.0, 2.0])
    assert np.allclose(m.predict_proba(X)[:, 1], 1 / (1 + np.exp([2.0, -4.0])))
