"""`cell bench cell`'s trace part is written in the batches the controller's own lot writes it in: its commits
and its floor are those of the cell, not of a guess."""

from __future__ import annotations

import collections
import os

import pytest

import cell.trace.writer as writer_module
from cell.bench.cell import FULL_COMMITS_PER_PART, NORMAL_COMMITS_PER_PART, _trace_lot, run_throughput_bench
from cell.logs import configure_logging


@pytest.fixture
def batches(monkeypatch):
    """The names of the calls of each batch the writer commits, in order."""
    seen: list[tuple[str, ...]] = []
    commit = writer_module.TraceCommitter._commit

    def recording(self, db, calls, **kw):
        seen.append(tuple(c[0] for c in calls))
        return commit(self, db, calls, **kw)

    monkeypatch.setattr(writer_module.TraceCommitter, "_commit", recording)
    return seen


@pytest.mark.slow  # a 6-part lot at time scale 0.2: about 10 s
def test_the_bench_part_is_committed_in_the_batches_of_the_controllers_lot(tmp_path, batches):
    configure_logging(os.devnull, level="warning")
    parts = 6
    run_throughput_bench(parts=parts, time_scale=0.2)  # the controller, its look-ahead and simulated devices
    lot = collections.Counter(batches)
    batches.clear()
    w = writer_module.TraceWriter(tmp_path / "bench.db", cell_id="bench", synchronous="NORMAL")
    w.start_lot("B", recipe_name="r", recipe_digest="d" * 64, target_parts=parts)
    pallet = w.load_pallet(parts, 1)
    w.flush()
    before = dict(w.commits)
    batches.clear()
    _trace_lot(w, "B", parts, pallet)
    counted = {level: n - before[level] for level, n in w.commits.items()}
    w.close()
    bench = collections.Counter(tuple(c for c in b if c != "_flush") for b in batches)  # the bench's waits
    # a part's three batches: each the lot's own, about once a part in both (the first part's pick intent and
    # the last part's settle go with the lot's start and end; a loaded machine may split one of the lot's)
    part_batches = [b for b, n in bench.items() if n >= parts - 1]
    assert len(part_batches) == FULL_COMMITS_PER_PART + NORMAL_COMMITS_PER_PART == 3
    for b in part_batches:
        assert lot[b] >= parts - 2, (b, lot.most_common(5))
    assert counted == {"FULL": FULL_COMMITS_PER_PART * parts + 1, "NORMAL": 0}  # + the last part's settle
