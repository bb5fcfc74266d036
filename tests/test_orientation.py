"""Orientation features and classifiers: quality on rendered scenes never seen in training, the classifier
comparison, persistence with metadata checks, and the "unknown" answer."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import warnings

import numpy as np
import pytest

from cell.training import synthetic_scenes
from sim_adapters import render
from sim_adapters.washer_model import WasherGeometry
from vision.errors import ModelMismatchError, VisionInputError
from vision.features import FeatureParams, polar_features
from vision.identify import IdentifyParams, identify, match_points
from vision.orientation import (
    CLASSIFIERS,
    PAPER_CLASSIFIERS,
    ComparisonRow,
    OrientationModel,
    build_training_set,
    choose,
    compare_classifiers,
    file_sha256,
    read_labels_csv,
    read_metadata,
)

IP = IdentifyParams.from_mm(16.4, 2.9, 0.2)
#: The project renderer's camera: principal point at the image centre (its phase cues need it).
FP_RENDER = FeatureParams.for_camera(((1024 - 1) / 2, (768 - 1) / 2))


#: What the comparison of the seven chooses on these scenes (checked by the slow comparison test).
CHOSEN = "SVC"


def _train(names) -> OrientationModel:
    images, truths, _ = synthetic_scenes(24, seed=1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return OrientationModel.train(
            images,
            truths,
            identify_params=IP,
            feature_params=FP_RENDER,
            min_confidence=0.8,
            seed=0,
            names=names,
        )


@pytest.fixture(scope="module")
def trained() -> OrientationModel:
    """The model the comparison deploys, trained alone: the same data, seed and refit, in a sixth of the time."""
    return _train((CHOSEN,))


@pytest.fixture(scope="module")
def compared() -> OrientationModel:
    """All seven compared (AdaBoost's and the forest's nested folds: most of 15 s)."""
    return _train(CLASSIFIERS)


def _picked_counts(model, images, truths, ip):
    """Counts on the washers the cell would pick: pickable in truth and vision, label "correct" = picked."""
    tp = fp = fn = tn = unknown = 0
    for img, truth in zip(images, truths, strict=True):
        ident = identify(img, ip)
        res = model.predict(img, ident)
        tc = np.array([(w.pose.x_px, w.pose.y_px) for w in truth.washers])
        di, ti = match_points(ident.centers_xy(), tc, 5.0)
        for d, t in zip(di, ti, strict=True):
            if not (ident.washers[d].pickable and truth.washers[t].pickable):
                continue
            picked = res[d].label == "correct"
            unknown += res[d].label == "unknown"
            correct = truth.washers[t].pose.correct
            tp += picked and correct
            fp += picked and not correct
            fn += (not picked) and correct
            tn += (not picked) and not correct
    prec = tp / max(1, tp + fp)
    rec = tp / max(1, tp + fn)
    return {
        "tp": tp,
        "fp": fp,
        "fn": fn,
        "tn": tn,
        "unknown": unknown,
        "f": 2 * prec * rec / max(1e-9, prec + rec),
    }


@pytest.mark.slow  # seven classifiers over four folds, two of them nested: about 15 s
def test_comparison_table_has_the_seven_classifiers(compared, trained):
    table = compared.comparison
    assert [r.name for r in table.rows] == list(CLASSIFIERS)
    assert (
        list(CLASSIFIERS[: len(PAPER_CLASSIFIERS)]) == list(PAPER_CLASSIFIERS) and len(PAPER_CLASSIFIERS) == 7
    )
    text = table.format_table()
    for name in CLASSIFIERS:
        assert name in text
    assert "Table I" in text and "not trained on its image" in text and "worst fold" in text
    chosen = table.row(table.chosen)
    assert chosen.worst_fp_picked == min(r.worst_fp_picked for r in table.rows)
    assert chosen.gate_failures() == [], text
    assert compared.feature_params.tip_hole_ratio == pytest.approx(1.4, abs=0.2)
    assert chosen.min_confidence == pytest.approx(0.8)
    print(text)
    assert compared.classifier == table.chosen == CHOSEN
    # the quick tests' model (CHOSEN trained alone) is the one this comparison deploys
    images, _truths, _ = synthetic_scenes(2, seed=5)
    for image in images:
        ident = identify(image, IP)
        assert compared.predict(image, ident) == trained.predict(image, ident)
    # Every washer is scored once, by a fold that did not train on its image; unknowns are counted.
    assert table.test_images == table.train_images == 24 and table.cv_folds == 4
    for r in table.rows:
        assert r.tp + r.tn + r.fp + r.fn == table.n_test
        assert 0 <= r.n_unknown <= table.n_test


def test_unseen_seeds_same_lighting_mix(trained):
    images, truths, _ = synthetic_scenes(4, seed=77)
    c = _picked_counts(trained, images, truths, IP)
    assert c["fp"] == 0, c
    assert c["f"] >= 0.99, c


@pytest.mark.parametrize(("od_mm", "n_washers"), [(15.0, 60), (20.0, 60), (24.0, 40)])
def test_unseen_washer_size(trained, od_mm, n_washers):
    g = WasherGeometry.kartridge(od_mm)
    images, truths, _ = synthetic_scenes(3, seed=78 + int(od_mm), geometry=g, n_washers=n_washers)
    c = _picked_counts(trained, images, truths, IdentifyParams.from_mm(od_mm, 2.9, 0.2))
    assert c["fp"] == 0, c
    # 0.97, not 0.99: the worst-fold choice deploys the SVC (the forest had a false pick on one fold),
    # which leaves 2..3 washers of an unseen size unknown, and unknowns count as misses.
    assert c["f"] >= 0.97, c


@pytest.mark.parametrize("preset", ["backlit", "frontlit_grey"])
def test_unseen_lamp_position(trained, preset):
    g = WasherGeometry.kartridge(16.4)
    light = dataclasses.replace(getattr(render.Lighting, preset)(), lamp_xyz_mm=(0.0, 400.0, 300.0))
    scenes = [render.random_feeder_scene(950 + s, 60, g, lighting=light) for s in range(3)]
    c = _picked_counts(trained, [s[0] for s in scenes], [s[1] for s in scenes], IP)
    assert c["fp"] == 0, c
    assert c["f"] >= 0.99, c


def _row(name, worst_fp, worst_f, ms, unk=0.0, f=None):
    f = worst_f if f is None else f
    return ComparisonRow(
        name, 100, 100, 0, 0, 1.0, 1.0, f, f, 0.0, 0.1, ms, 0.8, worst_fp, f, 0, worst_fp, worst_f, unk, 4
    )


def test_choice_rule_worst_fold_false_picks_then_f_then_unknowns():
    # A false pick on any fold loses against any F; then the worst fold's F decides, then its unknowns;
    # a fold's scikit-learn time (predict_ms) never decides (the frame time does: test_classifier_choice).
    assert choose([_row("fast", 1, 1.0, 0.1), _row("slow", 0, 0.9, 9.0)]) == "slow"
    assert choose([_row("fast", 0, 0.95, 0.1), _row("slow", 0, 0.99, 9.0)]) == "slow"
    assert choose([_row("a", 0, 0.99, 0.1, unk=0.05), _row("b", 0, 0.99, 9.0, unk=0.01)]) == "b"
    # A full tie of untimed rows is broken by the order of the rows.
    assert choose([_row("slow", 0, 1.0, 9.0), _row("fast", 0, 1.0, 0.1)]) == "slow"


def test_gate_names_each_failed_criterion():
    assert _row("ok", 0, 0.96, 1.0, unk=0.1).gate_failures() == []
    reasons = " ".join(_row("bad", 2, 0.5, 1.0, unk=0.3).gate_failures())
    assert "2 false picks" in reasons and "F 0.500 < 0.95" in reasons and "30.0 % unknown" in reasons


def test_extra_linear_classifier_can_be_compared():
    images, truths, _ = synthetic_scenes(10, seed=5)
    train = build_training_set(images, truths, IP, FP_RENDER)
    table = compare_classifiers(
        train, names=("LogisticRegression", "GaussianNB"), cv_folds=2, min_confidence=0.8
    )
    lr, nb = table.row("LogisticRegression"), table.row("GaussianNB")
    assert lr.n_folds == 2 and lr.tp + lr.tn + lr.fp + lr.fn == table.n_test
    # The linear model beats naive Bayes on false picks and F; which one is chosen follows from that.
    assert lr.worst_fp_picked < nb.worst_fp_picked and lr.worst_f_picked > nb.worst_f_picked, (
        table.format_table()
    )
    assert table.chosen == "LogisticRegression"
    with pytest.raises(VisionInputError, match="LogisticRegression"):
        compare_classifiers(train, names=("Perceptron",))


def test_lamp_invariant_features_follow_the_washer_not_the_image():
    """Rotating a washer image by 90 deg about the washer centre leaves the lamp-invariant features
    unchanged (exactly: the rays map onto rays) while the fixed-frame harmonic 1 turns."""
    yy, xx = np.mgrid[0:201, 0:201]
    r = np.hypot(xx - 100, yy - 100)
    ang = np.arctan2(yy - 100, xx - 100)
    img = np.full((201, 201), 200.0)
    ring = (r > 14) & (r < 22)
    img[ring] = 60 + 40 * np.cos(ang[ring] - 0.7) + 15 * np.cos(2 * ang[ring] + 0.3)
    img[(r >= 22) & (r < 24)] = 200 - 50 * (np.cos(ang[(r >= 22) & (r < 24)] + 2.0) > 0.5)  # a shadow
    img = img.astype(np.uint8)
    fp = FeatureParams(align="none", n_harmonics=2, n_invariant_harmonics=2)
    c, rad = np.array([[100.0, 100.0]]), np.array([22.0])
    f0, _ = polar_features(img, c, rad, fp)
    f1, _ = polar_features(np.ascontiguousarray(np.rot90(img)), c, rad, fp)
    n, h, m = fp.n_pixels, fp.n_harmonics, fp.n_invariant_harmonics
    inv = slice(n * (2 + 2 * h), n * (2 + 2 * h + 2 * m))
    np.testing.assert_allclose(f0[0, inv], f1[0, inv], atol=2e-3)
    np.testing.assert_allclose(f0[0, : 2 * n], f1[0, : 2 * n], atol=2e-3)  # ring means and stds
    fixed = slice(2 * n, 2 * n + 2 * h * n)  # harmonics 1..h in the image frame (real, imaginary)
    assert np.abs(f0[0, fixed] - f1[0, fixed]).max() > 0.2


def test_models_saved_without_invariant_features_keep_their_layout():
    d = FP_RENDER.to_dict()
    assert d["n_invariant_harmonics"] == 2
    del d["n_invariant_harmonics"]
    old = FeatureParams.from_dict(d)
    assert old.n_invariant_harmonics == 0
    assert old.n_features == old.n_pixels * (2 + 2 * old.n_harmonics + 1)


def test_aligned_harmonics_beat_the_raw_polar_image():
    """The paper's raw flattened polar image versus the aligned, normalised harmonics (same data)."""
    images, truths, _ = synthetic_scenes(6, seed=5)
    test_images, test_truths, _ = synthetic_scenes(3, seed=6)
    scores = {}
    for fp in (FeatureParams(kind="raw", align="none", n_angles=50, n_pixels=25, scale_by="tip"), FP_RENDER):
        train = build_training_set(images, truths, IP, fp)
        test = build_training_set(test_images, test_truths, IP, train.feature_params)
        table = compare_classifiers(train, test, names=("SVC",), cv_folds=1)
        scores[fp.kind] = table.rows[0].f
    assert scores["harmonics"] > scores["raw"] + 0.1, scores
    assert scores["harmonics"] >= 0.95, scores


