"""The deployed random forest evaluated as arrays (vision.forest, via vision.fast_proba) gives the same bits as
scikit-learn's ``predict_proba`` of the calibrated pipeline: on random features, on rows that sit exactly on
a split, on the features of rendered feeder scenes and of the real feeder images; other models keep
scikit-learn's path."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from real_data import REAL

from sim_adapters.render import random_feeder_scene
from sim_adapters.washer_model import WasherGeometry
from vision.fast_proba import compile_proba, fast_path_name
from vision.features import FeatureParams, feature_radii, polar_features
from vision.identify import IdentifyParams, identify
from vision.imageio import read_gray
from vision.orientation import OrientationModel, build_training_set, make_classifier

#: The real feeder images and the size window of their washers (PROVENANCE.md: 43-45 px and 60 px boxes).
REAL_FEEDER = {"pyadept_test.png": (35, 55), "VisionDemo_sw_on_feeder.png": (50, 70)}


def _data(seed: int, n: int = 200, d: int = 24):
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(n, d)).astype(np.float32)
    y = (X[:, 3] + 0.5 * X[:, 7] - 0.3 * X[:, 11] + rng.normal(scale=0.7, size=n) > 0).astype(int)
    return X, y


def _forest(X, y, seed: int = 0):
    return make_classifier("RandomForestClassifier", seed).fit(X, y)


@pytest.mark.parametrize("seed", [0, 1])
def test_the_forest_as_arrays_equals_scikit_learn_bit_for_bit(seed):
    X, y = _data(seed)
    pipe = _forest(X[:140], y[:140], seed)
    fast = compile_proba(pipe)
    assert fast is not None and fast_path_name(pipe) == "forest as arrays"
    new = X[140:]
    # rows exactly on a split go left, as in the trees; a float64 frame is cast to float32 as scikit-learn does
    tree = pipe.steps[-1][1].calibrated_classifiers_[0].estimator.estimators_[0].tree_
    on = new[:6].copy()
    on[:, tree.feature[0]] = np.float32(tree.threshold[0])
    wide = np.random.default_rng(seed).normal(scale=3.0, size=(120, X.shape[1]))
    for rows in (new, on, new[:1], X[:140], wide):
        got, want = fast(rows), pipe.predict_proba(rows)
        assert got.dtype == want.dtype and np.array_equal(got, want)
    assert len(np.unique(fast(wide)[:, 1])) > 10  # the frames exercise many leaves, not one
    assert fast(new[:0]).shape == (0, 2)


@pytest.mark.parametrize("seed", [0, 1])
def test_the_one_tree_as_arrays_equals_scikit_learn_bit_for_bit(seed):
    X, y = _data(seed)
    pipe = make_classifier("DecisionTreeClassifier", seed).fit(X[:140], y[:140])
    fast = compile_proba(pipe)
    assert fast is not None and fast_path_name(pipe) == "tree as arrays"
    tree = pipe.steps[-1][1].tree_
    on = X[140:146].copy()
    on[:, tree.feature[0]] = np.float32(tree.threshold[0])  # exactly on the root's split: left, as the tree
    wide = np.random.default_rng(seed).normal(scale=3.0, size=(120, X.shape[1]))
    for rows in (X[140:], on, X[140:141], X[:140], wide, wide[:, ::1].T.copy().T):
        assert np.array_equal(fast(rows), pipe.predict_proba(rows))
    assert fast(X[:0]).shape == (0, 2)


@pytest.mark.slow  # two forests trained, one saved and loaded: about 4 s
def test_labels_other_than_0_and_1_and_a_model_saved_and_loaded(tmp_path):
    X, y = _data(3)
    pipe = _forest(X, np.where(y == 1, 1, 0))
    model = OrientationModel(pipe, "RandomForestClassifier", FeatureParams())
    path = model.save(tmp_path / "rf.model")
    loaded = OrientationModel.load(path)
    assert loaded._proba is not loaded.pipeline.predict_proba  # the deployed model takes the fast path
    assert np.array_equal(loaded._proba(X[:120]), pipe.predict_proba(X[:120]))
    labels = np.where(y == 1, 7, -2)
    other = _forest(X, labels)
    assert np.array_equal(compile_proba(other)(X[:50]), other.predict_proba(X[:50]))


def test_forests_whose_order_or_shape_differs_keep_scikit_learns_path():
    from sklearn.calibration import CalibratedClassifierCV
    from sklearn.ensemble import RandomForestClassifier
    from sklearn.pipeline import make_pipeline

    X, y = _data(4, n=90)
    threaded = make_pipeline(
        CalibratedClassifierCV(RandomForestClassifier(8, n_jobs=2, random_state=0), cv=3, ensemble=False)
    ).fit(X, y)
    assert compile_proba(threaded) is None and fast_path_name(threaded) == "scikit-learn"
    three = y + (X[:, 0] > 1).astype(int)
    assert compile_proba(_forest(X, three)) is None
    ensembled = make_pipeline(CalibratedClassifierCV(RandomForestClassifier(8, random_state=0), cv=3)).fit(
        X, y
    )
    assert compile_proba(ensembled) is None  # three calibrated forests, averaged: scikit-learn's path


def _scene_features(seed: int, n_images: int = 3, fp: FeatureParams | None = None):
    geometry = WasherGeometry.kartridge(16.4)
    ip = IdentifyParams.from_mm(geometry.od_mm, 2.9, 0.2)
    scenes = [random_feeder_scene(seed + k, 50, geometry, px_per_mm=2.9) for k in range(n_images)]
    fp = fp or FeatureParams.for_camera(((1024 - 1) / 2, (768 - 1) / 2))
    return build_training_set([im for im, _ in scenes], [t for _, t in scenes], ip, fp)


@pytest.fixture(scope="module")
def scene_forest():
    data = _scene_features(40)
    return data, _forest(data.X, data.y)


def test_equal_on_the_features_of_rendered_scenes_never_trained_on(scene_forest):
    data, pipe = scene_forest
    unseen = _scene_features(90, n_images=2, fp=data.feature_params)  # with the learned tip/hole ratio
    assert unseen.feature_params == data.feature_params and len(unseen.y) > 50
    assert np.array_equal(compile_proba(pipe)(unseen.X), pipe.predict_proba(unseen.X))


@pytest.mark.real_data
@pytest.mark.parametrize("name", sorted(REAL_FEEDER))
def test_equal_on_the_features_of_the_real_feeder_images(scene_forest, name):
    path = REAL / "feeder" / name
    if not path.exists():
        pytest.skip(f"real data not available at {path}")
    data, pipe = scene_forest
    image = read_gray(path)
    ws = identify(image, IdentifyParams(size_px=REAL_FEEDER[name])).washers
    assert ws, f"no washer found in {name}"
    radii, _ = feature_radii(
        np.array([w.radius_px for w in ws]), np.array([w.hole_radius_px for w in ws]), data.feature_params
    )
    X, valid = polar_features(image, np.array([(w.x_px, w.y_px) for w in ws]), radii, data.feature_params)
    X = X[valid]
    assert len(X) >= 3
    assert np.array_equal(compile_proba(pipe)(X), pipe.predict_proba(X))


def test_a_missing_value_goes_where_the_tree_sends_it():
    # the cell predicts only finite rows; the walk still routes a NaN as scikit-learn's trees do
    X, y = _data(6)
    pipe = _forest(X, y)
    rows = X[:40].copy()
    rows[::3, 3] = np.nan
    rows[1::3, :] = np.nan
    assert np.array_equal(compile_proba(pipe)(rows), pipe.predict_proba(rows))


def test_the_walk_refuses_arrays_that_do_not_describe_a_forest():
    from vision.kernels import forest_leaves

    X = np.zeros((2, 3), np.float32)
    feature, threshold = np.array([0, 0, 0], np.int64), np.zeros(3)
    left, right = np.array([1, -1, -1], np.int64), np.array([2, -1, -1], np.int64)
    miss, roots, out = np.zeros(3, np.uint8), np.array([0], np.int64), np.empty((2, 1), np.int64)
    forest_leaves(X, 3, feature, threshold, left, right, miss, roots, out)
    assert out.tolist() == [[1], [1]]  # 0 <= 0 goes left
    with pytest.raises(ValueError, match="do not match"):
        forest_leaves(X, 3, feature, threshold, left, right, miss, roots, np.empty((3, 1), np.int64))
    with pytest.raises(ValueError, match="node 0 has children"):  # a child before its parent: a loop
        forest_leaves(X, 3, feature, threshold, np.array([0, -1, -1], np.int64), right, miss, roots, out)
    with pytest.raises(ValueError, match="feature 7"):
        forest_leaves(X, 3, np.array([7, 0, 0], np.int64), threshold, left, right, miss, roots, out)
    with pytest.raises(ValueError, match="root 0 is node 5"):
        forest_leaves(X, 3, feature, threshold, left, right, miss, np.array([5], np.int64), out)


def test_the_walk_takes_every_node_index_and_feature_up_to_its_bound_and_refuses_one_beyond():
    """Each bound of the forest check at its edge: children after their parent and inside the forest, features
    and roots inside their ranges, every buffer's byte count (raw bytes give the counts numpy never makes)."""
    from vision.kernels import forest_leaves

    def walk(n_features=3, feature=(0, 2, 0, 0, 0), left=(1, 3, -1, -1, -1), right=(2, 4, -1, -1, -1),
             roots=(0,), X=None, out=None, threshold=None, miss=None):  # fmt: skip
        X = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, -1.0]], np.float32) if X is None else X
        nodes = len(feature)
        threshold = np.zeros(nodes) if threshold is None else threshold
        miss = np.zeros(nodes, np.uint8) if miss is None else miss
        out = np.empty((len(X), len(roots)), np.int64) if out is None else out
        args = [np.array(a, np.int64) for a in (feature, left, right, roots)]
        forest_leaves(X, n_features, args[0], threshold, args[1], args[2], miss, args[3], out)
        return out.tolist()

    # row 0: x0 = 0 <= 0 left to node 1, x2 = 1 > 0 right to leaf 4; row 1: x0 = 1 > 0, right to leaf 2
    assert walk() == [[4], [2]]
    assert walk(roots=(0, 4, 2)) == [[4, 4, 2], [2, 4, 2]]  # the last node is a root (a one-leaf tree)
    assert walk(roots=()) == [[], []]  # no trees
    assert walk(X=np.empty((0, 3), np.float32)) == []  # no rows
    nine = np.tile(np.array([[0.0, 0.0, 1.0], [1.0, 0.0, -1.0]], np.float32), (9, 1))  # over a lane group
    assert walk(X=nine) == [[4], [2]] * 9
    one = np.array([[0.0], [1.0]], np.float32)  # one feature: node 1 splits on it too
    assert walk(n_features=1, feature=(0, 0, 0, 0, 0), X=one) == [[3], [2]]
    for bad, match in (
        (dict(left=(1, 1, -1, -1, -1)), "node 1 has children 1, 4"),  # a child that is its parent
        (dict(left=(1, 5, -1, -1, -1)), "node 1 has children 5, 4"),  # beyond the last node
        (dict(right=(2, 1, -1, -1, -1)), "node 1 has children 3, 1"),
        (dict(right=(2, 5, -1, -1, -1)), "node 1 has children 3, 5"),
        (dict(feature=(0, -1, 0, 0, 0)), "feature -1"),
        (dict(feature=(0, 3, 0, 0, 0)), "feature 3"),
        (dict(roots=(-1,)), "root 0 is node -1 of 5"),
        (dict(roots=(0, 5)), "root 1 is node 5 of 5"),
        (dict(n_features=0), "0 features"),
        (dict(n_features=0, X=np.empty((0, 3), np.float32)), "0 features"),  # no rows either
        (dict(n_features=-3), "-3 features"),
        (dict(n_features=4), "4 features"),  # X's 24 bytes are not rows of 4 floats
        (dict(n_features=2), "2 features"),  # 24 bytes are 3 rows of 2: out holds 2
        (dict(threshold=np.zeros(4)), "threshold 32"),
        (dict(threshold=b"\0" * 41), "threshold 41"),
        (dict(miss=np.zeros(4, np.uint8)), "missing_left 4"),
        (dict(out=np.empty((2, 2), np.int64)), "out 32 bytes"),
        (dict(out=np.empty((3, 1), np.int64)), "out 24 bytes"),
        (dict(out=np.empty(17, np.uint8)), "out 17 bytes"),
        (dict(X=np.zeros(5, np.float32)), "X 20"),
    ):
        with pytest.raises(ValueError, match=match):
            walk(**bad)
    feature = np.zeros(5, np.int64)
    for name, value in (
        ("feature", b"\0" * 41),
        ("left", b"\0" * 41),
        ("right", b"\0" * 41),
        ("roots", b"\0" * 9),
    ):
        arrays = dict(feature=feature, left=np.array([1, 3, -1, -1, -1], np.int64),
                      right=np.array([2, 4, -1, -1, -1], np.int64), roots=np.array([0], np.int64))  # fmt: skip
        arrays[name] = value
        X = np.zeros((2, 3), np.float32)
        with pytest.raises(ValueError, match="do not match"):
            forest_leaves(X, 3, arrays["feature"], np.zeros(5), arrays["left"], arrays["right"],
                          np.zeros(5, np.uint8), arrays["roots"], np.empty((2, 1), np.int64))  # fmt: skip


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 2**31 - 1),
    rows=arrays(
        np.float32,
        st.tuples(st.integers(1, 40), st.just(5)),
        elements=st.one_of(st.floats(-4, 4, width=32), st.sampled_from([0.0, -0.0, 0.5, float("nan")])),
    ),
)
def test_the_walk_equals_the_trees_on_arbitrary_rows(seed, rows):
    """Any float32 rows (values on the splits' grid, signed zeros, NaN) reach the leaves scikit-learn's trees
    reach, and the uncalibrated vote is the forest's bits."""
    from sklearn.ensemble import RandomForestClassifier

    from vision.forest import forest_vote
    from vision.platt import PlattSigmoid

    rng = np.random.default_rng(seed)
    X = np.round(rng.normal(size=(60, 5)), 1).astype(np.float32)  # coarse: rows often sit on a threshold
    y = (X[:, 0] + X[:, 2] > 0).astype(int)
    if len(np.unique(y)) < 2:
        y[0] = 1 - y[0]
    forest = RandomForestClassifier(6, max_depth=6, random_state=seed % 1000, n_jobs=1).fit(X, y)
    vote = forest_vote(forest, forest.classes_, PlattSigmoid(1.0, 0.0))
    want_leaves = np.column_stack([e.tree_.apply(rows) for e in forest.estimators_])
    offsets = vote.roots
    assert np.array_equal(vote.leaves(rows) - offsets, want_leaves)
    assert np.array_equal(vote.p1_uncalibrated(rows), forest.predict_proba(rows)[:, 1])


