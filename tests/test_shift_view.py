"""The Lot page's shift view (cell/hmi/shift.py): the current shift is the one `cell report --group-by shift` puts
a record in, its totals and each order's yield come from the report, and the view is read again when the order
book changes."""

from __future__ import annotations

import time

import pytest

from cell.hmi.shift import REFRESH_S, ShiftViews, read_shift_view
from cell.report.production import current_shift, group_report
from cell.trace import TraceDB

SHIFTS = (6, 14, 22)


def _lot(db: TraceDB, lot: str, t0: float, verdicts: list[str]) -> None:
    db.start_lot(lot, recipe_name="ka-real", recipe_digest="d" * 64, model_version="m", target_parts=3, t=t0)
    for i, verdict in enumerate(verdicts):
        pid = db.new_part(lot, feeder_image_ref=f"f/{i}.png", pick_px=(1, 2), t=t0 + i)
        db.update_part(pid, verdict=verdict, status="done")


@pytest.mark.parametrize("hour", [0.5, 5.99, 6.0, 13.5, 14.01, 21.9, 22.0, 23.99])
def test_the_current_shift_is_the_one_the_report_puts_a_record_in(tmp_path, hour):
    day = time.mktime((2026, 12, 23, 0, 0, 0, 0, 0, -1))  # local midnight
    t = day + hour * 3600
    with TraceDB(tmp_path / "c.db", cell_id="c") as db:
        _lot(db, "L", t, ["good"])
    (row,) = group_report(tmp_path / "c.db", "shift", shifts_h=SHIFTS)
    start, label = current_shift(t, SHIFTS)
    assert label == row.key and start <= t < start + 10 * 3600
    assert current_shift(start, SHIFTS) == (start, label) and current_shift(start - 1, SHIFTS)[1] != label


def test_one_shift_a_day_runs_from_its_start_to_the_next_days(trace_db):
    day = time.mktime((2026, 12, 23, 0, 0, 0, 0, 0, -1))  # local midnight
    with TraceDB(trace_db, cell_id="c") as db:
        _lot(db, "L", day + 7 * 3600, ["good"])
        _lot(
            db, "M", day + 29.9 * 3600, ["good", "reject"]
        )  # 05:54 the next day: still the shift of the 23rd
        _lot(db, "N", day + 30.1 * 3600, ["good"])
    rows = group_report(trace_db, "shift", shifts_h=(6,))
    assert [(r.key, r.parts, r.lots) for r in rows] == [
        ("2026-12-23 S1 06:00", 3, 2),
        ("2026-12-24 S1 06:00", 1, 1),
    ]
    assert current_shift(day + 29.9 * 3600, (6,)) == (day + 6 * 3600, "2026-12-23 S1 06:00")


def test_the_shift_totals_and_the_orders_yield_come_from_the_report(tmp_path):
    now = time.time()
    start, label = current_shift(now, SHIFTS)
    path = tmp_path / "c.db"
    with TraceDB(path, cell_id="c") as db:
        _lot(db, "BEFORE", start - 3600, ["good", "good"])  # the shift before
        _lot(db, "A", start + 1, ["good", "reject", "good"])
    with TraceDB(path, cell_id="other") as db:
        _lot(db, "X", start + 1, ["good"])  # another cell's lot in the same DB
    view = read_shift_view(path, "c", ["A", "BEFORE"], start - 3600, now, SHIFTS)
    assert view.label == label and view.start_s == start
    assert (view.totals.parts, view.totals.good, view.totals.reject, view.totals.lots) == (3, 2, 1, 1)
    assert view.lots["A"].yield_frac == pytest.approx(2 / 3) and view.lots["BEFORE"].parts == 2
    assert view.lots["A"].oee.oee is None  # no ideal cycle time stored: no OEE, as in `cell report`
    empty = read_shift_view(tmp_path / "none.db", "c", [], None, now, SHIFTS)
    assert empty.totals is None and empty.lots == {} and empty.label == label


def test_the_view_is_read_again_when_the_book_changes_or_it_is_old(tmp_path):
    clock = [time.time()]
    path = tmp_path / "c.db"
    views = ShiftViews(path, "c", clock=lambda: clock[0])
    order = {"order_id": 1, "lot_id": "A", "state": "running", "t_started": clock[0] - 5}
    listing = {"running": order, "queue": [], "recent": []}
    assert views.view(listing).totals is None
    with TraceDB(path, cell_id="c") as db:
        _lot(db, "A", clock[0] - 1, ["good"])
    assert views.view(listing).totals is None  # the same book, read less than REFRESH_S ago
    done = {"running": None, "queue": [], "recent": [order | {"state": "complete"}]}
    assert views.view(done).totals.parts == 1  # the book changed: read again
    with TraceDB(path, cell_id="c") as db:
        db.new_part("A", feeder_image_ref="f/9.png", pick_px=(1, 2), t=clock[0])
    clock[0] += REFRESH_S + 0.1
    assert views.view(done).lots["A"].parts == 2