def test_alignment_rotates_with_the_reference_direction():
    """A washer image rotated about its centre by the angle the reference direction turned by gives the
    same aligned features (checked on the phase features, exactly up to sampling)."""
    img = np.full((200, 200), 200, np.uint8)
    yy, xx = np.mgrid[0:200, 0:200]
    r = np.hypot(xx - 100, yy - 100)
    ang = np.arctan2(yy - 100, xx - 100)
    ring = (r > 14) & (r < 22)
    img[ring] = (60 + 40 * np.cos(ang[ring])).astype(np.uint8)  # bright towards +x
    fp_lamp_right = FeatureParams(
        align="lamp", lamp_xy_px=(300.0, 100.0), n_harmonics=2
    )  # lamp -> washer points to -x
    fp_lamp_left = FeatureParams(
        align="lamp", lamp_xy_px=(-100.0, 100.0), n_harmonics=2
    )  # lamp -> washer points to +x
    f1, v1 = polar_features(img, np.array([[100.0, 100.0]]), np.array([22.0]), fp_lamp_right)
    f2, v2 = polar_features(img, np.array([[100.0, 100.0]]), np.array([22.0]), fp_lamp_left)
    assert v1.all() and v2.all()
    n = fp_lamp_left.n_pixels
    k = fp_lamp_left.n_harmonics
    re1 = f1[0, 2 * n : 2 * n + n].reshape(-1)  # real part of harmonic 1 over the radii
    re2 = f2[0, 2 * n : 2 * n + n].reshape(-1)
    # Harmonic 1 flips sign when the reference direction turns by 180 deg.
    ring_cols = np.abs(re2) > 0.05
    assert ring_cols.any()
    np.testing.assert_allclose(re1[ring_cols], -re2[ring_cols], rtol=1e-3, atol=1e-4)
    assert f1.shape == (1, fp_lamp_left.n_features) and k == 2


