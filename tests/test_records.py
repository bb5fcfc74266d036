"""frozen_records makes the same frozen objects as the dataclass constructor, and refuses what it cannot."""

from __future__ import annotations

import dataclasses
import math
import pickle

import pytest

from vision.identify import _WASHER_FIELDS, IdentifyParams, Washer
from vision.orientation import _RESULT_FIELDS, OrientationResult
from vision.records import frozen_records


def test_records_equal_the_constructed_ones_and_stay_frozen():
    rows = [
        (0, 1, 2, 30, 31, 400, 10.5, 20.25, 15.0, True, (), 3, 7.5),
        (1, 5, 6, 30, 29, 380, 50.0, 60.0, 14.5, False, ("border", "touching"), 9, math.nan),
    ]
    fast = frozen_records(Washer, _WASHER_FIELDS, rows)
    slow = [Washer(**dict(zip(_WASHER_FIELDS, row, strict=True))) for row in rows]
    assert fast == slow  # label is compare=False: check it and the NaN field by value too
    for a, b in zip(fast, slow, strict=True):
        assert repr(a) == repr(b) and a.label == b.label
        assert dataclasses.astuple(a)[:-1] == dataclasses.astuple(b)[:-1]
        assert repr(pickle.loads(pickle.dumps(a))) == repr(a)  # NaN != NaN, so by repr
    with pytest.raises(dataclasses.FrozenInstanceError):
        fast[0].x_px = 0.0
    res = frozen_records(OrientationResult, _RESULT_FIELDS, [("correct", 0.9, "hole")])
    assert res == [OrientationResult("correct", 0.9, "hole")]


def test_records_refuse_missing_fields_and_validating_classes():
    with pytest.raises(TypeError, match="needs"):
        frozen_records(OrientationResult, ("label", "score"), [("correct", 0.9)])
    with pytest.raises(TypeError, match="__post_init__"):
        frozen_records(IdentifyParams, ("size_px",), [((1.0, 2.0),)])
