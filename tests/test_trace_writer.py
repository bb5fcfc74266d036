"""The trace writer thread: writes land in order, grouped; failures are never silent."""

from __future__ import annotations

import sqlite3

import pytest

from cell.trace import TraceError, TraceWriter


def test_writes_are_committed_in_order_and_visible_after_flush(tmp_path):
    w = TraceWriter(tmp_path / "t.db")
    w.start_lot("L1", recipe_name="r", recipe_digest="d" * 64, model_version="m", target_parts=3)
    for n in range(3):
        w.new_part("L1", part_id=f"L1-{n}", recipe_name="r", recipe_digest="d" * 64, status="picked")
        w.step(f"L1-{n}", "pick", 1.0, 2.0)
        w.update_part(f"L1-{n}", verdict="good", status="done")
    alarm = w.raise_alarm("L1", code="X", category="warning", message="m")  # waits for the queue: has an id
    assert isinstance(alarm, int)
    w.flush()
    with sqlite3.connect(tmp_path / "t.db") as conn:
        rows = conn.execute("SELECT part_id, verdict, status FROM parts ORDER BY part_id").fetchall()
        steps = conn.execute("SELECT count(*) FROM part_steps").fetchone()[0]
    assert rows == [(f"L1-{n}", "good", "done") for n in range(3)]
    assert steps == 3
    w.close()


def test_a_failed_write_is_raised_on_the_next_call(tmp_path):
    w = TraceWriter(tmp_path / "t.db")
    w.start_lot("L1", recipe_name="r", recipe_digest="d" * 64, model_version="m", target_parts=1)
    w.new_part("L1", part_id="L1-1", recipe_name="r", recipe_digest="d" * 64, no_such_field=1)
    w.new_part("L1", part_id="L1-2", recipe_name="r", recipe_digest="d" * 64, status="picked")
    with pytest.raises(TraceError, match="no_such_field"):
        w.flush()
    w.flush()
    with sqlite3.connect(tmp_path / "t.db") as conn:
        ids = [r[0] for r in conn.execute("SELECT part_id FROM parts")]
    assert ids == ["L1-2"], "the good writes queued with the bad one are kept"
    w.close()


def test_an_unusable_database_is_refused_at_once(tmp_path):
    bad = tmp_path / "bad.db"
    bad.write_text("this is not sqlite")
    with pytest.raises(Exception, match="bad.db"):
        TraceWriter(bad)