def test_border_washer_features_are_invalid():
    img = np.full((100, 100), 200, np.uint8)
    f, valid = polar_features(
        img, np.array([[5.0, 50.0], [50.0, 50.0]]), np.array([20.0, 20.0]), FeatureParams()
    )
    assert valid.tolist() == [False, True]
    assert np.isnan(f[0]).all() and np.isfinite(f[1]).all()


# ---------------------------------------------------------------------------------------- unknown


def test_unknown_below_min_confidence(trained):
    images, truths, _ = synthetic_scenes(1, seed=90)
    ident = identify(images[0], IP)
    loose = trained.predict(images[0], ident, min_confidence=0.5)
    scores = np.array([r.score for r in loose if r.label != "unknown"])
    assert len(scores) > 10
    thr = float(np.median(scores))
    strict = trained.predict(images[0], ident, min_confidence=thr)
    for a, b in zip(loose, strict, strict=True):
        assert a.score == pytest.approx(b.score)
        if a.label == "unknown" or a.score < thr:
            assert b.label == "unknown"
        else:
            assert b.label == a.label
    assert sum(b.label == "unknown" for b in strict) > sum(a.label == "unknown" for a in loose)


# ------------------------------------------------------------------------------------ persistence


def _rewrite(path, meta=None, pipeline=None):
    """Rewrite a model file's members (what a tampered or hand-edited file looks like)."""
    import zipfile

    with zipfile.ZipFile(path) as zf:
        old_meta, old_pipe = json.loads(zf.read("metadata.json")), zf.read("pipeline.skops")
    with zipfile.ZipFile(path, "w") as zf:
        zf.writestr("metadata.json", json.dumps(old_meta if meta is None else meta))
        zf.writestr("pipeline.skops", old_pipe if pipeline is None else pipeline)
    return old_meta


