"""Feeder decision table: every default row, overrides, conditions, and refusal of bad rows."""

from __future__ import annotations

import pytest
from pydantic import ValidationError

from adapters.protocols import FeederAction
from cell.core.strategy import (
    DEFAULT_TABLE,
    Action,
    Decision,
    FeederCounts,
    FeederStrategy,
    StrategyRow,
    condition_holds,
)
from cell.recipe import list_recipes, load_recipe

PARAMS = {a: (i + 1, 10 - i) for i, a in enumerate(a for a in Action if a is not Action.PICK)}


def _strategy(rows=DEFAULT_TABLE) -> FeederStrategy:
    return FeederStrategy([StrategyRow.model_validate(r) for r in rows], PARAMS)


# counts -> (action, row index) for the default table; one case per row, plus edge cases
DEFAULT_CASES = [
    (FeederCounts(pickable_correct=1, correct=3, incorrect=2, total=5), Action.PICK, 0),
    (FeederCounts(pickable_correct=2, correct=2, total=50), Action.PICK, 0),  # pick even when crowded
    (FeederCounts(pickable_correct=1, correct=1, total=9, clusters=2, piled=8), Action.PICK, 0),
    (FeederCounts(total=0, empty_dispenses=1), Action.DISPENSE, 1),
    (FeederCounts(total=0), Action.DISPENSE, 2),
    # two washers that four flips have not separated: bring more rather than flip on to the budget
    (
        FeederCounts(total=2, clusters=1, piled=2, flips_since_pick=4, flips_since_dispense=4),
        Action.DISPENSE,
        3,
    ),
    (FeederCounts(correct=1, incorrect=2, total=3, flips_since_dispense=5), Action.DISPENSE, 3),
    (FeederCounts(correct=5, incorrect=30, unknown=6, total=41), Action.PURGE, 4),
    # a pile the washer list cannot count: total holds its estimated washers, so the purge row sees it
    (FeederCounts(correct=1, incorrect=2, total=43, clusters=1, piled=40), Action.PURGE, 4),
    (FeederCounts(incorrect=1, total=13, clusters=1, piled=12), Action.PURGE, 5),
    (FeederCounts(correct=2, incorrect=3, total=9, clusters=2, piled=5), Action.FLIP, 6),
    (FeederCounts(total=2, clusters=1, piled=2), Action.FLIP, 6),  # nothing but one touching pair
    (FeederCounts(correct=2, incorrect=19, total=21), Action.FEED_BACKWARD, 7),
    (FeederCounts(correct=2, incorrect=18, total=20), Action.FEED_FORWARD, 8),
    (FeederCounts(correct=1, total=1), Action.FEED_FORWARD, 8),
    (FeederCounts(incorrect=4, unknown=1, total=5, flips_since_pick=3), Action.FLIP, 9),
    (FeederCounts(unknown=2, total=2), Action.FLIP, 10),
    (FeederCounts(total=3), Action.FLIP, 11),  # blobs none of which was classified
]


@pytest.mark.parametrize(("counts", "action", "index"), DEFAULT_CASES)
def test_default_table_rows(counts: FeederCounts, action: Action, index: int):
    d = _strategy().decide(counts)
    assert (d.action, d.rule_index) == (action, index)
    assert d.rule_text == StrategyRow.model_validate(DEFAULT_TABLE[index]).text()


def test_every_default_row_is_reachable():
    hit = {_strategy().decide(c).rule_index for c, _, _ in DEFAULT_CASES}
    assert hit == set(range(len(DEFAULT_TABLE)))


def test_reps_and_speed_come_from_recipe_or_row_override():
    s = _strategy()
    pick = s.decide(FeederCounts(pickable_correct=1, correct=1, total=1))
    assert (pick.reps, pick.speed, pick.feeder_action) == (None, None, None)
    flip = s.decide(FeederCounts(incorrect=1, total=1))
    assert (flip.reps, flip.speed) == PARAMS[Action.FLIP]
    assert flip.feeder_action is FeederAction.FLIP
    purge = s.decide(FeederCounts(unknown=45, total=45))
    assert purge.reps == 5 and purge.speed == PARAMS[Action.PURGE][1]
    custom = _strategy(
        [{"when": {"total": ">=0"}, "then": "flip"}, {"when": {}, "then": "dispense", "speed": 9}]
    )
    assert custom.decide(FeederCounts()).rule_index == 0
    assert isinstance(custom.decide(FeederCounts()), Decision)


def test_default_row_override_speed():
    s = _strategy(
        [{"when": {"total": ">99"}, "then": "purge"}, {"when": {}, "then": "dispense", "speed": 9, "reps": 2}]
    )
    d = s.decide(FeederCounts(total=1))
    assert (d.action, d.reps, d.speed, d.rule_index, d.rule_text) == (
        Action.DISPENSE,
        2,
        9,
        1,
        "otherwise -> dispense reps=2 speed=9",
    )


