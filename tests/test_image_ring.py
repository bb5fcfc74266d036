"""Production images (cell.image_ring): reject close-ups and sampled feeder frames kept in a bounded ring on
disk, referenced from the trace DB (schema 4), written off the control loop."""

from __future__ import annotations

import asyncio
import errno
import math
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import sqlalchemy as sa

import cell.image_ring as image_ring
from cell.config import ImagesSection, load_config
from cell.core.packml import State
from cell.image_ring import ALARM_CODE, OVERLAY_SUFFIX, ImageRing
from cell.recipe import load_recipe
from cell.session import open_session
from cell.trace.db import SCHEMA_VERSION, TraceDB
from cell.trace.engine import make_engine, parse_target, upgrade


def _noise(seed: int, side: int = 120) -> np.ndarray:
    # noise does not compress: every PNG is about side^2 bytes
    return np.random.default_rng(seed).integers(0, 256, (side, side), dtype=np.uint8)


def _db_with_parts(path: Path, n: int) -> TraceDB:
    db = TraceDB(path)
    db.start_lot("L", recipe_name="ka-real", recipe_digest="d")
    for _ in range(n):
        db.new_part("L", status="inspected", verdict="reject")
    return db


def _ring_bytes(folder: Path) -> int:
    return sum(p.stat().st_size for p in folder.iterdir() if p.suffix in (".png", ".jpg"))


def test_the_ring_stays_within_its_size_oldest_first_and_the_db_marks_evictions(tmp_path):
    folder = tmp_path / "images"
    folder.mkdir()
    # a pair left by an earlier lot: counted, and the first to go
    old = folder / "20200101T000000.000000-000001-reject_closeup-OLD-1.png"
    old.write_bytes(b"x" * 5000)
    db = _db_with_parts(tmp_path / "t.db", 10)
    one = len(image_ring.encode_image(_noise(0), ".png"))
    max_bytes = int(3.5 * one)
    ring = ImageRing(folder, max_bytes=max_bytes, feeder_every_n=0, trace=db, lot_id="L")
    seen_max = 0
    for i in range(10):
        ring.closeup(f"L-{i + 1}", _noise(i), SimpleNamespace(inspection=None), "reject")
        ring.flush()
        seen_max = max(seen_max, _ring_bytes(folder))
    ring.close()
    assert seen_max <= max_bytes
    assert not old.exists()
    rows = db.images("L")
    assert [r.part_id for r in rows] == [f"L-{i + 1}" for i in range(10)]
    kept = [r for r in rows if r.t_evicted is None]
    assert len(kept) == 3 and [r.part_id for r in kept] == ["L-8", "L-9", "L-10"]
    for r in rows:  # every reference points to an existing file or is marked evicted
        assert (folder / r.path).is_file() == (r.t_evicted is None)
        assert r.kind == "reject_closeup" and r.overlay_path is None
        if r.t_evicted is None:
            assert r.bytes == (folder / r.path).stat().st_size
    by_part = {p.part_id: p.inspection_image_ref for p in db.parts("L")}
    assert all(by_part[r.part_id] == r.path for r in rows)
    assert ring.counts.kept == 10 and ring.counts.evicted == 8 and ring.counts.failed == 0
    db.close()


def test_only_rejects_and_every_nth_feeder_frame_are_kept(tmp_path):
    db = _db_with_parts(tmp_path / "t.db", 2)
    ring = ImageRing(tmp_path / "img", max_bytes=10**8, feeder_every_n=3, trace=db, lot_id="L")
    from vision.identify import identify

    frame = np.full((96, 128), 200, np.uint8)
    view = SimpleNamespace(identification=identify(frame), orientations=(), image_ref="feeder:0")
    for k in range(7):
        ring.feeder_frame(frame, SimpleNamespace(**{**view.__dict__, "image_ref": f"feeder:{k}"}))
    ring.closeup("L-1", _noise(1), SimpleNamespace(inspection=None), "good")
    ring.closeup("L-2", _noise(2), SimpleNamespace(inspection=None), "reject")
    ring.close()
    rows = db.images("L")
    assert [(r.kind, r.frame_ref, r.part_id) for r in rows if r.kind == "feeder"] == [
        ("feeder", "feeder:0", None),
        ("feeder", "feeder:3", None),
        ("feeder", "feeder:6", None),
    ]
    assert [r.part_id for r in rows if r.kind == "reject_closeup"] == ["L-2"]
    for r in rows:
        assert (tmp_path / "img" / r.path).is_file()
    # feeder frames have an overlay (the identification drawn on them), a BGR image
    feeder = [r for r in rows if r.kind == "feeder"]
    assert all(r.overlay_path and r.overlay_path.endswith(OVERLAY_SUFFIX) for r in feeder)
    assert all((tmp_path / "img" / r.overlay_path).is_file() for r in feeder)
    db.close()


def test_handing_an_image_over_never_waits_for_the_disk(tmp_path, monkeypatch):
    gate = threading.Event()
    real = image_ring.write_bytes_atomic

    def slow_disk(path, data):
        gate.wait(10.0)
        return real(path, data)

    monkeypatch.setattr(image_ring, "write_bytes_atomic", slow_disk)
    db = _db_with_parts(tmp_path / "t.db", 30)
    ring = ImageRing(tmp_path / "img", max_bytes=10**8, feeder_every_n=0, trace=db, lot_id="L", queue_size=4)
    t0 = time.perf_counter()
    for i in range(30):
        ring.closeup(f"L-{i + 1}", _noise(i, 32), SimpleNamespace(inspection=None), "reject")
    assert time.perf_counter() - t0 < 1.0  # the writer is stuck, the caller is not
    assert ring.counts.dropped >= 30 - 4 - 1
    gate.set()
    ring.close()
    assert ring.counts.kept + ring.counts.dropped == 30
    assert len(db.images("L")) == ring.counts.kept
    db.close()


