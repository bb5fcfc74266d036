"""The teeth verdict on hand-made measurements: every defect kind on both sides of its tolerance, in mm and in
px/deg, rotation and notch positions, and the wording of each defect. No image is rendered: the verdict is
the comparison of measured teeth with the nominal, and a wrong comparison must fail here, not only change a
rendered image's result."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from vision.errors import VisionInputError
from vision.teeth import InspectParams, Tooth, ToothNominal, _verdict, angle_diff

PITCH = 30.0  # 12 positions, a notch at part position 0 -> 11 teeth
PARAMS_MM = InspectParams(px_per_mm=20.0)
NOMINAL_MM = ToothNominal(
    tooth_count=11,
    pitch_deg=PITCH,
    notch_positions_deg=(0.0,),
    tooth_width_mm=1.0,
    tooth_width_tol_mm=0.2,
    tooth_length_mm=2.0,
    tooth_length_tol_mm=0.2,
    pitch_tol_deg=2.0,
    max_lean_deg=10.0,
)
NOMINAL_PX = ToothNominal(
    tooth_count=11,
    pitch_deg=PITCH,
    notch_positions_deg=(0.0,),
    tooth_width_deg=10.0,
    tooth_width_tol_deg=1.5,
    tooth_length_px=40.0,
    tooth_length_tol_px=6.0,
)


def tooth(center_deg: float, **kw) -> Tooth:
    values = dict(
        start_deg=center_deg - 5.0,
        stop_deg=center_deg + 5.0,
        width_deg=10.0,
        length_px=40.0,
        width_mm=1.0,
        length_mm=2.0,
        center_deg=center_deg,
    )
    values.update(kw)
    return Tooth(**values)


def good_teeth(phase: float = 0.0, notch: int = 0) -> list[Tooth]:
    return [tooth((phase + k * PITCH) % 360.0) for k in range(12) if k != notch]


def verdict(teeth, *, phase=0.0, nominal=NOMINAL_MM, params=PARAMS_MM):
    """``_verdict`` with the grid positions assigned as ``inspect_closeup`` assigns them."""
    centers = np.array([t.center_deg for t in teeth], float)
    k_of = np.round(angle_diff(centers, phase) / nominal.pitch_deg).astype(int) % nominal.n_positions
    return _verdict(tuple(teeth), k_of, phase, nominal, params, 1.0)


def replaced(teeth: list[Tooth], at_deg: float, **kw) -> list[Tooth]:
    return [dataclasses.replace(t, **kw) if t.center_deg == at_deg else t for t in teeth]


@pytest.mark.parametrize("nominal", [NOMINAL_MM, NOMINAL_PX], ids=["mm", "px"])
def test_a_good_part_is_ok_with_its_notch_and_rotation(nominal):
    result, defects, rotation, notches = verdict(good_teeth(), nominal=nominal)
    assert (result, defects, rotation, notches) == ("ok", (), 0.0, (0.0,))


def test_rotation_and_notch_follow_the_empty_position_and_the_phase():
    # the notch (part position 0) is seen at image position 4 (120 deg) of a grid whose phase is 1.5 deg
    result, defects, rotation, notches = verdict(good_teeth(phase=1.5, notch=4), phase=1.5)
    assert (result, defects) == ("ok", ())
    assert rotation == pytest.approx(121.5) and notches == pytest.approx((121.5,))


def test_rotation_of_a_two_notch_pattern_matches_both_notches():
    nominal = dataclasses.replace(NOMINAL_MM, tooth_count=10, notch_positions_deg=(0.0, 90.0))
    teeth = [tooth(k * PITCH) for k in range(12) if k not in (5, 8)]  # notches seen at 150 and 240 deg
    result, defects, rotation, notches = verdict(teeth, nominal=nominal)
    assert (result, defects) == ("ok", ())
    assert rotation == 150.0 and notches == (150.0, 240.0)


# kind expected (or None), field changed, value; tolerances: pitch 2 deg, lean 10 deg, width 1.0 +/- 0.2 mm,
# length 2.0 +/- 0.2 mm; the tooth at 90 deg is changed.
MM_CASES = [
    ("bent", "center_deg", 93.0, "tooth at 93.0 deg: +3.0 deg off the pitch grid (tol 2)"),
    ("bent", "center_deg", 87.0, "tooth at 87.0 deg: -3.0 deg off the pitch grid (tol 2)"),
    (None, "center_deg", 91.9, None),
    (None, "center_deg", 88.1, None),
    ("bent", "lean_deg", 12.0, "tooth at 90.0 deg: axis leans +12.0 deg (max 10)"),
    ("bent", "lean_deg", -12.0, "tooth at 90.0 deg: axis leans -12.0 deg (max 10)"),
    (None, "lean_deg", 9.9, None),
    (None, "lean_deg", -9.9, None),
    ("wide", "width_mm", 1.3, "tooth at 90.0 deg: width 1.300 mm, nominal 1.000 +/- 0.2 mm"),
    ("narrow", "width_mm", 0.7, "tooth at 90.0 deg: width 0.700 mm, nominal 1.000 +/- 0.2 mm"),
    (None, "width_mm", 1.19, None),
    (None, "width_mm", 0.81, None),
    ("long", "length_mm", 2.3, "tooth at 90.0 deg: length 2.300 mm, nominal 2.000 +/- 0.2 mm"),
    ("short", "length_mm", 1.7, "tooth at 90.0 deg: length 1.700 mm, nominal 2.000 +/- 0.2 mm"),
    (None, "length_mm", 2.19, None),
    (None, "length_mm", 1.81, None),
]


@pytest.mark.parametrize(("kind", "field", "value", "detail"), MM_CASES)
def test_each_tolerance_in_mm_on_both_sides(kind, field, value, detail):
    result, defects, _, _ = verdict(replaced(good_teeth(), 90.0, **{field: value}))
    if kind is None:
        assert (result, defects) == ("ok", ())
    else:
        assert result == "defect"
        assert [(d.kind, d.position_deg, d.detail) for d in defects] == [
            (kind, value if field == "center_deg" else 90.0, detail)
        ]


PX_CASES = [
    ("wide", "width_deg", 12.0, "tooth at 90.0 deg: width 12.00 deg, nominal 10.00 +/- 1.5 deg"),
    ("narrow", "width_deg", 8.0, "tooth at 90.0 deg: width 8.00 deg, nominal 10.00 +/- 1.5 deg"),
    (None, "width_deg", 11.4, None),
    (None, "width_deg", 8.6, None),
    ("long", "length_px", 47.0, "tooth at 90.0 deg: length 47.0 px, nominal 40.0 +/- 6 px"),
    ("short", "length_px", 33.0, "tooth at 90.0 deg: length 33.0 px, nominal 40.0 +/- 6 px"),
    (None, "length_px", 45.9, None),
    (None, "length_px", 34.1, None),
]


@pytest.mark.parametrize(("kind", "field", "value", "detail"), PX_CASES)
def test_each_tolerance_in_px_and_deg_on_both_sides(kind, field, value, detail):
    teeth = replaced(good_teeth(), 90.0, **{field: value})
    result, defects, _, _ = verdict(teeth, nominal=NOMINAL_PX, params=InspectParams())
    if kind is None:
        assert (result, defects) == ("ok", ())
    else:
        assert [(d.kind, d.position_deg, d.detail) for d in defects] == [(kind, 90.0, detail)]


def test_mm_checks_are_skipped_for_a_tooth_without_mm_and_px_checks_do_not_stand_in():
    # a tooth whose mm could not be measured is not judged in mm; the px/deg fields are not used instead
    teeth = replaced(good_teeth(), 90.0, width_mm=None, length_mm=None, width_deg=30.0, length_px=99.0)
    assert verdict(teeth)[:2] == ("ok", ())


def test_mm_take_precedence_over_px_when_the_nominal_gives_both():
    both = dataclasses.replace(NOMINAL_MM, tooth_width_deg=10.0, tooth_length_px=40.0)
    teeth = replaced(good_teeth(), 90.0, width_deg=30.0, length_px=99.0)  # way off in px, fine in mm
    assert verdict(teeth, nominal=both)[:2] == ("ok", ())


def test_a_bent_tooth_off_the_grid_is_not_also_judged_for_lean():
    teeth = replaced(good_teeth(), 90.0, center_deg=94.0, lean_deg=15.0)
    defects = verdict(teeth)[1]
    assert [(d.kind, d.detail) for d in defects] == [
        ("bent", "tooth at 94.0 deg: +4.0 deg off the pitch grid (tol 2)")
    ]


def test_one_tooth_with_several_defects_lists_each_sorted_by_kind():
    teeth = replaced(good_teeth(), 90.0, width_mm=1.5, length_mm=1.5)
    assert [d.kind for d in verdict(teeth)[1]] == ["short", "wide"]


def test_missing_tooth_is_named_at_its_position_and_not_counted_twice():
    teeth = [t for t in good_teeth() if t.center_deg != 150.0]
    result, defects, rotation, notches = verdict(teeth)
    assert result == "defect"
    assert [(d.kind, d.position_deg, d.detail) for d in defects] == [
        ("missing", 150.0, "no tooth at the 150.0 deg position")
    ]
    assert (rotation, notches) == (0.0, (0.0,))  # the real notch still wins: it is where the nominal has it


def test_tooth_in_the_notch_and_a_second_tooth_at_one_position_are_extra():
    teeth = [*good_teeth(), tooth(1.0)]  # the notch at 0 is filled: no empty position is left
    result, defects, _, notches = verdict(teeth)
    assert result == "defect" and notches == ()
    assert [(d.kind, d.position_deg, d.detail) for d in defects] == [
        ("extra", 1.0, "tooth at 1.0 deg sits in a notch position")
    ]
    # two teeth near 60 deg: the one closer to the grid position is the tooth, the other is extra
    teeth = [*good_teeth(), tooth(61.5)]
    defects = verdict(teeth)[1]
    assert [(d.kind, d.position_deg, d.detail) for d in defects] == [
        ("extra", 61.5, "second tooth at the 60.0 deg position")
    ]
    teeth = [*good_teeth()[:1], tooth(28.5), *good_teeth()[1:]]  # the extra one listed first this time
    defects = verdict(teeth)[1]
    assert [(d.kind, d.position_deg) for d in defects] == [("extra", 28.5)]


def test_a_tooth_in_the_notch_is_not_judged_for_size():
    teeth = [*good_teeth(), tooth(0.0, width_mm=5.0, length_mm=5.0, lean_deg=30.0)]
    assert [d.kind for d in verdict(teeth)[1]] == ["extra"]


def test_mm_nominal_without_a_scale_is_refused():
    with pytest.raises(VisionInputError, match="px_per_mm is not set"):
        verdict(good_teeth(), params=InspectParams())
    width_only = dataclasses.replace(NOMINAL_PX, tooth_width_mm=1.0)
    with pytest.raises(VisionInputError, match="px_per_mm"):
        verdict(good_teeth(), nominal=width_only, params=InspectParams())
    length_only = dataclasses.replace(NOMINAL_PX, tooth_length_mm=1.0)
    with pytest.raises(VisionInputError, match="px_per_mm"):
        verdict(good_teeth(), nominal=length_only, params=InspectParams())


def test_exactly_at_a_tolerance_is_still_ok():
    # values exact in binary floating point: the limit itself passes, only beyond it is a defect
    nominal = dataclasses.replace(NOMINAL_MM, tooth_width_tol_mm=0.25, tooth_length_tol_mm=0.5)
    for field, value in (("center_deg", 92.0), ("lean_deg", 10.0), ("lean_deg", -10.0)):
        assert verdict(replaced(good_teeth(), 90.0, **{field: value}), nominal=nominal)[:2] == ("ok", ()), (
            field
        )
    for field, value in (("width_mm", 1.25), ("width_mm", 0.75), ("length_mm", 2.5), ("length_mm", 1.5)):
        assert verdict(replaced(good_teeth(), 90.0, **{field: value}), nominal=nominal)[:2] == ("ok", ()), (
            field
        )
    for field, value in (("width_deg", 11.5), ("width_deg", 8.5), ("length_px", 46.0), ("length_px", 34.0)):
        teeth = replaced(good_teeth(), 90.0, **{field: value})
        assert verdict(teeth, nominal=NOMINAL_PX, params=InspectParams())[:2] == ("ok", ()), field


def test_a_small_excess_in_deg_is_named_by_its_sign():
    nominal = dataclasses.replace(NOMINAL_PX, tooth_width_tol_deg=0.5)
    teeth = replaced(good_teeth(), 90.0, width_deg=10.75)
    assert [d.kind for d in verdict(teeth, nominal=nominal, params=InspectParams())[1]] == ["wide"]
    nominal = dataclasses.replace(NOMINAL_PX, tooth_length_tol_px=0.5)
    teeth = replaced(good_teeth(), 90.0, length_px=40.75)
    assert [d.kind for d in verdict(teeth, nominal=nominal, params=InspectParams())[1]] == ["long"]


def test_a_missing_tooth_at_the_last_grid_position_is_found():
    teeth = [t for t in good_teeth() if t.center_deg != 330.0]
    assert [(d.kind, d.position_deg) for d in verdict(teeth)[1]] == [("missing", 330.0)]


def test_notch_positions_beyond_one_turn_are_taken_modulo_360():
    nominal = dataclasses.replace(NOMINAL_MM, notch_positions_deg=(480.0,))  # = 120 deg
    teeth = [tooth(k * PITCH) for k in range(12) if k != 4]
    result, defects, rotation, notches = verdict(teeth, nominal=nominal)
    assert (result, defects, rotation, notches) == ("ok", (), 0.0, (120.0,))


def test_two_teeth_in_a_notch_are_each_extra_once():
    teeth = [*good_teeth(), tooth(-1.0 % 360.0), tooth(1.5)]
    defects = verdict(teeth)[1]
    assert [(d.kind, d.detail.split(" sits")[0]) for d in defects] == [
        ("extra", "tooth at 1.5 deg"),
        ("extra", "tooth at 359.0 deg"),
    ]


def test_a_tooth_in_the_notch_listed_first_does_not_stop_the_checks_of_the_others():
    teeth = [tooth(0.0), *replaced(good_teeth(), 270.0, center_deg=274.0)]
    kinds = sorted(d.kind for d in verdict(teeth)[1])
    assert kinds == ["bent", "extra"]


def test_the_missing_scale_message_is_exact():
    with pytest.raises(VisionInputError) as info:
        verdict(good_teeth(), params=InspectParams())
    assert str(info.value) == "teeth: the nominal gives mm but InspectParams.px_per_mm is not set"
