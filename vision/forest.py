"""The deployed random forest evaluated as arrays: every tree's leaves in one compiled walk, the vote as one sum.

scikit-learn predicts a ``RandomForestClassifier`` inside ``CalibratedClassifierCV`` (see
``vision.orientation.make_classifier``) through layers of input checks, a joblib dispatch per tree and a
lock per accumulation: 8..16 ms for a feeder frame, nearly all of it overhead around the 40 tree walks,
which themselves take microseconds. :class:`ForestVote` keeps only the arithmetic. The trees' nodes are
stored one tree after another in flat arrays; ``vision._kernels.forest_leaves`` walks every row down every
tree as scikit-learn's tree does (``x <= threshold`` goes left, the float32 value compared as a double; a
NaN goes where the node's ``missing_go_to_left`` says). The leaves' class-1 fractions are gathered into one
(rows, trees) array and summed tree by tree in the forest's order (``cumsum`` along the trees is the
forest's ``out += tree_proba`` loop into zeros), divided by the number of trees, then the Platt sigmoid.
The result is the same bits as the pipeline's ``predict_proba`` (tests/test_fast_proba.py).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from vision.platt import PlattSigmoid

__all__ = ["ForestVote", "TreeProba", "forest_vote", "tree_proba"]


#: the node arrays the kernel walks (vision._kernels.forest_leaves) and the types it reads them as
_WALK_ARRAYS: dict[str, type] = {
    "feature": np.int64,
    "threshold": np.float64,
    "left": np.int64,
    "right": np.int64,
    "missing_left": np.uint8,
}


def _leaves(X: np.ndarray, walk) -> np.ndarray:
    """(rows, trees) the node index each row of float32 ``X`` reaches in each tree of ``walk`` (a
    :class:`ForestVote` or a :class:`TreeProba`)."""
    from vision.kernels import forest_leaves

    X = np.ascontiguousarray(X, np.float32)
    out = np.empty((len(X), len(walk.roots)), np.int64)
    forest_leaves(
        X, X.shape[1], walk.feature, walk.threshold, walk.left, walk.right, walk.missing_left, walk.roots, out
    )
    return out


@dataclass(frozen=True)
class ForestVote:
    """A binary forest as flat node arrays: every tree's nodes in turn, children as indices into the whole.

    ``left`` is -1 at a leaf; ``roots`` says where each tree starts; ``node_p1`` is the fraction of
    classes_[1] at each node (read at the leaves)."""

    feature: np.ndarray  # int64
    threshold: np.ndarray  # float64
    left: np.ndarray  # int64, -1: leaf
    right: np.ndarray  # int64
    missing_left: np.ndarray  # uint8: where a NaN goes (scikit-learn's missing_go_to_left)
    roots: np.ndarray  # int64, one a tree
    node_p1: np.ndarray  # float64
    sigmoid: PlattSigmoid

    #: the arrays and their types, as a model file stores them (vision.fast_proba.deployed_form)
    ARRAYS: ClassVar[dict[str, type]] = {**_WALK_ARRAYS, "roots": np.int64, "node_p1": np.float64}

    def leaves(self, X: np.ndarray) -> np.ndarray:
        """(rows, trees) the node index each row of float32 ``X`` reaches in each tree."""
        return _leaves(X, self)

    def p1_uncalibrated(self, X: np.ndarray) -> np.ndarray:
        """The forest's ``predict_proba(X)[:, 1]`` (float64, one value a row)."""
        if not len(X):
            return np.zeros(0)
        votes = self.node_p1[self.leaves(X)]
        # the forest adds the trees' probabilities into zeros one tree at a time, then divides
        return np.cumsum(votes, axis=1)[:, -1] / len(self.roots)

    def predict_proba(self, X: np.ndarray) -> np.ndarray:
        """(n, 2) probabilities of classes_[0] and classes_[1], as ``CalibratedClassifierCV`` gives them."""
        X = np.asarray(X, np.float32)  # the forest predicts from float32, as scikit-learn casts
        return self.sigmoid.proba(self.p1_uncalibrated(X))


