"""The classifier choice: which compared classifier is deployed, from its held-out scores and its frame time.

The rule (:data:`RULE`, printed under every comparison table) in three steps:

1. **Qualify.** Only classifiers that pass the qualification gate on their worst held-out fold may be
   chosen. When none does, the first by the scores of step 2 is named as the closest, and nothing is saved.
2. **Rank by scores.** Fewest false picks on the worst fold, highest worst-fold F of the picks (unknowns
   count as misses), fewest unknowns on the worst fold, highest pooled F, the order of the list.
3. **Weigh the time.** A qualifier is *as good* as the best-ranked one unless that one is clearly better: a
   worst-fold F higher by more than :data:`CLEARLY_BETTER_F`, or fewer false picks. Of the as-good ones,
   those whose frame time is more than :data:`FASTER_RATIO` times the fastest's drop out (a ratio, not a
   difference, so the load of the machine that timed them does not turn the choice); the first by step 2
   of the rest is chosen. A row without a frame time (not timed) is never dropped for its time.

The frame time is the deployed prediction of a :data:`FRAME_WASHERS`-washer feeder frame (the compiled
path of ``vision.fast_proba`` where there is one, scikit-learn's otherwise), CPU ms; a chosen classifier
over :data:`FRAME_BUDGET_MS` is warned about, never refused (the scores stay first).

Rows are duck-typed (``vision.orientation.ComparisonRow``: ``name``, ``qualifies``, ``worst_fp_picked``,
``worst_f_picked``, ``worst_unknown_frac``, ``f_picked``, ``frame_ms``): this module decides, it measures
nothing and reads nothing.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

__all__ = [
    "CLEARLY_BETTER_F",
    "FASTER_RATIO",
    "FRAME_BUDGET_MS",
    "FRAME_WASHERS",
    "RULE",
    "Choice",
    "decide",
]

#: The feeder frame a classifier's prediction is timed on (the lab cell's densest frames) and its budget.
FRAME_WASHERS = 120
FRAME_BUDGET_MS = 1.0
#: A slower classifier is chosen over a faster as-good one only when its worst-fold F is higher by more.
CLEARLY_BETTER_F = 0.01
#: An as-good classifier this many times slower than the fastest as-good one is not chosen.
FASTER_RATIO = 2.0

RULE = (
    "choice: 1. only classifiers that pass the gate; "
    "2. by scores: fewest worst-fold false picks, highest worst-fold F, fewest worst-fold unknowns, "
    "highest pooled F, list order; "
    f"3. of those not clearly worse than the first (worst-fold F within {CLEARLY_BETTER_F:g}, no more "
    f"false picks), the first within {FASTER_RATIO:g}x of the fastest's ms/frame "
    f"({FRAME_WASHERS} washers; budget {FRAME_BUDGET_MS:g} ms)"
)


def score_key(row: Any, order: int) -> tuple:
    """Step 2's ranking of ``row`` (lower first); ``order``: its place in the list."""
    return (
        not row.qualifies,
        row.worst_fp_picked,
        -row.worst_f_picked,
        row.worst_unknown_frac,
        -row.f_picked,
        order,
    )


def clearly_better(a: Any, b: Any) -> bool:
    """Whether ``a``'s held-out scores are clearly better than ``b``'s (step 3)."""
    return a.worst_fp_picked < b.worst_fp_picked or a.worst_f_picked - b.worst_f_picked > CLEARLY_BETTER_F


def _timed(row: Any) -> bool:
    return isinstance(row.frame_ms, int | float) and math.isfinite(row.frame_ms)


@dataclass(frozen=True)
class Choice:
    """The steps of the rule on one list of rows: names in the order of step 2."""

    ranked: tuple[str, ...]  # every row, step 2's order
    best: str  # the first by scores (the closest when none qualifies)
    as_good: tuple[str, ...]  # qualifiers the best is not clearly better than (the best included)
    fastest: str | None  # the as-good one with the lowest frame time (None: none timed)
    quick: tuple[str, ...]  # as-good ones within FASTER_RATIO of the fastest (or not timed)
    chosen: str

    @property
    def qualified(self) -> bool:
        return bool(self.as_good)


def decide(rows: Sequence[Any]) -> Choice:
    """The rule's steps on ``rows`` (see the module doc)."""
    if not rows:
        raise ValueError("choose: no classifiers were compared")
    ranked = [r for _, r in sorted(enumerate(rows), key=lambda p: score_key(p[1], p[0]))]
    best = ranked[0]
    if not best.qualifies:
        names = tuple(r.name for r in ranked)
        return Choice(names, best.name, (), None, (), best.name)
    as_good = [r for r in ranked if r.qualifies and not clearly_better(best, r)]
    timed = [r for r in as_good if _timed(r)]
    fastest = min(timed, key=lambda r: r.frame_ms) if timed else None
    quick = [
        r
        for r in as_good
        if fastest is None or not _timed(r) or r.frame_ms <= FASTER_RATIO * fastest.frame_ms
    ]
    return Choice(
        tuple(r.name for r in ranked),
        best.name,
        tuple(r.name for r in as_good),
        fastest.name if fastest is not None else None,
        tuple(r.name for r in quick),
        quick[0].name,
    )