@pytest.mark.parametrize(
    ("cond", "count", "holds"),
    [
        ("==0", 0, True),
        ("==0", 1, False),
        ("!=0", 1, True),
        (">=3", 3, True),
        (">=3", 2, False),
        ("<=3", 3, True),
        ("<=3", 4, False),
        (">40", 41, True),
        (">40", 40, False),
        ("<3", 2, True),
        ("<3", 3, False),
    ],
)
def test_condition_operators(cond: str, count: int, holds: bool):
    assert condition_holds(cond, count) is holds


@pytest.mark.parametrize(
    ("written", "canonical"), [(0, "==0"), ("0", "==0"), ("== 2", "==2"), (" >= 1 ", ">=1")]
)
def test_condition_spellings_are_canonicalised(written, canonical):
    row = StrategyRow.model_validate({"when": {"total": written}, "then": "flip"})
    assert row.when["total"] == canonical


BAD_ROWS = [
    ({"when": {"totl": 1}, "then": "flip"}, "unknown count name"),
    ({"when": {"total": "about 3"}, "then": "flip"}, "<op><count>"),
    ({"when": {"total": "=>3"}, "then": "flip"}, "<op><count>"),
    ({"when": {"total": -1}, "then": "flip"}, "must be >= 0"),
    ({"when": {"total": True}, "then": "flip"}, "must be a count"),
    ({"when": {"total": 1.5}, "then": "flip"}, "must be a count"),
    ({"when": {}, "then": "shake"}, "Input should be"),
    ({"when": {}, "then": "pick", "reps": 2}, "pick takes no reps"),
    ({"when": {}, "then": "flip", "reps": 11}, "<= 10 for flip"),
    ({"when": {}, "then": "flip", "speed": 0}, "greater than or equal"),
    ({"when": {}, "then": "flip", "colour": "red"}, "Extra inputs"),
    ({"when": {}}, "Field required"),
]


@pytest.mark.parametrize(("row", "message"), BAD_ROWS)
def test_bad_rows_refused(row, message):
    with pytest.raises(ValidationError, match=message):
        StrategyRow.model_validate(row)


def test_purge_reps_up_to_127():
    assert StrategyRow.model_validate({"when": {}, "then": "purge", "reps": 127}).reps == 127


@pytest.mark.parametrize(
    ("rows", "message"),
    [
        ([], "at least the default row"),
        ([{"when": {"total": 0}, "then": "dispense"}], "last row must be the default"),
        ([{"when": {}, "then": "flip"}, {"when": {}, "then": "dispense"}], "unreachable"),
    ],
)
def test_bad_tables_refused(rows, message):
    with pytest.raises(ValueError, match=message):
        _strategy(rows)


def test_missing_motion_params_refused():
    with pytest.raises(ValueError, match="no reps/speed"):
        FeederStrategy([StrategyRow.model_validate({"when": {}, "then": "flip"})], {Action.FLIP: (1, 1)})


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"total": -1}, "total = -1"),
        ({"pickable_correct": 2, "correct": 1, "total": 2}, "pickable_correct = 2"),
        ({"correct": 3, "incorrect": 3, "total": 5}, "total = 5"),
        ({"total": 1.0}, "integer"),
        ({"clusters": -1}, "clusters = -1"),
        ({"piled": True, "clusters": 1, "total": 2}, "piled = True"),
        ({"clusters": 2, "piled": 3, "total": 3}, "piled = 3: must be >= 2 per cluster"),
        ({"clusters": 0, "piled": 2, "total": 2}, "and 0 without clusters"),
        ({"clusters": 1, "piled": 4, "total": 3}, "must be >= piled"),
    ],
)
def test_bad_counts_refused(kwargs, message):
    with pytest.raises(ValueError, match=message):
        FeederCounts(**kwargs)


def test_format_table_lists_rows_in_order():
    text = _strategy().format_table()
    lines = text.splitlines()
    assert len(lines) == len(DEFAULT_TABLE) + 1
    assert lines[1].split(None, 1) == ["0", "pickable_correct >= 1 -> pick"]
    assert lines[-1].endswith("otherwise -> flip")


@pytest.mark.parametrize("name", list_recipes())
def test_shipped_recipes_carry_the_default_table(name: str):
    recipe = load_recipe(name)
    shipped = [row.model_dump() for row in recipe.feeder.strategy]
    assert shipped == [StrategyRow.model_validate(r).model_dump() for r in DEFAULT_TABLE]
    s = FeederStrategy.from_recipe(recipe)
    d = s.decide(FeederCounts(incorrect=1, total=1))
    assert (d.reps, d.speed) == (recipe.feeder.flip.reps, recipe.feeder.flip.speed)
