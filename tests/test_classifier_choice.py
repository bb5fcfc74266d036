"""The classifier choice and the threshold tuned on grouped folds, on in-process data: a classifier that
separates the washers but whose probabilities are timid (or bold) keeps its separation, each fold is
scored at a threshold its own images never tuned, and a classifier that fails the gate is never chosen or
marked so."""

from __future__ import annotations

import numpy as np
import pytest

from vision.choice import CLEARLY_BETTER_F, FASTER_RATIO, RULE, decide
from vision.errors import VisionInputError
from vision.features import FeatureParams
from vision.orientation import (
    ComparisonRow,
    ComparisonTable,
    TrainingSet,
    _counts,
    choose,
    compare_classifiers,
    fold_summary,
    pick_outcome,
    tune_threshold,
)


def _separable_but_timid(n_images: int = 8, per_image: int = 40, seed: int = 0) -> TrainingSet:
    """Two features, (cue, 1 - cue), the cue 0.6 +- 0.04 for a correct washer and 0.4 +- 0.04 for an
    incorrect one: any threshold between separates them, but MultinomialNB's probabilities stay near 0.6."""
    rng = np.random.default_rng(seed)
    xs, ys, gs = [], [], []
    for img in range(n_images):
        lab = rng.integers(0, 2, per_image)
        cue = 0.5 + rng.uniform(-0.04, 0.04, per_image) + np.where(lab == 1, 0.1, -0.1)
        xs.append(np.column_stack([cue, 1 - cue]))
        ys.append(lab)
        gs.append(np.full(per_image, img))
    names = tuple(f"image{i}" for i in range(n_images))
    return TrainingSet(np.concatenate(xs), np.concatenate(ys), np.concatenate(gs), names, FeatureParams())


def test_timid_classifier_fails_at_a_fixed_threshold_and_qualifies_tuned():
    data = _separable_but_timid()
    fixed = compare_classifiers(data, names=("MultinomialNB",), min_confidence=0.9)
    row = fixed.row("MultinomialNB")
    assert row.f == 1.0  # the plain predictions separate every held-out washer
    assert not fixed.qualified and row.worst_unknown_frac == 1.0  # lost to its probabilities
    tuned = compare_classifiers(data, names=("MultinomialNB",), min_confidence=0.9, tune=True)
    row = tuned.row("MultinomialNB")
    assert tuned.qualified and tuned.chosen == "MultinomialNB", tuned.format_table()
    assert row.threshold_tuned and row.min_confidence < 0.9
    assert row.worst_fp_picked == 0 and row.worst_f_picked == 1.0 and row.worst_unknown_frac == 0.0
    assert len(row.fold_thresholds) == tuned.cv_folds == 4
    assert "<- chosen" in tuned.format_table()


def test_each_fold_is_scored_at_a_threshold_tuned_on_the_other_folds():
    # Fold 0's scores alone would call for a strict threshold (a bold wrong answer at 0.9), the others a
    # lenient one: fold 0 is scored at the others' choice, so its false pick is counted, not tuned away.
    y = np.array([1, 1, 0, 0, 1, 1, 0, 0, 1, 1, 0, 0])
    p1 = np.array([0.99, 0.97, 0.9, 0.1, 0.7, 0.8, 0.2, 0.3, 0.75, 0.9, 0.1, 0.35])
    parts = [np.arange(0, 4), np.arange(4, 8), np.arange(8, 12)]
    assert tune_threshold(y, p1, parts[1:]) == 0.65  # highest threshold keeping every correct one picked
    assert pick_outcome(y[parts[0]], p1[parts[0]], 0.65)[0] == 1  # held out: the false pick shows
    assert tune_threshold(y, p1, parts) > 0.9  # all folds: no false pick weighs more than any F


def test_bold_classifier_gets_a_strict_threshold():
    y = np.array([1] * 10 + [0] * 10)
    p1 = np.concatenate([np.full(10, 0.995), np.full(9, 0.05), [0.92]])  # one wrong answer at 0.92
    thr = tune_threshold(y, p1, [np.arange(20)])
    fp, f, unk = pick_outcome(y, p1, thr)
    assert thr > 0.92 and fp == 0 and f == 1.0 and unk == 0.05


def _row(name, worst_fp, worst_f, unk=0.0, f=None, ms=float("nan")):
    f = worst_f if f is None else f
    return ComparisonRow(
        name, 100, 100, 0, 0, 1.0, 1.0, f, f, 0.0, 0.1, 1.0, 0.8, worst_fp, f, 0, worst_fp, worst_f, unk, 4,
        frame_ms=ms,
    )  # fmt: skip


