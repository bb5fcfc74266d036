"""The decision table's checks at their boundaries and the exact errors they give: which field, which value,
which words. A check moved by one, or a message that names the wrong field, fails here."""

from __future__ import annotations

import pytest
from pydantic import ValidationError
from pydantic_core import PydanticCustomError

from cell.core.strategy import Action, FeederCounts, FeederStrategy, StrategyRow, check_table

PARAMS = {a: (2, 5) for a in Action if a is not Action.PICK}


def row(when=None, then="flip", **kw) -> StrategyRow:
    return StrategyRow(when=when or {}, then=then, **kw)


@pytest.mark.parametrize(
    ("counts", "message"),
    [
        (
            dict(correct=1, incorrect=1, unknown=1, total=2),
            "FeederCounts.total = 2: must be >= correct + incorrect + unknown (3)",
        ),
        (dict(correct=2, incorrect=1, unknown=1, total=3), "(4)"),
        (
            dict(clusters=2, piled=3, total=9),
            "FeederCounts.piled = 3: must be >= 2 per cluster (2 clusters), and 0 without clusters",
        ),
        (dict(piled=1, total=1), "FeederCounts.piled = 1: must be >= 2 per cluster (0 clusters)"),
        (dict(clusters=1, piled=5, total=4), "FeederCounts.total = 4: must be >= piled (5)"),
        (
            dict(pickable_correct=2, correct=1, total=1),
            "FeederCounts.pickable_correct = 2: must be <= correct (1)",
        ),
        (dict(total=-1), "FeederCounts.total = -1: must be an integer >= 0"),
        (dict(total=True), "FeederCounts.total = True: must be an integer >= 0"),
    ],
)
def test_bad_counts_are_refused_with_the_field_and_numbers(counts, message):
    with pytest.raises(ValueError) as info:
        FeederCounts(**counts)
    assert message in str(info.value)


@pytest.mark.parametrize(
    "counts",
    [
        dict(correct=1, incorrect=1, unknown=1, total=3),  # exactly the sum
        dict(clusters=2, piled=4, total=4),  # exactly 2 per cluster
        dict(clusters=1, piled=2, total=2),
        dict(pickable_correct=1, correct=1, total=1),
    ],
)
def test_counts_on_the_boundary_are_accepted(counts):
    assert FeederCounts(**counts).total == counts["total"]


@pytest.mark.parametrize(
    ("when", "message"),
    [
        ({"total": -1}, "condition must be >= 0"),
        ({"total": 1.5}, "condition must be a count or a string like '>=1', '<3', '==0'"),
        ({"total": "about 3"}, "condition must be '<op><count>' with op one of == != >= <= > < (e.g. '>=1')"),
    ],
)
def test_bad_conditions_are_condition_errors(when, message):
    with pytest.raises(ValidationError) as info:
        row(when)
    (err,) = info.value.errors()
    assert (err["type"], err["msg"], err["loc"]) == ("condition", message, ("when", "total"))


def test_row_text_joins_conditions_with_and():
    r = row({"total": ">3", "correct": 0}, "feed-forward", reps=4)
    assert r.text() == "total > 3 and correct == 0 -> feed-forward reps=4"
    assert row().text() == "otherwise -> flip"


def _table_error(rows) -> tuple[str, object, str]:
    with pytest.raises(PydanticCustomError) as info:
        check_table(rows)
    ctx = info.value.context
    return ctx["field"], ctx["value"], ctx["message"]


def test_table_errors_name_the_row_and_its_value():
    assert _table_error([]) == ("strategy", [], "needs at least the default row (empty 'when')")
    assert _table_error([row({"total": 0}), row(), row({"correct": 1}), row()]) == (
        "strategy.1.when",
        {},
        "an unconditional row makes rows 2.. unreachable; only the last row may have empty 'when'",
    )
    assert _table_error([row({"total": 0})]) == (
        "strategy.0.when",
        {"total": "==0"},
        "the last row must be the default (empty 'when') so every image has a decision",
    )


def test_strategy_refuses_a_bad_table_naming_field_and_value():
    with pytest.raises(ValueError) as info:
        FeederStrategy([row({"total": 0})], PARAMS)
    assert str(info.value) == (
        "strategy.0.when = {'total': '==0'}: the last row must be the default (empty 'when') so every image "
        "has a decision"
    )
    missing = {a: p for a, p in PARAMS.items() if a not in (Action.PURGE, Action.FLIP)}
    with pytest.raises(ValueError) as info:
        FeederStrategy([row()], missing)
    assert str(info.value) == "no reps/speed for flip, purge"


def test_format_table_numbers_the_rows():
    s = FeederStrategy([row({"total": 0}, "dispense"), row()], PARAMS)
    assert s.format_table().splitlines() == [
        " #  rule",
        " 0  total == 0 -> dispense",
        " 1  otherwise -> flip",
    ]