def test_save_load_roundtrip_and_mismatches(trained, tmp_path):
    path = tmp_path / "model.model"
    trained.save(path)
    meta = read_metadata(path)
    for key in (
        "feature_params",
        "polar_params",
        "recipe_digest",
        "training",
        "classifier",
        "versions",
        "created",
        "pipeline_sha256",
    ):
        assert key in meta
    assert set(meta["versions"]) == {"sklearn", "numpy", "opencv"}
    assert [p.name for p in tmp_path.iterdir()] == ["model.model"]  # one file, no side files or temp files

    sha = file_sha256(path)
    loaded = OrientationModel.load(path, expect_features=trained.feature_params, expect_sha256=sha)
    images, _, _ = synthetic_scenes(1, seed=91)
    ident = identify(images[0], IP)
    assert loaded.predict(images[0], ident) == trained.predict(images[0], ident)

    with pytest.raises(ModelMismatchError, match="pinned"):
        OrientationModel.load(path, expect_sha256="0" * 64)
    with pytest.raises(ModelMismatchError, match=r"feature_params\.n_angles"):
        OrientationModel.load(path, expect_features=dataclasses.replace(trained.feature_params, n_angles=50))
    with pytest.raises(ModelMismatchError, match="recipe_digest"):
        OrientationModel.load(path, expect_recipe_digest="0" * 64)

    _rewrite(path, meta=dict(meta, versions=dict(meta["versions"], sklearn="0.1.0")))
    with pytest.raises(ModelMismatchError, match=r"versions\.sklearn"):
        OrientationModel.load(path)
    with pytest.raises(ModelMismatchError, match="pinned"):  # any change to the file breaks the pin
        OrientationModel.load(path, expect_sha256=sha)

    _rewrite(path, meta=dict(meta, pipeline_sha256="0" * 64))
    with pytest.raises(ModelMismatchError, match="pipeline_sha256"):
        OrientationModel.load(path)
    with pytest.raises(VisionInputError, match="no such model"):
        OrientationModel.load(tmp_path / "absent.model")