def _table(rows):
    rows = tuple(rows)
    return ComparisonTable(rows, choose(rows), 200, 200, 8, 8, "test features", 4)


def test_a_qualifying_classifier_beats_one_that_ranks_higher_but_fails():
    # b has the higher worst-fold F but leaves 12 % unknown (gate: 10 %); a qualifies.
    rows = [_row("b", 0, 0.99, unk=0.12), _row("a", 0, 0.96, unk=0.05)]
    assert choose(rows) == "a"
    table = _table(rows)
    assert table.verdict("a").startswith("chosen")
    assert table.verdict("b") == "not chosen: 12 % unknown > 10 %"


def test_a_failing_classifier_is_never_marked_chosen():
    rows = [_row("SVC", 0, 0.05, unk=0.72), _row("MultinomialNB", 2, 0.0, unk=1.0), _row("KNN", 1, 0.97)]
    table = _table(rows)
    assert not table.qualified and table.chosen == "SVC"  # the closest by the rule: no false pick
    text = table.format_table()
    assert "<- chosen" not in text and "no classifier qualifies: nothing is chosen" in text
    lines = {line.split()[0]: line for line in text.splitlines()[3:6]}
    assert lines["SVC"].endswith("not saved: ranked first, but F 0.050 < 0.95; 72 % unknown > 10 %")
    assert lines["KNN"].endswith("not chosen: 1 false pick")
    assert "not chosen: 2 false picks; F 0.000 < 0.95; 100 % unknown > 10 %" in lines["MultinomialNB"]
    d = table.to_dict()
    assert d["chosen"] is None and d["closest"] == "SVC" and d["gate"]["failures"]
    assert [r["verdict"] for r in d["rows"]] == [table.verdict(r.name) for r in rows]


def test_every_not_chosen_qualifier_says_which_criterion_lost():
    rows = [
        _row("best", 0, 0.99, unk=0.01, f=0.995),
        _row("lower_f", 0, 0.97),
        _row("more_unknown", 0, 0.99, unk=0.05),
        _row("lower_pooled", 0, 0.99, unk=0.01, f=0.99),
        _row("tie", 0, 0.99, unk=0.01, f=0.995),
    ]
    table = _table(rows)
    assert table.chosen == "best"
    assert "worst-fold F 0.970 < 0.990 of best" in table.verdict("lower_f")
    assert "5.0 % unknown > 1.0 % of best" in table.verdict("more_unknown")
    assert "pooled F 0.990 < 0.995 of best" in table.verdict("lower_pooled")
    assert "comes first in the list" in table.verdict("tie")


def test_the_worst_fold_is_taken_criterion_by_criterion():
    # fold 1 has the false pick, fold 2 the lowest F, fold 0 the most unknowns: each is the worst of its own
    assert fold_summary([0, 2, 1], [0.99, 0.97, 0.9], [0.2, 0.0, 0.05]) == pytest.approx(
        (2, 0.9, 0.2, np.mean([0.99, 0.97, 0.9]), np.std([0.99, 0.97, 0.9]))
    )
    worst_fp, worst_f, worst_unk, mean_f, std_f = fold_summary([0], [], [1.0])  # no correct washer held out
    assert (worst_fp, worst_f, worst_unk) == (0, 0.0, 1.0) and np.isnan(mean_f) and np.isnan(std_f)
    assert fold_summary([3, 3], [0.5, 0.5], [0.1, 0.1])[4] == 0.0


@pytest.mark.parametrize(
    "worst, failures",
    [
        (dict(fp=0, f=0.95, unk=0.10), []),  # each bound is inclusive
        (dict(fp=1, f=1.0, unk=0.0), ["worst fold has 1 false pick (must be 0)"]),
        (dict(fp=3, f=1.0, unk=0.0), ["worst fold has 3 false picks (must be 0)"]),
        (dict(fp=0, f=0.949, unk=0.0), ["worst-fold F 0.949 < 0.95 (unknowns count as misses)"]),
        (dict(fp=0, f=float("nan"), unk=0.0), ["worst-fold F nan < 0.95 (unknowns count as misses)"]),
        (dict(fp=0, f=1.0, unk=0.101), ["worst fold leaves 10.1 % unknown (max 10 %)"]),
        (dict(fp=0, f=1.0, unk=0.0, folds=0), ["no held-out fold could be scored"]),
    ],
)
def test_the_gate_names_each_criterion_a_worst_fold_fails(worst, failures):
    row = ComparisonRow(
        "c", 10, 10, 0, 0, 1.0, 1.0, 1.0, 1.0, 0.0, 0.1, 1.0,
        worst_fp_picked=worst["fp"], worst_f_picked=worst["f"], worst_unknown_frac=worst["unk"],
        n_folds=worst.get("folds", 4),
    )  # fmt: skip
    assert row.gate_failures() == failures and row.qualifies is (not failures)
    short = [s for s, _ in row.gate_checks()]
    assert len(short) == len(failures)
    if worst["fp"] > 1:
        assert short == [f"{worst['fp']} false picks"]