def forest_vote(forest, classes, sigmoid: PlattSigmoid) -> ForestVote | None:
    """The arrays of a fitted binary ``RandomForestClassifier`` whose trees predict single-output classes
    ``classes``, or of one ``DecisionTreeClassifier`` (a forest of one tree: its vote divided by 1 is its own
    ``predict_proba``, bit for bit); None where the forest's own summation order is not fixed (trees run on
    several threads) or the trees are not plain classification trees."""
    from sklearn.ensemble import RandomForestClassifier
    from sklearn.tree import DecisionTreeClassifier

    if type(forest) is DecisionTreeClassifier:
        trees = [forest]
    elif type(forest) is RandomForestClassifier and forest.n_jobs in (None, 1):
        trees = forest.estimators_
    else:
        return None
    if getattr(forest, "n_outputs_", 1) != 1 or list(forest.classes_) != list(classes):
        return None
    parts: dict[str, list[np.ndarray]] = {
        k: [] for k in ("feature", "threshold", "left", "right", "miss", "p1")
    }
    roots, start = [], 0
    for est in trees:
        if type(est) is not DecisionTreeClassifier or est.n_outputs_ != 1 or est.tree_.n_classes[0] != 2:
            return None
        t = est.tree_
        leaf = t.children_left == -1
        roots.append(start)
        parts["feature"].append(np.where(leaf, 0, t.feature))
        parts["threshold"].append(t.threshold)
        parts["left"].append(np.where(leaf, -1, t.children_left + start))
        parts["right"].append(np.where(leaf, -1, t.children_right + start))
        parts["miss"].append(np.asarray(t.missing_go_to_left, bool))
        # scikit-learn >= 1.4 stores class fractions at the nodes; the tree's predict_proba returns them as is
        parts["p1"].append(t.value[:, 0, 1])
        start += t.node_count
    if not roots:
        return None
    return ForestVote(
        feature=np.concatenate(parts["feature"]).astype(np.int64),
        threshold=np.concatenate(parts["threshold"]).astype(np.float64),
        left=np.concatenate(parts["left"]).astype(np.int64),
        right=np.concatenate(parts["right"]).astype(np.int64),
        missing_left=np.concatenate(parts["miss"]).astype(np.uint8),
        roots=np.array(roots, np.int64),
        node_p1=np.ascontiguousarray(np.concatenate(parts["p1"]), np.float64),
        sigmoid=sigmoid,
    )


@dataclass(frozen=True)
class TreeProba:
    """One uncalibrated binary classification tree (``make_classifier("DecisionTreeClassifier")``): its
    ``predict_proba`` is the pair of class fractions stored at the leaf a row reaches, as scikit-learn's
    ``DecisionTreeClassifier.predict_proba`` reads them (both columns stored: 1 - p1 need not be p0's bits)."""

    feature: np.ndarray  # int64
    threshold: np.ndarray  # float64
    left: np.ndarray  # int64, -1: leaf
    right: np.ndarray  # int64
    missing_left: np.ndarray  # uint8
    node_p0: np.ndarray  # float64: the fraction of classes_[0] at each node
    node_p1: np.ndarray  # float64

    ARRAYS: ClassVar[dict[str, type]] = {**_WALK_ARRAYS, "node_p0": np.float64, "node_p1": np.float64}
    roots: ClassVar[np.ndarray] = np.zeros(1, np.int64)  # one tree, starting at node 0

    def predict_proba(self, X: np.ndarray) -> np.ndarray:
        """(n, 2) fractions of classes_[0] and classes_[1] at each row's leaf."""
        X = np.asarray(X, np.float32)
        if not len(X):
            return np.zeros((0, 2))
        leaf = _leaves(X, self)[:, 0]
        return np.stack([self.node_p0[leaf], self.node_p1[leaf]], axis=1)


def tree_proba(tree) -> TreeProba | None:
    """The arrays of a fitted binary single-output ``DecisionTreeClassifier``; None for anything else."""
    from sklearn.tree import DecisionTreeClassifier

    if type(tree) is not DecisionTreeClassifier or tree.n_outputs_ != 1 or len(tree.classes_) != 2:
        return None
    t = tree.tree_
    leaf = t.children_left == -1
    return TreeProba(
        feature=np.where(leaf, 0, t.feature).astype(np.int64),
        threshold=np.ascontiguousarray(t.threshold, np.float64),
        left=np.where(leaf, -1, t.children_left).astype(np.int64),
        right=np.where(leaf, -1, t.children_right).astype(np.int64),
        missing_left=np.ascontiguousarray(t.missing_go_to_left, np.uint8),
        node_p0=np.ascontiguousarray(t.value[:, 0, 0], np.float64),
        node_p1=np.ascontiguousarray(t.value[:, 0, 1], np.float64),
    )