def test_nothing_is_unpickled(trained, tmp_path):
    """A pickle (the old joblib format) is refused without being opened as one; a skops pipeline naming a
    type outside the trusted list (here a function that runs shell commands) is refused before it is built."""
    import pickle

    import skops.io as sio
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import FunctionTransformer

    marker = tmp_path / "ran"

    class Boom:
        def __reduce__(self):
            return (os.system, (f"touch {marker}",))

    pickled = tmp_path / "old.joblib"
    pickled.write_bytes(pickle.dumps(Boom()))
    with pytest.raises(ModelMismatchError, match="pickled models are not loaded"):
        OrientationModel.load(pickled)

    path = trained.save(tmp_path / "m.model")
    evil = sio.dumps(make_pipeline(FunctionTransformer(os.system)))
    meta = _rewrite(path, pipeline=evil)
    _rewrite(path, meta=dict(meta, pipeline_sha256=hashlib.sha256(evil).hexdigest()))
    with pytest.raises(ModelMismatchError, match=r"untrusted types: posix\.system"):
        OrientationModel.load(path)
    assert not marker.exists()


def test_recipe_digest_roundtrip(trained, tmp_path):
    model = dataclasses.replace(trained, recipe_digest="ab" * 32)
    path = model.save(tmp_path / "m.model")
    assert OrientationModel.load(path, expect_recipe_digest="ab" * 32).recipe_digest == "ab" * 32


# ------------------------------------------------------------------------------------ labels


def test_labels_from_flag_and_from_points(tmp_path):
    g = WasherGeometry.kartridge(16.4)
    img, truth = render.random_feeder_scene(31, 30, g, lighting=render.Lighting.backlit(), frac_correct=1.0)
    fp = FeatureParams()
    by_flag = build_training_set([img], ["correct"], IP, fp)
    assert (by_flag.y == 1).all() and len(by_flag.y) >= 25
    csv_path = tmp_path / "labels.csv"
    rows = ["x,y,label"] + [f"{w.pose.x_px:.2f},{w.pose.y_px:.2f},incorrect" for w in truth.washers[:5]]
    csv_path.write_text("\n".join(rows) + "\n")
    pts = read_labels_csv(csv_path)
    by_points = build_training_set([img], [pts], IP, fp)
    assert len(by_points.y) == sum(w.pickable for w in truth.washers[:5])
    assert (by_points.y == 0).all()
    bad = tmp_path / "bad.csv"
    bad.write_text("x,y,label\n1,2,sideways\n")
    with pytest.raises(VisionInputError, match=r"bad\.csv:2.*sideways"):
        read_labels_csv(bad)
    with pytest.raises(VisionInputError, match="only one orientation"):
        compare_classifiers(
            build_training_set([img, img], ["correct", "correct"], IP, fp), names=("GaussianNB",)
        )


# ------------------------------------------------------------------ a renderer built to break the features


@pytest.mark.slow  # a few seconds: the fast suite stays under its budget
def test_independent_renderer_trained_the_papers_way():
    """2 all-correct + 2 all-incorrect frames of an independent renderer (overhead lamp, principal point
    off the image centre, per-washer gain, tips scattering 0.25 px, cue in a 0.4 px bevel at the hole
    edge or the tips). Hole-scaled features qualify and hold on unseen mixed frames; the old features
    (tip-scaled, aligned to the image centre) do not qualify on the same images."""
    from independent_scenes import PRINCIPAL_POINT, PX_PER_MM, render_scene

    ip = IdentifyParams.from_mm(20.0, PX_PER_MM, 0.2)
    train = [render_scene(s, 45, s % 2 == 0) for s in range(4)]
    unseen = [render_scene(100 + s, 60, None) for s in range(3)]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        model = OrientationModel.train(
            [i for i, _ in train],
            [t for _, t in train],
            identify_params=ip,
            feature_params=FeatureParams.for_camera(PRINCIPAL_POINT),
            min_confidence=0.8,
        )
        old = OrientationModel.train(
            [i for i, _ in train],
            [t for _, t in train],
            identify_params=ip,
            feature_params=FeatureParams(
                align="optical_centre", n_harmonics=2, n_invariant_harmonics=2, scale_by="tip"
            ),
            min_confidence=0.8,
        )
    assert model.comparison.gate_failures() == [], model.comparison.format_table()
    assert any("fewer than 3" in w for w in model.comparison.warnings)
    assert old.comparison.gate_failures(), old.comparison.format_table()
    c = _picked_counts(model, [i for i, _ in unseen], [t for _, t in unseen], ip)
    n = c["tp"] + c["fp"] + c["fn"] + c["tn"]
    assert n >= 150, c
    assert c["fp"] == 0 and c["f"] >= 0.99 and c["unknown"] <= 0.05 * n, c
    res = model.predict(unseen[0][0], identify(unseen[0][0], ip))
    assert {r.scaled_by for r in res if r.score > 0} == {"hole"}