def test_pick_outcome_counts_false_picks_f_and_unknowns_at_the_threshold():
    y = np.array([1, 1, 1, 0, 0, 0])
    p1 = np.array([0.95, 0.8, 0.6, 0.7, 0.3, 0.05])
    # at 0.75: sure are 0.95, 0.8 (picked, correct), 0.05 (left: incorrect); unknown 0.6, 0.7, 0.3
    fp, f, unk = pick_outcome(y, p1, 0.75)
    assert fp == 0 and unk == 0.5 and f == pytest.approx(2 * 1.0 * (2 / 3) / (1.0 + 2 / 3))
    fp, f, unk = pick_outcome(y, p1, 0.7)  # 0.7 reaches the threshold: a false pick
    assert fp == 1 and unk == pytest.approx(1 / 6)  # only 0.6 stays unknown
    assert pick_outcome(y, p1, 0.5) == (1, pytest.approx(2 * 0.75 * 1.0 / 1.75), 0.0)
    assert pick_outcome(np.array([0, 0]), np.array([0.9, 0.1]), 0.5) == (
        1,
        None,
        0.0,
    )  # no F without a correct
    assert pick_outcome(np.array([], int), np.array([]), 0.5) == (0, None, 0.0)
    assert pick_outcome(np.array([1]), np.array([0.4]), 0.5) == (0, 0.0, 0.0)  # a sure miss: F 0


def test_the_threshold_ranks_false_picks_then_f_then_unknowns_then_the_higher_threshold():
    y = np.array([1, 1, 0, 0])
    parts = [np.arange(4)]
    # every threshold of the grid separates these: the highest wins the tie
    assert tune_threshold(y, np.array([0.999, 0.995, 0.001, 0.005]), parts) == 0.99
    # a wrong answer at 0.72 and a correct one at 0.8: 0.75 and 0.8 take the right one and skip the wrong
    assert tune_threshold(y, np.array([0.8, 0.99, 0.72, 0.0]), parts, grid=(0.5, 0.75, 0.8, 0.9)) == 0.8
    # the worst part decides, not the pooled rows: part 1's unknown at 0.9 costs its F
    y2 = np.array([1, 0, 1, 0])
    p2 = np.array([0.99, 0.01, 0.85, 0.01])
    assert tune_threshold(y2, p2, [np.arange(2), np.arange(2, 4)], grid=(0.6, 0.8, 0.9)) == 0.8
    # fewer unknowns break an F tie: at 0.9 the incorrect washer at 0.15 is unknown, at 0.8 it is sure
    y3 = np.array([1, 0, 0])
    p3 = np.array([0.99, 0.15, 0.01])
    assert tune_threshold(y3, p3, [np.arange(3)], grid=(0.8, 0.9)) == 0.8
    # a part without a correct washer has no F: the other part's F decides
    assert tune_threshold(y2, p2, [np.array([1, 3]), np.arange(3)], grid=(0.8, 0.9)) == 0.8


def test_the_worst_f_decides_where_the_unknowns_tie_and_parts_without_a_correct_washer_have_none():
    # part A loses a correct washer to "unknown" at 0.9; part B leaves half unknown at both thresholds
    y = np.array([1, 1, 1, 1, 0, 0])
    p1 = np.array([0.99, 0.99, 0.99, 0.85, 0.01, 0.5])
    parts = [np.arange(4), np.arange(4, 6)]
    assert tune_threshold(y, p1, parts, grid=(0.8, 0.9)) == 0.8
    # no correct washer anywhere: no F to rank, the fewest unknowns decide, then the higher threshold
    assert tune_threshold(np.array([0, 0]), np.array([0.1, 0.3]), [np.arange(2)]) == 0.7


