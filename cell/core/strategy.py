"""Feeder strategy: an ordered decision table from one feeder image's part counts to the next action.

Like Epson's ``PF_Feeder`` callback, but as data in the recipe: rows are tried in order, the first
whose every condition holds wins, and the last row must be the unconditional default. A row::

    - when: {pickable_correct: ">=1"}
      then: pick
    - when: {total: ">40"}
      then: purge
      reps: 5

Inputs (:class:`FeederCounts`): ``pickable_correct`` (right side up, free of neighbours and border),
``correct`` (right side up, pickable or not), ``incorrect`` (upside down), ``unknown`` (classifier not
confident), ``total`` (every washer the image shows: the washer-sized blobs plus the estimated washers in
clusters, so a pile counts with its size), ``clusters`` (blobs holding several washers: touching groups
and piles, see ``vision.identify.Cluster``), ``piled`` (estimated washers in those clusters; they are
never pickable), and the context counters ``flips_since_pick``, ``flips_since_dispense`` (flips since the
last dispense or pick) and ``empty_dispenses`` kept by the controller.

A condition is an integer (equality) or a string ``"<op><n>"`` with op one of ``== != >= <= > <``.
"""

from __future__ import annotations

import enum
import operator
import re
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, fields
from typing import Annotated, Any

from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, model_validator
from pydantic_core import PydanticCustomError

from adapters.protocols import FeederAction
from cell.schema_errors import cross_error, number_only


class Action(enum.StrEnum):
    """What a row decides: pick a part, or run one feeder motion."""

    PICK = "pick"
    DISPENSE = "dispense"
    FLIP = "flip"
    FEED_FORWARD = "feed-forward"
    FEED_BACKWARD = "feed-backward"
    FLIP_FORWARD = "flip-forward"
    FLIP_BACKWARD = "flip-backward"
    PURGE = "purge"

    @property
    def feeder_action(self) -> FeederAction | None:
        return None if self is Action.PICK else FeederAction(self.value)


@dataclass(frozen=True)
class FeederCounts:
    """Part counts from one feeder image plus the controller's context counters (all >= 0)."""

    pickable_correct: int = 0
    correct: int = 0
    incorrect: int = 0
    unknown: int = 0
    total: int = 0
    clusters: int = 0
    piled: int = 0
    flips_since_pick: int = 0
    flips_since_dispense: int = 0
    empty_dispenses: int = 0

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise ValueError(f"FeederCounts.{f.name} = {v!r}: must be an integer >= 0")
        if self.pickable_correct > self.correct:
            raise ValueError(
                f"FeederCounts.pickable_correct = {self.pickable_correct}: must be <= correct ({self.correct})"
            )
        if self.correct + self.incorrect + self.unknown > self.total:
            raise ValueError(
                f"FeederCounts.total = {self.total}: must be >= correct + incorrect + unknown "
                f"({self.correct + self.incorrect + self.unknown})"
            )
        if self.piled < 2 * self.clusters or (self.piled > 0 and self.clusters == 0):
            raise ValueError(
                f"FeederCounts.piled = {self.piled}: must be >= 2 per cluster ({self.clusters} clusters), "
                "and 0 without clusters"
            )
        if self.piled > self.total:
            raise ValueError(f"FeederCounts.total = {self.total}: must be >= piled ({self.piled})")


COUNT_NAMES: tuple[str, ...] = tuple(f.name for f in fields(FeederCounts))

_OPS: dict[str, Callable[[int, int], bool]] = {
    "==": operator.eq,
    "!=": operator.ne,
    ">=": operator.ge,
    "<=": operator.le,
    ">": operator.gt,
    "<": operator.lt,
}
_COND_RE = re.compile(r"^\s*(==|!=|>=|<=|>|<)?\s*(\d+)\s*$")

#: Anyfeed ranges (protocols.md §1.4): reps 1..10 except purge 1..127, speed 1..10.
REPS_MAX = {a: (127 if a is Action.PURGE else 10) for a in Action}
SPEED_MAX = 10


def _canonical_condition(value: Any) -> str:
    """``0`` / ``"0"`` / ``"== 0"`` -> ``"==0"``; ``">=1"`` -> ``">=1"``."""
    if isinstance(value, bool) or not isinstance(value, int | str):
        raise PydanticCustomError(
            "condition", "condition must be a count or a string like '>=1', '<3', '==0'"
        )
    if isinstance(value, int):
        if value < 0:
            raise PydanticCustomError("condition", "condition must be >= 0")
        return f"=={value}"
    m = _COND_RE.match(value)
    if not m:
        raise PydanticCustomError(
            "condition", "condition must be '<op><count>' with op one of == != >= <= > < (e.g. '>=1')"
        )
    return f"{m.group(1) or '=='}{int(m.group(2))}"


Condition = Annotated[str, BeforeValidator(_canonical_condition)]


def condition_holds(cond: str, count: int) -> bool:
    m = _COND_RE.match(cond)
    if m is None:  # pragma: no cover - conditions are canonicalised on validation
        raise ValueError(f"bad condition {cond!r}")
    return _OPS[m.group(1) or "=="](count, int(m.group(2)))


