"""A part's trace writes: no existence SELECT, ids given out by the database, the refusals kept (both engines)."""

from __future__ import annotations

import pytest
from test_trace_durable import one_part, statements  # noqa: F401 - a fixture

from cell.trace import TraceDB, TraceWriter
from cell.trace.db import TraceError

CELL = "hot"


def test_a_parts_writes_read_nothing(tmp_path, statements):  # noqa: F811
    w = TraceWriter(tmp_path / "t.db", cell_id=CELL, synchronous="NORMAL")
    w.start_lot("K", recipe_name="r", recipe_digest="d" * 64)
    pallet = w.load_pallet(5, 8)
    one_part(w, "K", 1, pallet, (0, 0))  # the first part reads its lot's recipe once
    w.flush()
    start = len(statements)
    for n in (2, 3, 4):
        one_part(w, "K", n, pallet, (0, n - 1))
    w.flush()
    w.close()
    written = [" ".join(s.upper().split()) for s in statements[start:]]
    selects = [s for s in written if s.startswith("SELECT")]
    # nothing is read: a settle's UPDATE returns the intent it closed, and the mark after each durable commit is
    # what the connection's own intents and settles made of it (the INSERT of a place's slot counts it), checked
    # only against another connection's commit (SQLite's data_version, once a durable commit)
    assert selects == [], selects
    versions = [k for k, s in enumerate(written) if s == "PRAGMA DATA_VERSION"]
    assert versions and all(written[k + 1] == "COMMIT" for k in versions), written
    assert sum(s.startswith("INSERT INTO PART_STEPS") for s in written) == 9
    with TraceDB(tmp_path / "t.db", readonly=True) as db:
        assert [i.intent_id for i in db.intents()] == list(range(1, 9))
        steps = [s.step for s in db.part_steps(part_id="K-00004")]
        assert steps == ["pick", "inspect", "palletize"]
        assert db.physical_state().slots[(0, 3)] == ("K-00004", "occupied")


def test_the_database_refuses_what_the_selects_used_to(trace_db):
    """Ids in order from 1, a second open intent, a part recorded twice, a step of no part, a lot that is not
    there, an occupied slot: each refused with its message, nothing half-written."""
    with TraceDB(trace_db, cell_id=CELL) as db:
        db.start_lot("K", recipe_name="r", recipe_digest="d" * 64, model_version="m1")
        pallet = db.load_pallet(2, 2)
        assert db.intend("K", "K-1", "pick") == 1
        with pytest.raises(TraceError, match="an intent is still open"):
            db.intend("K", "K-2", "pick")
        db.new_part("K", part_id="K-1", status="picked")
        assert db.part("K-1").model_version == "m1", "the lot's defaults"
        with pytest.raises(TraceError, match="already recorded"):
            db.new_part("K", part_id="K-1")
        with pytest.raises(TraceError, match="no part 'K-9'"):
            db.step("K-9", "pick", 1.0, 2.0)
        with pytest.raises(TraceError, match="no lot 'X'"):
            db.new_part("X", part_id="X-1")
        db.settle_intent("picked")
        assert db.intend("K", "K-1", "place", pallet_id=pallet, slot=(0, 0)) == 2
        db.settle_intent("placed")
        db.new_part("K", part_id="K-2", status="picked")
        db.intend("K", "K-2", "place", pallet_id=pallet, slot=(0, 0))
        with pytest.raises(TraceError, match="already holds K-1"):
            db.settle_intent("placed")
        db.step("K-1", "pick", 1.0, 2.0)
        db.step("K-2", "pick", 1.0, 2.0)
        assert [
            a for a in (db.raise_alarm("K", "A", "fault", "m"), db.raise_alarm("K", "B", "fault", "m"))
        ] == [1, 2]
        assert [i.intent_id for i in db.intents()] == [1, 2, 3]
        assert len(db.part_steps()) == 2
        assert db.physical_state().slots == {(0, 0): ("K-1", "occupied")}


def test_json_columns_keep_their_text_for_every_kind_of_value():
    """The fast way to JSON (its own types straight to the encoder) writes what the long way wrote."""
    import dataclasses

    import numpy as np

    from cell.trace.records import _dumps

    @dataclasses.dataclass
    class Spot:
        x_mm: float
        label: str

    assert _dumps([{"angle_deg": 24.0, "ok": True}]) == '[{"angle_deg":24.0,"ok":true}]'
    assert _dumps({"at": Spot(1.5, "a"), "n": np.int64(3), "v": [np.float32(0.5)]}) == (
        '{"at":{"x_mm":1.5,"label":"a"},"n":3,"v":[0.5]}'
    )
    assert _dumps({(1, 2): "t", 3: (None, "ü")}) == '{"(1, 2)":"t","3":[null,"\\u00fc"]}'
    with pytest.raises(TypeError, match="set is not JSON serializable"):
        _dumps({"s": {1}})
    with pytest.raises(ValueError, match="Out of range float"):
        _dumps([float("nan")])