def test_the_results_of_a_frame_are_what_the_constructor_makes():
    from vision.orientation import OrientationResult

    X, y = _data(7)
    model = OrientationModel(_forest(X, y), "RandomForestClassifier", FeatureParams(), min_confidence=0.7)
    rows = X[:30].copy()
    rows[4, 2] = np.nan  # not measured: unknown, score 0
    got = model.predict_features(rows, scaled_by=["hole"] * 30)
    p1 = model.pipeline.predict_proba(np.delete(rows, 4, axis=0))[:, 1]
    want = [
        OrientationResult(
            ("correct" if p >= 0.5 else "incorrect") if max(p, 1 - p) >= 0.7 else "unknown",
            max(p, 1 - p),
            "hole",
        )
        for p in p1.tolist()
    ]
    want.insert(4, OrientationResult("unknown", 0.0))
    assert got == tuple(want) and [repr(r) for r in got] == [repr(r) for r in want]
    assert {r.label for r in got} >= {"correct", "incorrect"}
    with pytest.raises(AttributeError):  # still frozen
        got[0].label = "x"


@pytest.mark.slow  # three models trained and saved, then loaded in a fresh interpreter: about 4 s
def test_a_saved_model_runs_from_its_deployed_arrays_without_scikit_learn(tmp_path):
    """What a cell loads: the model file carries the compiled model as arrays; loaded in a fresh process it
    predicts the pipeline's bits without importing scikit-learn or skops (their import is most of a cell's
    start-up), and has not read the pipeline (that waits until something asks for it)."""
    import json
    import subprocess
    import sys

    X, y = _data(5)
    rows = tmp_path / "rows.npy"
    np.save(rows, X[150:])
    kinds = {
        "RandomForestClassifier": "forest",
        "AdaBoostClassifier": "stumps",
        "DecisionTreeClassifier": "tree",
    }
    pipes, paths = {}, {}
    for name, kind in kinds.items():
        pipes[name] = make_classifier(name, 0).fit(X[:150], y[:150])
        assert fast_path_name(pipes[name]) == f"{kind} as arrays"
        paths[name] = str(
            OrientationModel(pipes[name], name, FeatureParams()).save(tmp_path / f"{kind}.model")
        )
    script = (
        "import json, sys, numpy as np\n"
        "from vision.orientation import OrientationModel\n"
        f"rows = np.load({str(rows)!r})\n"
        "out = {}\n"
        f"for name, path in {paths!r}.items():\n"
        "    m = OrientationModel.load(path)\n"
        "    out[name] = {'p': m._proba(rows).tolist(), 'lazy': m.fitted is None, 'classes': list(m.classes)}\n"
        "out['modules'] = {k: k in sys.modules for k in ('sklearn', 'skops')}\n"
        "print(json.dumps(out))\n"
    )
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=True)
    got = json.loads(done.stdout)
    assert got.pop("modules") == {"sklearn": False, "skops": False}
    for name, pipe in pipes.items():
        assert got[name]["lazy"] and got[name]["classes"] == [0, 1]
        assert np.array_equal(np.asarray(got[name]["p"]), pipe.predict_proba(X[150:])), name


