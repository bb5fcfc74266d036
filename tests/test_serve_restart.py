"""`cell serve` as systemd runs it: an order queued with `cell lot start`, SIGTERM mid-lot (the Stop path, exit
143), a restart that finds the order, waits for the operator's Reset and resumes the lot; the twin (served by
`cell sim twin`, so it outlives the cell process) and the trace agree after each; and the unit file as
systemd-analyze verifies it."""

from __future__ import annotations

import os
import re
import shutil
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest
from test_restart import REPO, assert_twin_equals_db, parts_done, served  # noqa: F401 - served: a fixture

CELL = [sys.executable, "-m", "cell"]


def _serve(cfg, db):
    proc = subprocess.Popen(
        [
            *CELL,
            "serve",
            "--config",
            str(cfg),
            "--db",
            str(db),
            "--hmi",
            "127.0.0.1:0",
            "--log",
            str(db) + ".log",
        ],
        cwd=REPO,
        stdin=subprocess.PIPE,
        stderr=subprocess.PIPE,
        stdout=subprocess.DEVNULL,
        text=True,
    )
    for line in proc.stderr:
        m = re.match(r"serving hmi: (\S+)", line)
        if m:
            return proc, m.group(1)
    raise AssertionError(f"cell serve did not serve (exit {proc.wait(5)})")


def _order_state(db, lot: str) -> str | None:
    with sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=2.0) as conn:
        row = conn.execute("SELECT state FROM orders WHERE lot_id=?", (lot,)).fetchone()
    return row[0] if row else None


def _until(pred, timeout_s: float, what: str) -> None:
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if pred():
            return
        time.sleep(0.1)
    raise AssertionError(f"{what} not reached in {timeout_s} s")


@pytest.mark.slow  # two service processes and a 12-part lot
def test_sigterm_mid_lot_stops_and_the_restart_resumes_after_reset(served, tmp_path):  # noqa: F811
    cfg, twin = served
    db = tmp_path / "cell.db"
    proc, url = _serve(cfg, db)
    env = {**os.environ, "CELL_PASSWORD": "operator"}
    start = [*CELL, "lot", "start", "--url", url, "--user", "operator", "--lot", "L1", "--recipe", "ka-real"]
    r = subprocess.run(
        [*start, "--quantity", "12"], cwd=REPO, env=env, capture_output=True, text=True, timeout=60
    )
    assert r.returncode == 0 and "order 1 queued: lot L1" in r.stdout, r.stderr
    r = subprocess.run(
        [*start, "--quantity", "4"], cwd=REPO, env=env, capture_output=True, text=True, timeout=60
    )
    assert r.returncode == 2 and "L1 is already a lot or an order" in r.stderr, r.stderr
    moves = twin.motions()
    time.sleep(0.5)
    assert twin.motions() == moves and parts_done(db) == 0  # nothing moves before the operator's Reset
    proc.stdin.write("reset\n")
    proc.stdin.flush()
    _until(lambda: parts_done(db) >= 3, 120, "3 parts done")
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(60) == 128 + signal.SIGTERM
    assert_twin_equals_db(twin, db)
    done = parts_done(db)
    assert 3 <= done < 12 and _order_state(db, "L1") == "running"

    proc, url = _serve(cfg, db)  # as systemd's Restart= would
    moves = twin.motions()
    time.sleep(1.0)
    assert parts_done(db) == done and twin.motions() == moves  # the restart waits for the operator's Reset
    proc.stdin.write("reset\n")
    proc.stdin.flush()
    _until(lambda: _order_state(db, "L1") == "complete", 120, "order L1 complete")
    proc.stdin.write("quit\n")
    proc.stdin.flush()
    assert proc.wait(30) == 0
    books = assert_twin_equals_db(twin, db)
    assert parts_done(db) == 12 and books["floor"] == 0


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="needs systemd-analyze (systemd)")
def test_the_unit_file_passes_systemd_analyze_verify(tmp_path):
    """systemd's own check of deploy/washer-cell@.service, as an instance; the ExecStart binary is this
    checkout's `cell` (the unit names the cell PC's install path, which this machine has not), the rest as
    shipped. The clean stop's exit status is the one `cell serve` gives on SIGTERM (the test above)."""
    unit = (REPO / "deploy" / "washer-cell@.service").read_text()
    installed = "/opt/washer-cell/.venv/bin/cell"
    assert f"ExecStart={installed} serve --config /etc/washer-cell/%i.yaml" in unit
    assert "KillSignal=SIGTERM" in unit and f"SuccessExitStatus={128 + signal.SIGTERM}" in unit
    here = tmp_path / "washer-cell@lab.service"
    here.write_text(unit.replace(installed, str(Path(sys.executable).parent / "cell")))
    r = subprocess.run(["systemd-analyze", "verify", str(here)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and r.stderr == "", r.stderr