def test_counts_take_an_unknown_as_a_miss_for_a_correct_washer_and_nothing_for_an_incorrect_one():
    y_true = np.array([1, 1, 1, 0, 0, 0, 0])
    y_pred = np.array([1, 0, -1, 1, 0, -1, 0])
    tp, tn, fp, fn, prec, rec, f = _counts(y_true, y_pred)
    assert (tp, tn, fp, fn) == (1, 3, 1, 2)
    assert (prec, rec) == (0.5, 1 / 3) and f == pytest.approx(0.4)
    assert _counts(np.array([0, 0]), np.array([0, -1])) == (0, 2, 0, 0, 0.0, 0.0, 0.0)


def test_one_scored_fold_is_enough_and_none_is_named():
    def row(folds):
        return ComparisonRow(
            "c", 10, 10, 0, 0, 1.0, 1.0, 1.0, 1.0, 0.0, 0.1, 1.0, worst_f_picked=1.0, n_folds=folds
        )

    assert row(1).qualifies  # a separate test set is one fold
    assert row(0).gate_checks() == [("no fold scored", "no held-out fold could be scored")]
    with pytest.raises(VisionInputError, match="^choose: no classifiers were compared$"):
        choose([])


def test_the_faster_of_two_as_good_classifiers_is_chosen():
    # the forest's worst-fold F is 0.005 below the KNN's (within CLEARLY_BETTER_F): as good, and far faster
    rows = [_row("RF", 0, 0.990, ms=0.3), _row("KNN", 0, 0.995, ms=80.0)]
    steps = decide(rows)
    assert steps.best == "KNN" and steps.as_good == ("KNN", "RF") and steps.fastest == "RF"
    assert steps.quick == ("RF",) and steps.chosen == "RF" == choose(rows)
    table = _table(rows)
    assert (
        table.verdict("RF")
        == "chosen: qualifies, as good as KNN and 266.7x (80.000 vs 0.300 ms/frame) faster"
    )
    assert table.verdict("KNN") == "not chosen: as good, but 266.7x (80.000 vs 0.300 ms/frame) slower than RF"


def test_a_clearly_better_classifier_is_chosen_however_slow():
    rows = [_row("fast", 0, 0.96, ms=0.1), _row("slow", 0, 0.96 + 2 * CLEARLY_BETTER_F, ms=90.0)]
    assert choose(rows) == "slow"
    table = _table(rows)
    assert (
        table.verdict("fast")
        == "not chosen: qualifies, but worst-fold F 0.960 < 0.980 of slow (clearly worse)"
    )
    text = table.format_table()
    assert "warning: slow predicts a 120-washer frame in 90.000 ms, over the 1 ms budget" in text


def test_times_within_the_ratio_leave_the_choice_to_the_scores():
    # 0.5 ms is within FASTER_RATIO of 0.3 ms: a timing's noise does not turn the choice, the scores do
    assert FASTER_RATIO * 0.3 >= 0.5
    rows = [_row("quick", 0, 0.985, ms=0.3), _row("better", 0, 0.99, ms=0.5)]
    assert choose(rows) == "better"
    assert _table(rows).verdict("quick") == "not chosen: qualifies, but worst-fold F 0.985 < 0.990 of better"
    # untimed rows: the time never decides
    assert choose([_row("a", 0, 0.985), _row("b", 0, 0.99)]) == "b"
    assert choose([_row("a", 0, 0.985, ms=0.1), _row("b", 0, 0.99)]) == "b"


def test_speed_never_lets_a_failing_classifier_in():
    rows = [_row("fast", 1, 0.99, ms=0.01), _row("slow", 0, 0.97, ms=50.0)]
    assert choose(rows) == "slow"
    steps = decide([_row("fast", 1, 0.99, ms=0.01), _row("also", 0, 0.5, ms=0.02)])
    assert not steps.qualified and steps.as_good == () and steps.chosen == "also"  # closest: no false pick


def test_the_table_prints_the_rule_and_each_frame_time():
    text = _table([_row("RF", 0, 0.990, ms=0.3), _row("KNN", 0, 0.995, ms=80.0)]).format_table()
    lines = text.splitlines()
    assert "ms/frame" in lines[2] and RULE in lines
    assert "   0.300  <- chosen" in lines[3] and "  80.000  not chosen: as good" in lines[4]


def test_counts_and_picks_at_their_edges():
    assert _counts(np.array([1, 1]), np.array([1, 0]))[4:6] == (1.0, 0.5)  # one hit, one miss: recall 0.5
    # a washer at exactly 0.5 is "correct" to the deployed model (predict_features): at 0.5 it is picked
    assert pick_outcome(np.array([0]), np.array([0.5]), 0.5) == (1, None, 0.0)
