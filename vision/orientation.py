"""Orientation of washers on the feeder: correct side up (teeth towards the camera) or not (paper, IV-D).

Training data
-------------
``build_training_set`` turns images plus labels into a feature matrix with one **group per image**. Labels
per image can be

* ``"correct"`` / ``"incorrect"`` (or True / False): every washer in the image has that orientation, as in
  the paper's two images;
* a sequence of ``(x_px, y_px, label)`` points, e.g. from an operator's CSV (``read_labels_csv``), matched
  to the nearest detected washer within half a washer radius;
* a renderer truth object with ``washers[i].pose.x_px / .y_px / .correct`` (duck-typed, so the vision does
  not import the simulator).

Only washers that are pickable (seen whole, not touching, clear) are used.

Evaluation
----------
``compare_classifiers`` trains the paper's seven classifiers (and, when named, a logistic regression),
each in a pipeline with the scaling it needs (StandardScaler for SVC, KNN, GaussianNB and the logistic
regression; MinMaxScaler, clipped, for MultinomialNB which needs
non-negative input; SVC with ``gamma="scale"``; AdaBoost on ``max_features``-limited stumps). Scores are
always on **images not used for training**: a held-out set of whole images for the Table I counts, and
``StratifiedGroupKFold`` over images on the training part for the cross-validation mean/std of F. The
positive class is "correct" (1): a false positive is an incorrect washer that would be picked.

Threshold and choice (:func:`tune_threshold`, :func:`choose`): a washer is picked when predicted correct
with probability >= the threshold, and a classifier's threshold is tuned on its out-of-fold probabilities,
so a classifier that separates the washers but whose probabilities are timid or bold on new images keeps
its separation. Each fold is scored at the threshold tuned on the *other* folds (never on its own images);
the model deploys the threshold tuned on all folds. Then the choice (``vision.choice``): only a classifier
that passes the qualification gate on its worst fold, ranked by fewest false picks, highest F of the picks
(unknowns count as misses), fewest unknowns, the order of the classifiers; of those the first is not
clearly better than, the faster (its deployed prediction of a 120-washer frame, timed here). The paper's
plain counts are printed alongside. The chosen pipeline is refitted on all images before it is saved.

Persistence
-----------
``save`` writes one file, a zip of ``metadata.json`` (feature and polar parameters, recipe digest, training
set description, classifier name, library versions, creation time, the SHA-256 of the pipeline member) and
``pipeline.skops``, the pipeline in skops format. Nothing is ever unpickled: skops rebuilds the pipeline
only from types it trusts (scikit-learn estimators, numpy, scipy) and the few named in
:data:`TRUSTED_TYPES`. ``load`` checks the pinned file digest when given, then the metadata, and refuses
(``ModelMismatchError`` naming the field) a model whose feature parameters or recipe digest differ from what
the caller expects, or that was made with another major.minor of scikit-learn, numpy or OpenCV, or whose
pipeline does not match its digest; only then is the pipeline rebuilt.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import hashlib
import io
import json
import os
import tempfile
import time
import zipfile
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from inputs.csv_table import number, read_csv
from vision.choice import FRAME_BUDGET_MS, FRAME_WASHERS, RULE, decide
from vision.errors import ModelMismatchError, VisionInputError
from vision.features import NORMALISATION, FeatureParams, describe, feature_radii, polar_features
from vision.identify import Identification, IdentifyParams, identify, match_points
from vision.records import frozen_records
from vision.stages import Stages

LABELS = ("incorrect", "correct")  # class 0, class 1 (positive: pickable side up)
UNKNOWN = "unknown"
#: A point label that says: what the identification found here is not a washer (debris, a glint). Never trained
#: on (only labels >= 0 are); -1 is a washer with no label.
NOT_A_WASHER = -2
#: The words of a point label (``image,x,y,label`` files), by value: what a labels file is written with.
LABEL_WORDS = {1: "correct", 0: "incorrect", NOT_A_WASHER: "not-a-washer"}
#: The seven classifiers of the paper's Table I.
PAPER_CLASSIFIERS = (
    "SVC",
    "MultinomialNB",
    "GaussianNB",
    "DecisionTreeClassifier",
    "AdaBoostClassifier",
    "RandomForestClassifier",
    "KNeighborsClassifier",
)
#: What ``compare_classifiers`` compares by default.
CLASSIFIERS = PAPER_CLASSIFIERS
#: Further classifiers ``make_classifier`` knows (pass them in ``names``): a linear model, which on the
#: harmonic features has no false positives on unseen sets either and predicts a frame in a fraction of a
#: millisecond, but misses or leaves unknown 2..3x more correct washers than the forest or the SVC.
EXTRA_CLASSIFIERS = ("LogisticRegression",)
MODEL_FORMAT = 2  # 2: one zip (metadata.json + pipeline.skops); 1 was a joblib pickle


@dataclass(frozen=True)
class OrientationResult:
    """``label``: "correct" | "incorrect" | "unknown"; ``score``: probability of the predicted class
    (0..1), or 0.0 when the washer could not be measured (e.g. its polar disc leaves the image).
    ``scaled_by``: what the polar grid was scaled by, "hole" or "tip" (the fallback where the hole was not
    fitted, or a model made before the hole radius); "" when not measured."""

    label: str
    score: float
    scaled_by: str = ""


#: The fields of :class:`OrientationResult` in the order ``predict_features`` builds them.
_RESULT_FIELDS = ("label", "score", "scaled_by")


def _results(rows) -> list[OrientationResult]:
    """One result per (label, score, scaled_by) row: ``vision.records.frozen_records`` with the three names
    written out, which for three fields costs half of the generic zip (120 a frame, in the deployed
    prediction's budget)."""
    frozen_records(OrientationResult, _RESULT_FIELDS, ())  # the names are the dataclass's, or TypeError
    new, set_dict = object.__new__, object.__setattr__
    out = []
    for label, score, scaled in rows:
        res = new(OrientationResult)
        set_dict(res, "__dict__", {"label": label, "score": score, "scaled_by": scaled})
        out.append(res)
    return out


@dataclass(frozen=True)
class TrainingSet:
    """Feature matrix ``X`` (n, n_features), labels ``y`` (1 = correct), ``groups`` (image index per row)."""

    X: np.ndarray
    y: np.ndarray
    groups: np.ndarray
    image_names: tuple[str, ...]
    feature_params: FeatureParams

    @property
    def n_images(self) -> int:
        return len(np.unique(self.groups))

    def subset(self, mask: np.ndarray) -> TrainingSet:
        return TrainingSet(
            self.X[mask], self.y[mask], self.groups[mask], self.image_names, self.feature_params
        )

    def description(self) -> dict:
        return {
            "n_samples": int(len(self.y)),
            "n_correct": int((self.y == 1).sum()),
            "n_incorrect": int((self.y == 0).sum()),
            "n_images": int(self.n_images),
            "images": list(self.image_names),
        }


# ----------------------------------------------------------------------------------------------- labels


def parse_label(value: Any, where: str) -> int:
    """``"correct"/"1"/True -> 1``, ``"incorrect"/"0"/False -> 0``; anything else is a VisionInputError."""
    if isinstance(value, bool | np.bool_):
        return int(bool(value))
    if isinstance(value, int | np.integer) and int(value) in (0, 1, NOT_A_WASHER):
        return int(value)
    s = str(value).strip().lower()
    if s in ("correct", "1", "true", "up", "good"):
        return 1
    if s in ("incorrect", "0", "false", "down", "flipped"):
        return 0
    if s == LABEL_WORDS[NOT_A_WASHER]:
        return NOT_A_WASHER
    raise VisionInputError(
        f"{where}: label {value!r} must be 'correct', 'incorrect' (or 1 / 0) or '{LABEL_WORDS[NOT_A_WASHER]}'"
    )


def read_labels_csv(path: str | os.PathLike) -> list[tuple[float, float, int]]:
    """Read an operator's label file: header ``x,y,label`` (pixels; label correct/incorrect or 1/0)."""
    p = Path(path)
    rows = read_csv(p, required=("x", "y", "label"), allowed=(), error=_input_error, what="a label")
    out = [
        (
            float(number(r.cells["x"], "x", r.where, _input_error, lo=0, hi=100_000)),
            float(number(r.cells["y"], "y", r.where, _input_error, lo=0, hi=100_000)),
            parse_label(r.cells["label"], r.where),
        )
        for r in rows
    ]
    if not out:
        raise VisionInputError(f"{p}: no labelled washers")
    return out


def _input_error(where: str, message: str) -> VisionInputError:
    return VisionInputError(f"{where}: {message}")


def labels_for(ident: Identification, labels: Any, where: str) -> np.ndarray:
    """Label per washer of ``ident`` (1, 0, -1 = unlabelled, or NOT_A_WASHER): a label for the whole image,
    the renderer's truth, or points ``(x, y, label)`` each matched to the washer it lies on."""
    n = len(ident.washers)
    if isinstance(labels, str | bool | int | np.integer | np.bool_):
        return np.full(n, parse_label(labels, where), int)
    if hasattr(labels, "washers"):  # renderer truth: washers[i].pose.{x_px, y_px, correct}
        pts = [(w.pose.x_px, w.pose.y_px, int(bool(w.pose.correct))) for w in labels.washers]
    else:
        pts = [(float(x), float(y), parse_label(lab, where)) for x, y, lab in labels]
    out = np.full(n, -1, int)
    if not pts or n == 0:
        return out
    arr = np.array([(p[0], p[1]) for p in pts], np.float64)
    lab = np.array([p[2] for p in pts], int)
    max_d = 0.5 * float(np.median(ident.radii_px()))
    di, pi = match_points(ident.centers_xy(), arr, max_d)
    out[di] = lab[pi]
    return out


def build_training_set(
    images: Sequence[np.ndarray],
    labels: Sequence[Any],
    identify_params: IdentifyParams | Sequence[IdentifyParams],
    feature_params: FeatureParams,
    *,
    names: Sequence[str] | None = None,
) -> TrainingSet:
    """Features and labels of every pickable, labelled washer; ``groups`` = index of its image.

    ``identify_params`` is one set for all images or one per image (e.g. washers of several sizes)."""
    if len(images) != len(labels):
        raise VisionInputError(f"build_training_set: {len(images)} images but {len(labels)} label entries")
    if isinstance(identify_params, IdentifyParams):
        identify_params = [identify_params] * len(images)
    if len(identify_params) != len(images):
        raise VisionInputError(
            f"build_training_set: {len(images)} images but {len(identify_params)} identify params"
        )
    names = tuple(names) if names is not None else tuple(f"image{i}" for i in range(len(images)))
    chosen: list[tuple[int, list, np.ndarray]] = []
    for i, (img, lab) in enumerate(zip(images, labels, strict=True)):
        ident = identify(img, identify_params[i])
        y = labels_for(ident, lab, names[i])
        keep = (
            np.array([w.pickable for w in ident.washers], bool) & (y >= 0)
            if ident.washers
            else np.zeros(0, bool)
        )
        if keep.any():
            chosen.append((i, [w for w, k in zip(ident.washers, keep, strict=True) if k], y[keep]))
    if not chosen:
        raise VisionInputError("build_training_set: no labelled pickable washers found in the images")
    if feature_params.scale_by == "hole" and feature_params.tip_hole_ratio is None:
        feature_params = dataclasses.replace(
            feature_params, tip_hole_ratio=learn_tip_hole_ratio([w for _, ws, _ in chosen for w in ws])
        )
    xs, ys, gs = [], [], []
    for i, sel, y in chosen:
        radii, _ = feature_radii(
            np.array([w.radius_px for w in sel]), np.array([w.hole_radius_px for w in sel]), feature_params
        )
        f, valid = polar_features(images[i], np.array([(w.x_px, w.y_px) for w in sel]), radii, feature_params)
        xs.append(f[valid])
        ys.append(y[valid])
        gs.append(np.full(int(valid.sum()), i))
    return TrainingSet(np.concatenate(xs), np.concatenate(ys), np.concatenate(gs), names, feature_params)


def learn_tip_hole_ratio(washers: Sequence) -> float:
    """Median fitted tip / hole radius of washers (those with a hole radius): scales every later washer's
    polar grid from its precise hole radius. The median of many washers of both orientations averages the
    tip radius's orientation bias and noise away, which a single washer's tip radius cannot."""
    r = np.array([w.radius_px / w.hole_radius_px for w in washers if np.isfinite(w.hole_radius_px)])
    if len(r) < 3:
        raise VisionInputError(
            f"feature scale_by = 'hole': only {len(r)} training washers have a fitted hole radius (need 3): "
            "set tip_hole_ratio or scale by the tip radius"
        )
    return round(float(np.median(r)), 4)


# ------------------------------------------------------------------------------------------ classifiers


def make_classifier(name: str, seed: int = 0):
    """The paper's classifier ``name`` in the pipeline with the scaling it needs (see module doc)."""
    from sklearn.calibration import CalibratedClassifierCV
    from sklearn.ensemble import AdaBoostClassifier, RandomForestClassifier
    from sklearn.linear_model import LogisticRegression
    from sklearn.naive_bayes import GaussianNB, MultinomialNB
    from sklearn.neighbors import KNeighborsClassifier
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import MinMaxScaler, StandardScaler
    from sklearn.svm import SVC
    from sklearn.tree import DecisionTreeClassifier

    if name == "SVC":
        # Platt-calibrated probabilities from out-of-fold decisions, one SVC refitted on all data.
        svc = CalibratedClassifierCV(SVC(gamma="scale", C=1.0), method="sigmoid", cv=3, ensemble=False)
        return make_pipeline(StandardScaler(), svc)
    if name == "MultinomialNB":
        return make_pipeline(MinMaxScaler(clip=True), MultinomialNB())
    if name == "GaussianNB":
        return make_pipeline(StandardScaler(), GaussianNB())
    if name == "DecisionTreeClassifier":
        return make_pipeline(DecisionTreeClassifier(random_state=seed))
    # AdaBoost's and the forest's scores are not probabilities (AdaBoost's crowd around 0.5, the forest's
    # vote fractions are timid on new lighting), so they are Platt-calibrated like the SVC.
    if name == "AdaBoostClassifier":
        stump = DecisionTreeClassifier(max_depth=1, max_features="sqrt", random_state=seed)
        ada = AdaBoostClassifier(estimator=stump, n_estimators=100, random_state=seed)
        return make_pipeline(CalibratedClassifierCV(ada, method="sigmoid", cv=3, ensemble=False))
    if name == "RandomForestClassifier":
        # 40 trees: prediction runs on every feeder image (~120 washers) and must stay within the frame budget;
        # more trees did not change held-out F on the synthetic sets (the paper's library default was 10).
        rf = RandomForestClassifier(n_estimators=40, random_state=seed, n_jobs=1)
        return make_pipeline(CalibratedClassifierCV(rf, method="sigmoid", cv=3, ensemble=False))
    if name == "KNeighborsClassifier":
        return make_pipeline(StandardScaler(), KNeighborsClassifier(n_neighbors=5))
    if name == "LogisticRegression":
        return make_pipeline(StandardScaler(), LogisticRegression(C=1.0, max_iter=2000))
    raise VisionInputError(
        f"unknown classifier {name!r}: choose from {', '.join((*CLASSIFIERS, *EXTRA_CLASSIFIERS))}"
    )


#: The qualification gate a model must pass on its worst held-out fold before it may be saved.
GATE_MAX_FALSE_PICKS = 0
GATE_MIN_F = 0.95
GATE_MAX_UNKNOWN_FRAC = 0.10
#: A class seen in fewer images than this cannot be told apart from those images' blur, noise and
#: exposure (one orientation per image lets a classifier learn the image instead).
MIN_IMAGES_PER_CLASS = 3
#: The thresholds :func:`tune_threshold` chooses from (probability of the predicted class). 0.5 takes every
#: plain prediction; the steps near 1 matter for classifiers whose wrong answers are confident.
THRESHOLD_GRID = (0.5, 0.55, 0.6, 0.65, 0.7, 0.75, 0.8, 0.85, 0.9, 0.95, 0.975, 0.99)


@dataclass(frozen=True)
class ComparisonRow:
    """One classifier, scored only on images it was not trained on (grouped folds over images).

    ``tp .. f``: the paper's Table I counts of plain predictions, pooled over the folds. ``fp_picked``,
    ``f_picked``, ``n_unknown``: what the cell does (a washer is picked when predicted correct with
    probability >= the threshold; a correct washer left unknown is a miss), pooled; each fold at its
    threshold ``fold_thresholds`` (tuned on the other folds, or fixed). ``min_confidence``: the threshold
    the model deploys (tuned on all folds, or fixed). ``worst_*``: the worst fold, which the choice and the
    qualification gate use. ``cv_f_mean/std``: F of the picks over the folds."""

    name: str
    tp: int
    tn: int
    fp: int
    fn: int
    prec: float
    rec: float
    f: float
    cv_f_mean: float
    cv_f_std: float
    fit_s: float
    predict_ms: float  # scikit-learn's predict_proba of a whole held-out fold, mean over the folds
    min_confidence: float = 0.5
    fp_picked: int = 0
    f_picked: float = 0.0
    n_unknown: int = 0
    worst_fp_picked: int = 0
    worst_f_picked: float = 0.0
    worst_unknown_frac: float = 0.0
    n_folds: int = 0
    fold_thresholds: tuple[float, ...] = ()
    threshold_tuned: bool = False
    # the deployed prediction (vision.fast_proba) of a FRAME_WASHERS-washer frame, CPU ms; NaN: not timed
    frame_ms: float = float("nan")

    def gate_checks(self) -> list[tuple[str, str]]:
        """(short, full) text of each gate criterion this classifier fails (empty: it qualifies)."""
        out = []
        if self.n_folds < 1:
            out.append(("no fold scored", "no held-out fold could be scored"))
        fp = self.worst_fp_picked
        if fp > GATE_MAX_FALSE_PICKS:
            out.append(
                (
                    f"{fp} false pick{'s' if fp != 1 else ''}",
                    f"worst fold has {fp} false pick{'s' if fp != 1 else ''} (must be {GATE_MAX_FALSE_PICKS})",
                )
            )
        if not self.worst_f_picked >= GATE_MIN_F:
            f = f"F {self.worst_f_picked:.3f} < {GATE_MIN_F}"
            out.append((f, f"worst-fold {f} (unknowns count as misses)"))
        if self.worst_unknown_frac > GATE_MAX_UNKNOWN_FRAC:
            unk, cap = 100 * self.worst_unknown_frac, 100 * GATE_MAX_UNKNOWN_FRAC
            out.append(
                (
                    f"{unk:.0f} % unknown > {cap:.0f} %",
                    f"worst fold leaves {unk:.1f} % unknown (max {cap:.0f} %)",
                )
            )
        return out

    def gate_failures(self) -> list[str]:
        """Why this classifier may not be deployed (empty: it qualifies)."""
        return [full for _, full in self.gate_checks()]

    @property
    def qualifies(self) -> bool:
        return not self.gate_failures()


@dataclass(frozen=True)
class ImageErrors:
    """How often the chosen classifier's held-out answer disagreed with an image's labels: where to look
    for a wrong label (or an image unlike the others)."""

    image: str
    label: str  # the majority label of the image's washers
    n_washers: int
    n_wrong: int  # plain prediction differs from the label


@dataclass(frozen=True)
class ComparisonTable:
    rows: tuple[ComparisonRow, ...]
    chosen: str  # the classifier the rule ranks first; it may be saved only when it qualifies
    n_train: int
    n_test: int
    train_images: int
    test_images: int
    features: str
    cv_folds: int
    warnings: tuple[str, ...] = ()
    image_errors: tuple[ImageErrors, ...] = ()  # of the chosen classifier, most disagreeing first

    def row(self, name: str) -> ComparisonRow:
        for r in self.rows:
            if r.name == name:
                return r
        raise KeyError(name)

    def gate_failures(self) -> list[str]:
        """Why the chosen classifier may not be saved (empty: it qualifies)."""
        return self.row(self.chosen).gate_failures()

    @property
    def qualified(self) -> bool:
        return self.row(self.chosen).qualifies

    def verdict(self, name: str) -> str:
        """Why ``name`` is or is not chosen, in the words of the rule (``vision.choice``)."""
        r = self.row(name)
        steps = decide(self.rows)
        best = self.row(steps.best)
        if r.name == self.chosen:
            if not r.qualifies:
                return "not saved: ranked first, but " + "; ".join(_short_failures(r))
            if r.name == steps.best:
                return "chosen: qualifies, first by the rule"
            return f"chosen: qualifies, as good as {best.name} and {_times(best, r)} faster"
        if not r.qualifies:
            return "not chosen: " + "; ".join(_short_failures(r))
        if r.name not in steps.as_good:
            return f"not chosen: qualifies, but {_ranked_below(r, best)} (clearly worse)"
        if r.name not in steps.quick:
            return (
                f"not chosen: as good, but {_times(r, self.row(steps.fastest))} slower than {steps.fastest}"
            )
        return f"not chosen: qualifies, but {_ranked_below(r, self.row(self.chosen))}"

    def format_table(self) -> str:
        tuned = any(r.threshold_tuned for r in self.rows)
        how = "tuned per classifier on the other folds" if tuned else "fixed"
        head = (
            f"Table I on {self.n_test} washers of {self.test_images} images, each scored by a model not trained "
            f"on its image ({self.cv_folds} grouped folds; {self.n_train} washers from {self.train_images} "
            f"training images); {self.features}\nthreshold p: {how}; a washer is picked at p >= thr\n"
        )
        cols = (
            f"{'name':<24}{'tp':>5}{'tn':>5}{'fp':>5}{'fn':>5}{'prec':>7}{'rec':>7}{'F':>7}"
            f"   at thr: {'thr':>5}{'fp':>4}{'unk':>5}{'F':>7}   worst fold: {'fp':>3}{'F':>7}{'unk%':>6}"
            f"{'fit s':>7}{'ms/frame':>9}  verdict"
        )
        lines = [head + cols]
        for r in self.rows:
            verdict = self.verdict(r.name)
            mark = "<- chosen" if r.name == self.chosen and r.qualifies else verdict
            lines.append(
                f"{r.name:<24}{r.tp:>5}{r.tn:>5}{r.fp:>5}{r.fn:>5}{r.prec:>7.3f}{r.rec:>7.3f}{r.f:>7.3f}"
                f"   {'':>7} {r.min_confidence:>5.3g}{r.fp_picked:>4}{r.n_unknown:>5}{r.f_picked:>7.3f}"
                f"   {'':>11} {r.worst_fp_picked:>3}{r.worst_f_picked:>7.3f}{100 * r.worst_unknown_frac:>6.1f}"
                f"{r.fit_s:>7.2f}{r.frame_ms:>9.3f}  {mark}"
            )
        lines.append(RULE)
        if not self.qualified:
            lines.append(f"no classifier qualifies: nothing is chosen ({self.chosen} came closest)")
        elif self.row(self.chosen).frame_ms > FRAME_BUDGET_MS:
            lines.append(
                f"warning: {self.chosen} predicts a {FRAME_WASHERS}-washer frame in "
                f"{self.row(self.chosen).frame_ms:.3f} ms, over the {FRAME_BUDGET_MS:g} ms budget"
            )
        lines += [f"warning: {w}" for w in self.warnings]
        return "\n".join(lines)

    def to_dict(self) -> dict:
        return {
            "chosen": self.chosen if self.qualified else None,
            "closest": self.chosen,
            "n_train": self.n_train,
            "n_test": self.n_test,
            "train_images": self.train_images,
            "test_images": self.test_images,
            "features": self.features,
            "cv_folds": self.cv_folds,
            "warnings": list(self.warnings),
            "gate": {
                "max_false_picks": GATE_MAX_FALSE_PICKS,
                "min_f": GATE_MIN_F,
                "max_unknown_frac": GATE_MAX_UNKNOWN_FRAC,
                "failures": self.gate_failures(),
            },
            "rule": RULE,
            "rows": [
                {**r.__dict__, "frame_ms": r.frame_ms if r.frame_ms == r.frame_ms else None}  # NaN: None
                | {"verdict": self.verdict(r.name)}
                for r in self.rows
            ],
            "image_errors": [e.__dict__ for e in self.image_errors],
        }


def comparison_from_dict(d: Any) -> ComparisonTable | None:
    """The table :meth:`ComparisonTable.to_dict` wrote into a model file's metadata; None where there is none
    or it was written in another layout (a model made before a field was added)."""
    if not isinstance(d, dict):
        return None
    fields = {f.name for f in dataclasses.fields(ComparisonRow)}
    try:
        rows = tuple(
            ComparisonRow(
                **{
                    k: (tuple(v) if k == "fold_thresholds" else float("nan") if v is None else v)
                    for k, v in r.items()
                    if k in fields
                }
            )
            for r in d["rows"]
        )
        return ComparisonTable(
            rows,
            d["closest"],
            d["n_train"],
            d["n_test"],
            d["train_images"],
            d["test_images"],
            d["features"],
            d["cv_folds"],
            tuple(d.get("warnings", ())),
            tuple(ImageErrors(**e) for e in d.get("image_errors", ())),
        )
    except (KeyError, TypeError):
        return None


def _short_failures(r: ComparisonRow) -> list[str]:
    """The gate failures of ``r`` in table width."""
    return [short for short, _ in r.gate_checks()]


def _times(slow: ComparisonRow, fast: ComparisonRow) -> str:
    """How many times ``fast``'s frame time ``slow``'s is, in words."""
    return f"{slow.frame_ms / max(fast.frame_ms, 1e-9):.1f}x ({slow.frame_ms:.3f} vs {fast.frame_ms:.3f} ms/frame)"


def _ranked_below(r: ComparisonRow, best: ComparisonRow) -> str:
    """The first score of the rule's step 2 on which ``r`` loses to ``best`` (both qualify)."""
    if r.worst_fp_picked != best.worst_fp_picked:
        return f"{r.worst_fp_picked} false picks > {best.worst_fp_picked} of {best.name}"
    if r.worst_f_picked != best.worst_f_picked:
        return f"worst-fold F {r.worst_f_picked:.3f} < {best.worst_f_picked:.3f} of {best.name}"
    if r.worst_unknown_frac != best.worst_unknown_frac:
        return (
            f"worst fold {100 * r.worst_unknown_frac:.1f} % unknown > "
            f"{100 * best.worst_unknown_frac:.1f} % of {best.name}"
        )
    if r.f_picked != best.f_picked:
        return f"pooled F {r.f_picked:.3f} < {best.f_picked:.3f} of {best.name}"
    return f"ties with {best.name}, which comes first in the list"


def _counts(y_true: np.ndarray, y_pred: np.ndarray) -> tuple[int, int, int, int, float, float, float]:
    """Counts with the positive class 1. A prediction of -1 (unknown) is never a pick: for a correct
    washer it is a miss (fn), for an incorrect one nothing happens (tn)."""
    tp = int(((y_pred == 1) & (y_true == 1)).sum())
    tn = int(((y_pred != 1) & (y_true == 0)).sum())
    fp = int(((y_pred == 1) & (y_true == 0)).sum())
    fn = int(((y_pred != 1) & (y_true == 1)).sum())
    prec = tp / (tp + fp) if tp + fp else 0.0
    rec = tp / (tp + fn) if tp + fn else 0.0
    f = 2 * prec * rec / (prec + rec) if prec + rec else 0.0
    return tp, tn, fp, fn, prec, rec, f


def images_per_class(data: TrainingSet) -> dict[str, int]:
    """How many images hold washers of each class."""
    return {LABELS[c]: len(np.unique(data.groups[data.y == c])) for c in (0, 1)}


def training_warnings(data: TrainingSet) -> list[str]:
    """Reasons the training data cannot show that a model generalises (``cell vision train`` refuses
    them without ``--force``)."""
    out = []
    for name, k in images_per_class(data).items():
        if k < MIN_IMAGES_PER_CLASS:
            out.append(
                f"class {name!r} comes from {k} image{'s' if k != 1 else ''} (fewer than {MIN_IMAGES_PER_CLASS}): "
                "a classifier can learn those images' blur, noise and exposure instead of the orientation"
            )
    return out


def grouped_folds(data: TrainingSet, n_folds: int, seed: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """(train rows, test rows) per fold; every image is in the test part of exactly one fold and never in
    the training part of its own fold. Images are dealt to folds per majority class, so each fold's
    training part keeps both classes where each class has at least ``n_folds`` images."""
    g = np.unique(data.groups)
    rng = np.random.default_rng(seed)
    major = np.array([int(round(float(data.y[data.groups == gi].mean()))) for gi in g])
    fold_of = {}
    offset = 0
    for c in (1, 0):
        members = rng.permutation(g[major == c])
        for i, gi in enumerate(members):
            fold_of[int(gi)] = (i + offset) % n_folds
        offset += len(members)
    fold = np.array([fold_of[int(gi)] for gi in data.groups])
    out = []
    for k in range(n_folds):
        te = fold == k
        if te.any() and len(np.unique(data.y[~te])) == 2:
            out.append((np.flatnonzero(~te), np.flatnonzero(te)))
    return out


def pick_outcome(y_true: np.ndarray, p1: np.ndarray, threshold: float) -> tuple[int, float | None, float]:
    """(false picks, F of the picks or None without a correct washer, unknown fraction) of washers with
    labels ``y_true`` and probabilities of "correct" ``p1`` at ``threshold`` (as ``predict_features``
    decides: the plain label where its probability reaches the threshold, else unknown)."""
    sure = np.maximum(p1, 1.0 - p1) >= threshold
    picked = np.where(sure, (p1 >= 0.5).astype(int), -1)
    _, _, fp, _, _, _, f = _counts(y_true, picked)
    return fp, (f if (y_true == 1).any() else None), float((~sure).mean()) if len(p1) else 0.0


def tune_threshold(
    y_true: np.ndarray, p1: np.ndarray, parts: Sequence[np.ndarray], grid: Sequence[float] = THRESHOLD_GRID
) -> float:
    """The threshold of ``grid`` with the best worst part (each of ``parts`` is the rows of one held-out
    fold, scored by a model not trained on it): fewest false picks, then the highest F of the picks, then
    the fewest unknowns, as the gate and the choice rank; a tie goes to the higher threshold, the wider
    margin against a false pick on new images."""

    def worst(thr: float) -> tuple[int, float, float, float]:
        out = [pick_outcome(y_true[i], p1[i], thr) for i in parts]
        fs = [f for _, f, _ in out if f is not None]
        return (
            max(fp for fp, _, _ in out),
            -(min(fs) if fs else 0.0),
            max(u for _, _, u in out),
            -thr,
        )

    return min(grid, key=worst)


def fold_summary(
    fold_fp: Sequence[int], fold_f: Sequence[float], fold_unk: Sequence[float]
) -> tuple[int, float, float, float, float]:
    """(false picks, F of the picks, unknown fraction) of the worst held-out fold, each criterion on its own,
    and the mean and spread of F over the folds: what the gate and the choice read. A fold without a correct
    washer has no F (``fold_f`` leaves it out); with no F at all the worst F is 0 and the mean NaN."""
    cv = np.array(fold_f) if fold_f else np.array([np.nan])
    return (
        int(max(fold_fp)),
        float(min(fold_f)) if fold_f else 0.0,
        float(max(fold_unk)),
        float(cv.mean()),
        float(cv.std()),
    )


def compare_classifiers(
    train: TrainingSet,
    test: TrainingSet | None = None,
    *,
    names: Sequence[str] = CLASSIFIERS,
    cv_folds: int = 4,
    seed: int = 0,
    min_confidence: float = 0.5,
    tune: bool = False,
) -> ComparisonTable:
    """Score each classifier on images it was not trained on and choose one (see :func:`choose`).

    Without ``test``: grouped folds over the images of ``train`` (up to ``cv_folds``, at most the number of
    images of the rarer class). With ``test``: one fold, trained on ``train``, scored on ``test``.
    ``tune``: each classifier's threshold is tuned on the folds (:func:`tune_threshold`; needs 2 folds or
    more, else ``min_confidence`` stays); otherwise every classifier is scored at ``min_confidence``."""
    from sklearn.base import clone

    from vision.fast_proba import deployed_proba, frame_ms

    if len(np.unique(train.y)) < 2:
        raise VisionInputError(
            "training images hold only one orientation: need both correct and incorrect washers"
        )
    if test is not None:
        offset = int(train.groups.max()) + 1
        data = TrainingSet(
            np.concatenate([train.X, test.X]),
            np.concatenate([train.y, test.y]),
            np.concatenate([train.groups, test.groups + offset]),
            train.image_names,
            train.feature_params,
        )
        n_tr = len(train.y)
        folds = [(np.arange(n_tr), np.arange(n_tr, len(data.y)))]
    else:
        data = train
        per_class = min(images_per_class(train).values())
        folds = (
            grouped_folds(train, int(min(cv_folds, max(2, per_class))), seed) if data.n_images >= 2 else []
        )
    if not folds:
        raise VisionInputError(
            "cannot hold out whole images: need at least 2 images and, after holding one out, both "
            f"orientations left to train on ({images_per_class(train)} images per class)"
        )
    tuned = tune and len(folds) >= 2
    rows = []
    plain_of: dict[str, np.ndarray] = {}
    test_rows = np.concatenate([te for _, te in folds])
    for name in names:
        proto = make_classifier(name, seed)
        p1 = np.full(len(data.y), np.nan)
        fold_fit, fold_pred = [], []
        for tr_i, te_i in folds:
            t0 = time.perf_counter()
            model = clone(proto).fit(data.X[tr_i], data.y[tr_i])
            fold_fit.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            proba = model.predict_proba(data.X[te_i])
            fold_pred.append(time.perf_counter() - t0)
            p1[te_i] = proba[:, list(model.classes_).index(1)]
            if len(fold_fit) == 1:  # the first fold's model, as the cell would deploy it, on a feeder frame
                frame = frame_ms(deployed_proba(model), data.X[te_i])
        parts = [te for _, te in folds]
        if tuned:
            # A fold's threshold never sees that fold's scores: the reported numbers stay held-out.
            thresholds = [
                tune_threshold(data.y, p1, [q for j, q in enumerate(parts) if j != k])
                for k in range(len(parts))
            ]
            deployed = tune_threshold(data.y, p1, parts)
        else:
            thresholds = [float(min_confidence)] * len(parts)
            deployed = float(min_confidence)
        plain = np.full(len(data.y), -1)
        picked = np.full(len(data.y), -1)
        unknown = np.zeros(len(data.y), bool)
        fold_fp, fold_f, fold_unk = [], [], []
        for te_i, thr in zip(parts, thresholds, strict=True):
            q = p1[te_i]
            sure = np.maximum(q, 1 - q) >= thr
            plain[te_i] = (q >= 0.5).astype(int)
            picked[te_i] = np.where(sure, plain[te_i], -1)
            unknown[te_i] = ~sure
            fp_k, f_k, unk_k = pick_outcome(data.y[te_i], q, thr)
            fold_fp.append(fp_k)
            if f_k is not None:
                fold_f.append(f_k)
            fold_unk.append(unk_k)
        plain_of[name] = plain
        yt = data.y[test_rows]
        tp, tn, fp, fn, prec, rec, f = _counts(yt, plain[test_rows])
        _, _, fp_c, _, _, _, f_c = _counts(yt, picked[test_rows])
        worst_fp, worst_f, worst_unk, cv_mean, cv_std = fold_summary(fold_fp, fold_f, fold_unk)
        rows.append(
            ComparisonRow(
                name,
                tp,
                tn,
                fp,
                fn,
                prec,
                rec,
                f,
                cv_mean,
                cv_std,
                float(np.mean(fold_fit)),
                float(np.mean(fold_pred)) * 1e3,
                float(deployed),
                fp_c,
                f_c,
                int(unknown[test_rows].sum()),
                worst_fp,
                worst_f,
                worst_unk,
                len(folds),
                tuple(float(t) for t in thresholds),
                tuned,
                round(frame, 4),
            )
        )
    chosen = choose(rows)
    n_test = len(test_rows)
    return ComparisonTable(
        tuple(rows),
        chosen,
        int(len(train.y)),
        int(n_test),
        train.n_images,
        int(len(np.unique(data.groups[test_rows]))),
        describe(train.feature_params),
        len(folds),
        tuple(training_warnings(data)),
        image_errors(data, plain_of[chosen], test_rows),
    )


def image_errors(data: TrainingSet, plain: np.ndarray, rows: np.ndarray) -> tuple[ImageErrors, ...]:
    """Per held-out image: its washers whose plain held-out prediction differs from the label; most
    disagreeing first (by fraction), images without a disagreement left out."""
    out = []
    for g in np.unique(data.groups[rows]):
        sel = rows[data.groups[rows] == g]
        wrong = int((plain[sel] != data.y[sel]).sum())
        if wrong:
            name = data.image_names[g] if g < len(data.image_names) else f"held-out image {g}"
            label = LABELS[int(round(float(data.y[sel].mean())))]
            out.append(ImageErrors(str(name), label, int(len(sel)), wrong))
    return tuple(sorted(out, key=lambda e: (-e.n_wrong / e.n_washers, e.image)))


def choose(rows: Sequence[ComparisonRow]) -> str:
    """The classifier the rule of ``vision.choice`` deploys: a qualifier, by its held-out scores, the faster
    of those as good as the first. When none qualifies, the one that came closest (nothing is saved then)."""
    if not rows:
        raise VisionInputError("choose: no classifiers were compared")
    return decide(rows).chosen


# ------------------------------------------------------------------------------------------------ model


def _versions() -> dict[str, str]:
    # scikit-learn's version from its installed metadata: a cell that runs the deployed arrays never imports it
    from importlib.metadata import version

    return {"sklearn": version("scikit-learn"), "numpy": np.__version__, "opencv": cv2.__version__}


def _major_minor(v: str) -> str:
    return ".".join(v.split(".")[:2])


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _write_atomic(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=str(path.parent))
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


@dataclass
class OrientationModel:
    """A trained orientation classifier with the parameters it was trained with.

    ``min_confidence``: predictions whose probability is below it are "unknown" (never picked).
    """

    fitted: (
        Any  # the fitted scikit-learn pipeline; None until :attr:`pipeline` first needs it (a loaded model)
    )
    classifier: str
    feature_params: FeatureParams
    identify_params: IdentifyParams | None = None
    min_confidence: float = 0.9
    recipe_digest: str | None = None
    training: dict = field(default_factory=dict)
    comparison: ComparisonTable | None = None
    created: str = ""
    # the pipeline's predict_proba; for the calibrated AdaBoost of stumps and the calibrated forest, the same
    # bits from arrays (vision.fast_proba: well under a millisecond a frame instead of 16..18 ms)
    _proba: Any = field(init=False, repr=False, compare=False, default=None)
    classes: tuple[int, ...] = field(init=False, default=())
    # a loaded model's pipeline, kept as read (bytes, file) until something needs scikit-learn's own object
    _stored: tuple[bytes, str] | None = field(init=False, repr=False, compare=False, default=None)

    def __post_init__(self) -> None:
        from vision.fast_proba import deployed_proba

        if self.fitted is not None:
            self._proba = deployed_proba(self.fitted)
            self.classes = tuple(self.fitted.classes_.tolist())

    @property
    def pipeline(self) -> Any:
        """The fitted scikit-learn pipeline. A model loaded from a file with its deployed arrays predicts from
        those and reads the pipeline (through skops, with its type checks) only when this is first asked."""
        if self.fitted is None and self._stored is not None:
            self.fitted = _load_pipeline(*self._stored)
            self._stored = None
        return self.fitted

    @classmethod
    def train(
        cls,
        images: Sequence[np.ndarray],
        truths_or_labels: Sequence[Any],
        *,
        identify_params: IdentifyParams | Sequence[IdentifyParams],
        feature_params: FeatureParams | None = None,
        test_images: Sequence[np.ndarray] | None = None,
        test_labels: Sequence[Any] | None = None,
        test_identify_params: IdentifyParams | Sequence[IdentifyParams] | None = None,
        names: Sequence[str] = CLASSIFIERS,
        min_confidence: float = 0.9,
        recipe_digest: str | None = None,
        seed: int = 0,
        image_names: Sequence[str] | None = None,
        description: str = "",
        tune: bool = False,
    ) -> OrientationModel:
        """Build the training set, compare ``names`` on held-out images, refit the chosen one on all data
        (:meth:`fit`)."""
        data = build_training_set(
            images, truths_or_labels, identify_params, feature_params or FeatureParams(), names=image_names
        )
        test = None
        if test_images is not None:
            # with the tip/hole ratio learned on the training images
            test = build_training_set(
                test_images, test_labels or (), test_identify_params or identify_params, data.feature_params
            )
        return cls.fit(
            data,
            test,
            identify_params=identify_params if isinstance(identify_params, IdentifyParams) else None,
            names=names,
            min_confidence=min_confidence,
            recipe_digest=recipe_digest,
            seed=seed,
            description=description,
            tune=tune,
        )

    @classmethod
    def fit(
        cls,
        data: TrainingSet,
        test: TrainingSet | None = None,
        *,
        identify_params: IdentifyParams | None,
        names: Sequence[str] = CLASSIFIERS,
        min_confidence: float = 0.9,
        recipe_digest: str | None = None,
        seed: int = 0,
        description: str = "",
        tune: bool = False,
    ) -> OrientationModel:
        """Compare ``names`` on held-out images of a built training set, refit the chosen one on all data.
        ``tune``: the threshold is tuned on the grouped folds (:func:`compare_classifiers`), and the model
        deploys the chosen classifier's; else it is ``min_confidence``."""
        from sklearn.base import clone

        table = compare_classifiers(
            data, test, names=names, seed=seed, min_confidence=min_confidence, tune=tune
        )
        if test is not None:
            all_x, all_y = np.concatenate([data.X, test.X]), np.concatenate([data.y, test.y])
        else:
            all_x, all_y = data.X, data.y
        pipeline = clone(make_classifier(table.chosen, seed)).fit(all_x, all_y)
        training = {**data.description(), "description": description, "refit_on_all_images": True}
        if test is not None:
            training["held_out"] = test.description()
        chosen = table.row(table.chosen)
        training["threshold"] = {
            "tuned_on_folds": chosen.threshold_tuned,
            "value": chosen.min_confidence,
            "per_fold": list(chosen.fold_thresholds),
        }
        return cls(
            pipeline,
            table.chosen,
            data.feature_params,
            identify_params,
            chosen.min_confidence,
            recipe_digest,
            training,
            table,
            _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        )

    # --------------------------------------------------------------------------------- prediction

    def predict_features(
        self, X: np.ndarray, min_confidence: float | None = None, *, scaled_by: Sequence[str] | None = None
    ) -> tuple[OrientationResult, ...]:
        """One result per row of ``X``; ``scaled_by`` (per row) is recorded on the measured ones."""
        thr = self.min_confidence if min_confidence is None else float(min_confidence)
        X = np.asarray(X, np.float32)
        out: list[OrientationResult] = [OrientationResult(UNKNOWN, 0.0)] * len(X)
        ok = np.isfinite(X).all(axis=1) if len(X) else np.zeros(0, bool)
        if ok.any():
            # One predict_proba call for the whole frame; the per-washer part is only building results.
            if self.fitted is not None and self._proba == self.fitted.predict_proba:
                import sklearn

                # The rows are all finite (``ok``): scikit-learn's own finiteness scan of X is skipped.
                with sklearn.config_context(assume_finite=True):
                    proba = self._proba(X[ok])
            else:  # the deployed arrays: no scikit-learn involved
                proba = self._proba(X[ok])
            classes = list(self.classes)
            p1 = proba[:, classes.index(1)] if 1 in classes else np.zeros(len(proba))
            lab = (p1 >= 0.5).astype(int)
            score = np.where(lab == 1, p1, 1.0 - p1)
            names = np.where(score >= thr, np.where(lab == 1, LABELS[1], LABELS[0]), UNKNOWN)
            idx = np.flatnonzero(ok).tolist()
            # a score of 0 reads as "not measured" (scaled_by ""), as before the grid scale was recorded
            rows = (
                (name, sc, scaled_by[i] if scaled_by is not None and sc > 0 else "")
                for i, name, sc in zip(idx, names.tolist(), score.tolist(), strict=True)
            )
            for i, res in zip(idx, _results(rows), strict=True):
                out[i] = res
        return tuple(out)

    def predict(
        self,
        image: np.ndarray,
        identification: Identification,
        min_confidence: float | None = None,
        *,
        stages: Stages | None = None,
    ) -> tuple[OrientationResult, ...]:
        """One result per washer of ``identification`` (same order). Washers that cannot be measured are
        "unknown" with score 0. ``stages`` collects the time of the polar features and of the prediction."""
        ws = identification.washers
        if stages is not None:
            stages.start()
        if not ws:
            return ()
        if tuple(image.shape[:2]) != tuple(identification.image_shape):
            raise VisionInputError(
                f"predict: image is {image.shape[1]}x{image.shape[0]} but the identification was made on "
                f"{identification.image_shape[1]}x{identification.image_shape[0]}"
            )
        radii, from_hole = feature_radii(
            np.array([w.radius_px for w in ws]), np.array([w.hole_radius_px for w in ws]), self.feature_params
        )
        X, _ = polar_features(image, np.array([(w.x_px, w.y_px) for w in ws]), radii, self.feature_params)
        if stages is not None:
            stages.lap("polar")
        res = self.predict_features(
            X, min_confidence, scaled_by=["hole" if h else "tip" for h in from_hole.tolist()]
        )
        if stages is not None:
            stages.lap("predict")
        return res

    # -------------------------------------------------------------------------------- persistence

    def metadata(self) -> dict:
        return {
            "format": MODEL_FORMAT,
            "classifier": self.classifier,
            "feature_params": self.feature_params.to_dict(),
            "feature_set": describe(self.feature_params),
            "normalisation": NORMALISATION,
            "polar_params": {
                "n_angles": self.feature_params.n_angles,
                "n_pixels": self.feature_params.n_pixels,
                "l_ignored_frac": self.feature_params.l_ignored_frac,
            },
            "identify_params": _identify_dict(self.identify_params),
            "min_confidence": self.min_confidence,
            "recipe_digest": self.recipe_digest,
            "training": self.training,
            "comparison": self.comparison.to_dict() if self.comparison else None,
            "versions": _versions(),
            "created": self.created or _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        }

    def save(self, path: str | os.PathLike) -> Path:
        """Write the model file atomically (temp + rename): a zip of ``metadata.json`` and the pipeline in
        skops format (``pipeline.skops``). Returns the path; :func:`file_sha256` of it is the digest a cell
        config pins (``model.sha256``)."""
        import skops.io as sio

        from vision.fast_proba import deployed_form

        p = Path(path)
        pipeline = sio.dumps(self.pipeline)
        meta = self.metadata()
        meta["pipeline_sha256"] = hashlib.sha256(pipeline).hexdigest()
        form = deployed_form(self.pipeline)
        members = _deployed_members(form) if form is not None else {}
        if form is not None:
            meta["deployed"] = {
                "kind": form.kind,
                "classes": list(form.classes),
                "sha256": _members_sha(members),
            }
        buf = io.BytesIO()
        with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as zf:
            # Fixed member timestamps: the same model gives the same bytes, so the same digest.
            for name, data in (
                (_META_MEMBER, (json.dumps(meta, indent=2, sort_keys=True) + "\n").encode()),
                (_PIPELINE_MEMBER, pipeline),
                *sorted(members.items()),
            ):
                zf.writestr(zipfile.ZipInfo(name, date_time=(1980, 1, 1, 0, 0, 0)), data)
        _write_atomic(p, buf.getvalue())
        return p

    @classmethod
    def load(
        cls,
        path: str | os.PathLike,
        expect_recipe_digest: str | None = None,
        expect_features: FeatureParams | None = None,
        expect_sha256: str | None = None,
    ) -> OrientationModel:
        """Load a saved model; refuse (``ModelMismatchError`` naming the field) one that does not match.

        Nothing is unpickled: the pipeline is rebuilt by skops from the scikit-learn, numpy and scipy types
        it trusts by default plus :data:`TRUSTED_TYPES`; a file naming any other type is refused. With
        ``expect_sha256`` (the digest pinned in the cell config) the file's digest is checked first."""
        p = Path(path)
        if not p.is_file():
            raise VisionInputError(f"{p}: no such model file")
        raw = p.read_bytes()
        if expect_sha256 is not None:
            got = hashlib.sha256(raw).hexdigest()
            if got != expect_sha256.lower():
                raise ModelMismatchError(
                    f"{p}: sha256 {got} does not match the pinned {expect_sha256} (another or a changed file)"
                )
        meta, pipeline_bytes, deployed = read_model_file(raw, str(p))
        check_metadata(
            meta, where=str(p), expect_recipe_digest=expect_recipe_digest, expect_features=expect_features
        )
        if hashlib.sha256(pipeline_bytes).hexdigest() != meta.get("pipeline_sha256"):
            raise ModelMismatchError(
                f"{p}: pipeline_sha256 does not match its metadata (file changed or truncated)"
            )
        proba = _deployed_proba(meta, deployed, str(p))
        ident = meta.get("identify_params")
        model = cls(
            None if proba is not None else _load_pipeline(pipeline_bytes, str(p)),
            meta["classifier"],
            FeatureParams.from_dict(meta["feature_params"]),
            IdentifyParams(**_identify_from_dict(ident)) if ident else None,
            float(meta.get("min_confidence", 0.9)),
            meta.get("recipe_digest"),
            meta.get("training", {}),
            comparison_from_dict(meta.get("comparison")),
            meta.get("created", ""),
        )
        if proba is not None:
            model._proba, model.classes = proba, tuple(meta["deployed"]["classes"])
            model._stored = (pipeline_bytes, str(p))
        return model


def _deployed_members(form) -> dict[str, bytes]:
    """The model file's members of a :class:`vision.fast_proba.DeployedForm`: one ``.npy`` an array."""
    out = {}
    for name, a in form.arrays.items():
        b = io.BytesIO()
        np.lib.format.write_array(b, np.asarray(a), allow_pickle=False)
        out[f"{_DEPLOYED_DIR}{name}.npy"] = b.getvalue()
    return out


def _members_sha(members: dict[str, bytes]) -> str:
    h = hashlib.sha256()
    for name in sorted(members):
        h.update(name.encode() + b"\0" + hashlib.sha256(members[name]).digest())
    return h.hexdigest()


def _deployed_proba(meta: dict, members: dict[str, bytes], where: str):
    """The predict_proba of a model file's deployed arrays, or None for a file without them (it predicts
    through its pipeline); ``ModelMismatchError`` for arrays that do not match their metadata."""
    from vision.fast_proba import DeployedForm, form_proba

    info = meta.get("deployed")
    if info is None:
        if members:
            raise ModelMismatchError(f"{where}: deployed arrays without their metadata")
        return None
    if not isinstance(info, dict) or _members_sha(members) != info.get("sha256"):
        raise ModelMismatchError(
            f"{where}: deployed arrays do not match their metadata (file changed or truncated)"
        )
    try:
        arrays = {
            name[len(_DEPLOYED_DIR) : -len(".npy")]: np.lib.format.read_array(
                io.BytesIO(data), allow_pickle=False
            )
            for name, data in members.items()
        }
        return form_proba(DeployedForm(str(info.get("kind")), tuple(info["classes"]), arrays))
    except (KeyError, TypeError, ValueError) as exc:
        raise ModelMismatchError(f"{where}: deployed arrays unreadable ({exc})") from None


#: Types a model file may name beyond skops' defaults (scikit-learn estimators, numpy, scipy, builtins):
#: the private helpers of the calibrated classifiers and the fitted tree structure. A fixed list in code, never
#: taken from the file.
TRUSTED_TYPES = (
    "sklearn.calibration._CalibratedClassifier",
    "sklearn.calibration._SigmoidCalibration",
    "sklearn.tree._tree.Tree",
)
_META_MEMBER = "metadata.json"
_PIPELINE_MEMBER = "pipeline.skops"
#: the deployed arrays (vision.fast_proba.DeployedForm), one .npy a name: read with allow_pickle=False
_DEPLOYED_DIR = "deployed/"


def file_sha256(path: str | os.PathLike) -> str:
    """sha256 hex of a model file: what ``model.sha256`` in a cell config pins (same as ``sha256sum``)."""
    return _sha256(Path(path))


def read_model_file(raw: bytes, where: str) -> tuple[dict, bytes, dict[str, bytes]]:
    """(metadata, pipeline bytes, deployed array members) of a model file's content; ``ModelMismatchError``
    for anything else (a joblib pickle of an older version included: those are never loaded)."""
    try:
        with zipfile.ZipFile(io.BytesIO(raw)) as zf:
            names = set(zf.namelist())
            if not {_META_MEMBER, _PIPELINE_MEMBER} <= names:
                raise ModelMismatchError(
                    f"{where}: not an orientation model file (needs {_META_MEMBER} and {_PIPELINE_MEMBER})"
                )
            meta_text = zf.read(_META_MEMBER)
            pipeline = zf.read(_PIPELINE_MEMBER)
            deployed = {n: zf.read(n) for n in names if n.startswith(_DEPLOYED_DIR)}
    except (zipfile.BadZipFile, zipfile.LargeZipFile, EOFError):
        raise ModelMismatchError(
            f"{where}: not an orientation model file (pickled models are not loaded: retrain with "
            "`cell vision train`)"
        ) from None
    try:
        meta = json.loads(meta_text)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ModelMismatchError(f"{where}: unreadable model metadata ({exc})") from None
    if not isinstance(meta, dict):
        raise ModelMismatchError(f"{where}: model metadata is not a JSON object")
    return meta, pipeline, deployed


def read_metadata(path: str | os.PathLike) -> dict:
    """The metadata of a saved model (nothing else is read)."""
    p = Path(path)
    if not p.is_file():
        raise VisionInputError(f"{p}: no such model file")
    return read_model_file(p.read_bytes(), str(p))[0]


def _load_pipeline(data: bytes, where: str):
    import skops.io as sio

    try:
        untrusted = sio.get_untrusted_types(data=data)
    except Exception as exc:  # noqa: BLE001 - any parse failure is a bad file, named as such
        raise ModelMismatchError(f"{where}: pipeline unreadable ({exc})") from None
    refused = sorted(set(untrusted) - set(TRUSTED_TYPES))
    if refused:
        raise ModelMismatchError(f"{where}: pipeline names untrusted types: {', '.join(refused)}")
    try:
        return sio.loads(data, trusted=list(untrusted))
    except Exception as exc:  # noqa: BLE001
        raise ModelMismatchError(f"{where}: pipeline unreadable ({exc})") from None


def check_metadata(
    meta: dict,
    *,
    where: str,
    expect_recipe_digest: str | None = None,
    expect_features: FeatureParams | None = None,
) -> None:
    """Raise ``ModelMismatchError`` naming the first field that does not match."""
    if meta.get("format") != MODEL_FORMAT:
        raise ModelMismatchError(f"{where}: format = {meta.get('format')!r}, expected {MODEL_FORMAT}")
    for key in ("classifier", "feature_params", "versions", "pipeline_sha256"):
        if key not in meta:
            raise ModelMismatchError(f"{where}: metadata has no {key!r}")
    try:
        saved_fp = FeatureParams.from_dict(meta["feature_params"])
    except (TypeError, VisionInputError) as exc:
        raise ModelMismatchError(f"{where}: feature_params invalid ({exc})") from None
    if expect_features is not None and saved_fp != expect_features:
        diff = [
            k
            for k in FeatureParams.__dataclass_fields__
            if getattr(saved_fp, k) != getattr(expect_features, k)
        ]
        raise ModelMismatchError(
            f"{where}: feature_params.{diff[0]} = {getattr(saved_fp, diff[0])!r} in the model, "
            f"{getattr(expect_features, diff[0])!r} expected"
        )
    if expect_recipe_digest is not None and meta.get("recipe_digest") != expect_recipe_digest:
        raise ModelMismatchError(
            f"{where}: recipe_digest = {meta.get('recipe_digest')!r} in the model, {expect_recipe_digest!r} expected "
            "(train a model for this recipe)"
        )
    now = _versions()
    for lib, v in meta["versions"].items():
        if lib in now and _major_minor(str(v)) != _major_minor(now[lib]):
            raise ModelMismatchError(
                f"{where}: versions.{lib} = {v} in the model, {now[lib]} installed (major.minor differ; retrain)"
            )


def _identify_dict(p: IdentifyParams | None) -> dict | None:
    if p is None:
        return None
    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in p.__dict__.items()}


def _identify_from_dict(d: dict) -> dict:
    known = {k: d[k] for k in IdentifyParams.__dataclass_fields__ if k in d}
    if "size_px" in known:
        known["size_px"] = tuple(known["size_px"])
    return known


def classify_frame(
    image: np.ndarray, identify_params: IdentifyParams, model: OrientationModel | None
) -> tuple[Identification, tuple[OrientationResult, ...]]:
    """Identify, then classify every washer (all "unknown" without a model)."""
    ident = identify(image, identify_params)
    if model is None:
        return ident, tuple(OrientationResult(UNKNOWN, 0.0) for _ in ident.washers)
    return ident, model.predict(image, ident)