class StrategyRow(BaseModel):
    """One row of the decision table. ``when: {}`` matches everything (the default row)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    when: dict[str, Condition] = Field(
        default_factory=dict, description=f"conditions on counts: {', '.join(COUNT_NAMES)}"
    )
    then: Action = Field(description="action: " + ", ".join(a.value for a in Action))
    reps: Annotated[int | None, BeforeValidator(number_only)] = Field(
        default=None, ge=1, le=127, description="repetitions override (1..10, purge 1..127)"
    )
    speed: Annotated[int | None, BeforeValidator(number_only)] = Field(
        default=None, ge=1, le=SPEED_MAX, description="speed override (1..10)"
    )

    @model_validator(mode="after")
    def _check(self) -> StrategyRow:
        unknown = sorted(set(self.when) - set(COUNT_NAMES))
        if unknown:
            raise cross_error(
                f"when.{unknown[0]}",
                self.when[unknown[0]],
                f"unknown count name (allowed: {', '.join(COUNT_NAMES)})",
            )
        if self.then is Action.PICK and (self.reps is not None or self.speed is not None):
            field = "reps" if self.reps is not None else "speed"
            raise cross_error(
                field, getattr(self, field), "pick takes no reps/speed (they are feeder motion parameters)"
            )
        if self.reps is not None and self.reps > REPS_MAX[self.then]:
            raise cross_error("reps", self.reps, f"must be <= {REPS_MAX[self.then]} for {self.then.value}")
        return self

    def matches(self, counts: FeederCounts) -> bool:
        return all(condition_holds(cond, getattr(counts, name)) for name, cond in self.when.items())

    def text(self) -> str:
        cond = " and ".join(f"{k} {_spaced(v)}" for k, v in self.when.items()) or "otherwise"
        extra = "".join(f" {k}={v}" for k, v in (("reps", self.reps), ("speed", self.speed)) if v is not None)
        return f"{cond} -> {self.then.value}{extra}"


def _spaced(cond: str) -> str:
    m = _COND_RE.match(cond)
    assert m is not None
    return f"{m.group(1) or '=='} {m.group(2)}"


def check_table(rows: Sequence[StrategyRow]) -> None:
    """The table is non-empty, ends with the one unconditional default row, and no row is shadowed by
    an earlier unconditional one. Raises a pydantic custom error (see :func:`cross_error`): call it from
    a validator, or catch ``pydantic_core.PydanticCustomError``."""
    if not rows:
        raise cross_error("strategy", [], "needs at least the default row (empty 'when')")
    for i, row in enumerate(rows[:-1]):
        if not row.when:
            raise cross_error(
                f"strategy.{i}.when",
                {},
                f"an unconditional row makes rows {i + 1}.. unreachable; only the last row may have empty 'when'",
            )
    if rows[-1].when:
        raise cross_error(
            f"strategy.{len(rows) - 1}.when",
            dict(rows[-1].when),
            "the last row must be the default (empty 'when') so every image has a decision",
        )


@dataclass(frozen=True)
class Decision:
    """The table's answer. ``reps``/``speed`` are None for ``pick``; otherwise the row's override or the
    recipe's parameters for that motion. ``rule_index`` is 0-based."""

    action: Action
    reps: int | None
    speed: int | None
    rule_index: int
    rule_text: str

    @property
    def feeder_action(self) -> FeederAction | None:
        return self.action.feeder_action


#: The table shipped in every recipe (written out in the YAML files): see the comments there.
DEFAULT_TABLE: tuple[dict[str, Any], ...] = (
    {"when": {"pickable_correct": ">=1"}, "then": "pick"},
    {"when": {"total": 0, "empty_dispenses": ">=1"}, "then": "dispense", "reps": 6},
    {"when": {"total": 0}, "then": "dispense"},
    {"when": {"total": "<=3", "flips_since_dispense": ">=4"}, "then": "dispense"},
    {"when": {"total": ">40"}, "then": "purge", "reps": 5},
    {"when": {"piled": ">=12"}, "then": "purge", "reps": 3},
    {"when": {"clusters": ">=1"}, "then": "flip"},
    {"when": {"correct": ">=1", "total": ">20"}, "then": "feed-backward"},
    {"when": {"correct": ">=1"}, "then": "feed-forward"},
    {"when": {"incorrect": ">=1"}, "then": "flip"},
    {"when": {"unknown": ">=1"}, "then": "flip"},
    {"when": {}, "then": "flip"},
)


class FeederStrategy:
    """Evaluates a validated table. ``params`` gives each motion's recipe (reps, speed)."""

    def __init__(self, rows: Sequence[StrategyRow], params: Mapping[Action, tuple[int, int]]) -> None:
        try:
            check_table(rows)
        except PydanticCustomError as exc:
            ctx = exc.context or {}
            raise ValueError(f"{ctx.get('field')} = {ctx.get('value')}: {exc.message()}") from None
        missing = [a.value for a in Action if a is not Action.PICK and a not in params]
        if missing:
            raise ValueError(f"no reps/speed for {', '.join(missing)}")
        self.rows = tuple(rows)
        self._params = dict(params)

    @classmethod
    def from_recipe(cls, recipe: Any) -> FeederStrategy:
        """Build from a :class:`cell.recipe.Recipe` (its ``feeder`` section)."""
        return cls(recipe.feeder.strategy, recipe.feeder.motion_params())

    def decide(self, counts: FeederCounts) -> Decision:
        for i, row in enumerate(self.rows):
            if row.matches(counts):
                if row.then is Action.PICK:
                    return Decision(row.then, None, None, i, row.text())
                reps, speed = self._params[row.then]
                return Decision(
                    row.then,
                    row.reps if row.reps is not None else reps,
                    row.speed if row.speed is not None else speed,
                    i,
                    row.text(),
                )
        raise AssertionError("the default row matches everything")  # pragma: no cover

    def format_table(self) -> str:
        lines = [f"{'#':>2}  rule"]
        lines += [f"{i:>2}  {row.text()}" for i, row in enumerate(self.rows)]
        return "\n".join(lines)