def test_a_full_disk_raises_one_alarm_writes_nothing_and_goes_on(tmp_path, monkeypatch):
    def full(path, data):
        raise OSError(errno.ENOSPC, "No space left on device", str(path))

    monkeypatch.setattr(image_ring, "write_bytes_atomic", full)
    db = _db_with_parts(tmp_path / "t.db", 5)
    ring = ImageRing(tmp_path / "img", max_bytes=10**8, feeder_every_n=0, trace=db, lot_id="L")
    for i in range(5):
        ring.closeup(f"L-{i + 1}", _noise(i, 32), SimpleNamespace(inspection=None), "reject")
        ring.flush()
    ring.close()
    alarms = [a for a in db.alarms("L") if a.code == ALARM_CODE]
    assert len(alarms) == 1 and "No space left on device" in alarms[0].message
    assert alarms[0].category == "warning"
    assert ring.counts.failed == 5 and db.images("L") == []
    assert list((tmp_path / "img").iterdir()) == []  # no partial files
    assert all(p.inspection_image_ref is None for p in db.parts("L"))
    db.close()


def test_a_schema_3_trace_gains_the_images_table_in_place(tmp_path):
    path = tmp_path / "v3.db"
    engine = make_engine(parse_target(path))
    with engine.connect() as conn, conn.begin():
        upgrade(conn, cell_id="c", target="0003")
        conn.execute(
            sa.text(
                "INSERT INTO lots(cell_id, lot_id, recipe_name, recipe_digest, t_started)"
                " VALUES ('c', 'OLD', 'ka-real', 'd', 1.0)"
            )
        )
    engine.dispose()
    with TraceDB(path) as db:
        assert db.schema_version == SCHEMA_VERSION >= 4
        assert [lot.lot_id for lot in db.lots()] == ["OLD"]
        db.add_image("OLD", "feeder", "a.png", nbytes=3, frame_ref="feeder:1")
        assert [(r.path, r.frame_ref) for r in db.images("OLD")] == [("a.png", "feeder:1")]


def test_images_section_is_validated():
    with pytest.raises(ValueError, match="max_mb"):
        ImagesSection(dir="x", max_mb=0)
    with pytest.raises(ValueError, match="feeder_every_n"):
        ImagesSection(dir="x", max_mb=10, feeder_every_n=-1)


# ---------------------------------------------------------------------------------------------------- a lot


@pytest.fixture(scope="module")
def sim_files():
    cfg, path = load_config("sim")
    return cfg, path, load_recipe("ka-real")


def _lot(sim_files, tmp_path, images: ImagesSection, parts: int):
    cfg, path, recipe = sim_files
    cfg = cfg.model_copy(
        update={"images": images, "simulation": cfg.simulation.model_copy(update={"defect_rate": 0.5})}
    )
    s = open_session(cfg, path, recipe, db_path=tmp_path / "cell.db", lot_id="LOT-I", parts=parts, seed=3)
    final = asyncio.run(asyncio.wait_for(s.run(), 120.0))
    return s, final


def test_a_lot_keeps_its_reject_closeups_and_sampled_feeder_frames(sim_files, tmp_path):
    folder = tmp_path / "ring"
    s, final = _lot(sim_files, tmp_path, ImagesSection(dir=str(folder), max_mb=200, feeder_every_n=2), 5)
    assert final == State.COMPLETE
    ring = s.controller.images
    with TraceDB(s.db_path, readonly=True) as db:
        parts = db.parts("LOT-I")
        rows = db.images("LOT-I")
    rejects = [p for p in parts if p.verdict == "reject"]
    assert rejects, "a lot at 50 % defects has rejects"
    closeups = {r.part_id: r for r in rows if r.kind == "reject_closeup"}
    assert set(closeups) == {p.part_id for p in rejects}
    for p in rejects:  # the part row points at its close-up, drawn over with the inspection
        r = closeups[p.part_id]
        assert p.inspection_image_ref == r.path
        assert (folder / r.path).is_file() and (folder / r.overlay_path).is_file()
    assert all(p.inspection_image_ref is None for p in parts if p.verdict == "good")
    feeder = [r for r in rows if r.kind == "feeder"]
    assert len(feeder) + ring.counts.dropped >= math.ceil(ring._feeder_seen / 2) >= 1
    assert all((folder / r.path).is_file() and r.frame_ref.startswith("feeder:") for r in feeder)
    assert len(rows) == ring.counts.kept and ring.counts.failed == 0


def test_an_unwritable_image_folder_raises_one_alarm_and_the_lot_completes(sim_files, tmp_path):
    blocker = tmp_path / "not-a-folder"
    blocker.write_text("a file where the ring's folder should be")
    s, final = _lot(
        sim_files, tmp_path, ImagesSection(dir=str(blocker / "ring"), max_mb=10, feeder_every_n=1), 3
    )
    assert final == State.COMPLETE
    with TraceDB(s.db_path, readonly=True) as db:
        alarms = [a for a in db.alarms("LOT-I") if a.code == ALARM_CODE]
        assert len(alarms) == 1 and str(blocker) in alarms[0].message
        assert db.images("LOT-I") == []
        assert len([p for p in db.parts("LOT-I") if p.status == "done"]) == 3