def test_deployed_arrays_that_do_not_match_their_metadata_are_refused(tmp_path):
    import io
    import zipfile

    from vision.orientation import ModelMismatchError

    X, y = _data(6, n=80)
    path = OrientationModel(_forest(X, y), "RandomForestClassifier", FeatureParams()).save(
        tmp_path / "m.model"
    )

    def rewritten(change) -> Path:
        with zipfile.ZipFile(path) as zf:
            members = {n: zf.read(n) for n in zf.namelist()}
        change(members)
        out = tmp_path / f"bad{len(list(tmp_path.iterdir()))}.model"
        buf = io.BytesIO()
        with zipfile.ZipFile(buf, "w") as zf:
            for n, data in members.items():
                zf.writestr(n, data)
        out.write_bytes(buf.getvalue())
        return out

    def flip_a_threshold(m):
        a = np.lib.format.read_array(io.BytesIO(m["deployed/threshold.npy"]))
        a[0] += 1.0
        b = io.BytesIO()
        np.lib.format.write_array(b, a)
        m["deployed/threshold.npy"] = b.getvalue()

    def extra_member(m):
        m["deployed/evil.npy"] = m["deployed/threshold.npy"]

    for change, words in (
        (flip_a_threshold, "deployed arrays do not match their metadata"),
        (extra_member, "deployed arrays do not match their metadata"),
    ):
        with pytest.raises(ModelMismatchError, match=words):
            OrientationModel.load(rewritten(change))
    assert OrientationModel.load(path).classes == (0, 1)  # the file as written loads
