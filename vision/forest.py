"""The deployed random forest evaluated as arrays: each tree's leaves in one compiled call, the vote as one sum.

scikit-learn predicts a ``RandomForestClassifier`` inside ``CalibratedClassifierCV`` (see
``vision.orientation.make_classifier``) through layers of input checks, a joblib dispatch per tree and a
lock per accumulation: about 16 ms for a feeder frame, nearly all of it overhead around the 40 tree walks,
which themselves take microseconds. :class:`ForestVote` keeps only the arithmetic: per tree the leaf of each
row (the tree's own compiled ``apply``, so the walk is the one scikit-learn makes, ``x <= threshold`` goes
left, float32 rows against float64 thresholds), the leaves' class-1 fractions gathered into one
(rows, trees) array and summed tree by tree in the forest's order (``cumsum`` along the trees is the
forest's ``out += tree_proba`` loop), divided by the number of trees, then the Platt sigmoid. The result is
the same bits as the pipeline's ``predict_proba`` (tests/test_fast_proba.py).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vision.platt import PlattSigmoid

__all__ = ["ForestVote", "forest_vote"]


@dataclass(frozen=True)
class ForestVote:
    """A binary forest's trees (their compiled structures) and the class-1 fractions of all their nodes."""

    trees: tuple  # sklearn.tree._tree.Tree, one a tree, in the forest's order
    node_p1: np.ndarray  # float64: every tree's nodes in turn, the fraction of classes_[1] (read at leaves)
    offsets: np.ndarray  # intp, one a tree: where its nodes start in node_p1
    sigmoid: PlattSigmoid

    def p1_uncalibrated(self, X: np.ndarray) -> np.ndarray:
        """The forest's ``predict_proba(X)[:, 1]`` (float64, one value a row); ``X`` float32."""
        if not len(X):
            return np.zeros(0)
        leaves = np.empty((len(X), len(self.trees)), np.intp)
        for k, tree in enumerate(self.trees):
            leaves[:, k] = tree.apply(X)
        votes = self.node_p1[leaves + self.offsets]
        # the forest adds the trees' probabilities into zeros one tree at a time, then divides
        return np.cumsum(votes, axis=1)[:, -1] / len(self.trees)

    def predict_proba(self, X: np.ndarray) -> np.ndarray:
        """(n, 2) probabilities of classes_[0] and classes_[1], as ``CalibratedClassifierCV`` gives them."""
        X = np.asarray(X, np.float32)  # the forest predicts from float32, as scikit-learn casts
        return self.sigmoid.proba(self.p1_uncalibrated(X))


def forest_vote(forest, classes, sigmoid: PlattSigmoid) -> ForestVote | None:
    """The arrays of a fitted binary ``RandomForestClassifier`` whose trees predict single-output classes
    ``classes``; None where the forest's own summation order is not fixed (trees run on several threads)
    or the trees are not plain classification trees."""
    from sklearn.ensemble import RandomForestClassifier
    from sklearn.tree import DecisionTreeClassifier

    if type(forest) is not RandomForestClassifier or forest.n_jobs not in (None, 1):
        return None
    if getattr(forest, "n_outputs_", 1) != 1 or list(forest.classes_) != list(classes):
        return None
    trees, node_p1 = [], []
    for est in forest.estimators_:
        if type(est) is not DecisionTreeClassifier or est.n_outputs_ != 1 or est.tree_.n_classes[0] != 2:
            return None
        trees.append(est.tree_)
        # scikit-learn >= 1.4 stores class fractions at the nodes; the tree's predict_proba returns them as is
        node_p1.append(np.asarray(est.tree_.value[:, 0, 1], np.float64))
    if not trees:
        return None
    offsets = np.cumsum([0] + [len(v) for v in node_p1[:-1]]).astype(np.intp)
    return ForestVote(tuple(trees), np.concatenate(node_p1), offsets, sigmoid)
