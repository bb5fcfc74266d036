"""The fault matrix on the in-process simulated cell: each row's fault ends in a defined state with a named
alarm, Clear/Reset/Start finishes the lot, and the twin and the trace agree on every washer."""

from __future__ import annotations

import pytest

from cell.faults.inproc import cell_files, default_workers, run_rows_inproc
from cell.faults.matrix import judge, rows, sample


@pytest.fixture(scope="module")
def files():
    return cell_files()


def _run(todo, files=None, workers=1):
    failed = []
    for row, o in run_rows_inproc(todo, workers=workers, files=files):
        v = judge(row, o)
        if not v.passed:
            failed.append((row.key, v.reasons, o.alarms))
    return failed


def test_a_sample_of_the_matrix_passes(files):
    todo = sample(rows()[0], 10)
    assert _run(todo, files) == []


@pytest.mark.slow  # ~40-70 s on 2 cores (a pool of processes; `cell faults matrix` prints the time): CI runs it
def test_the_whole_in_process_matrix_passes():
    todo, _ = rows()
    assert len(todo) >= 150
    assert _run(todo, workers=default_workers()) == []


def test_a_killed_feeder_before_start_is_named_not_no_lot(tmp_path, capsys):
    """The issue's finding: a restart with the feeder gone exited 2 with 'no lot'. Now: exit 1 naming it."""
    from cell.cli import main

    plan = tmp_path / "p.yaml"
    plan.write_text(
        "faults: [{device: feeder, kind: killed, trigger: {on_command: init}, params: {duration_s: 60}}]"
    )
    rc = main(
        [
            "run",
            "--sim",
            "--parts",
            "1",
            "--faults",
            str(plan),
            "--db",
            str(tmp_path / "c.db"),
            "--quiet",
            "--log",
            str(tmp_path / "l.jsonl"),
        ]
    )
    err = capsys.readouterr().err
    assert rc == 1, err
    assert "never started" in err and "feeder" in err and "DEVICE_DISCONNECTED" in err and "no lot" not in err
