"""`cell bench soak` runs (a few parts here; the 2000-part soak is run by hand) and prints its RSS curve, the
growth after warm-up and the state of the OPC UA session; and the curve's summary is what its numbers say."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from cell.bench.soak import summarise

REPO = Path(__file__).resolve().parents[1]


def test_the_growth_is_judged_after_the_warm_up():
    curve = [(0.0, 0, 300.0), (5.0, 10, 400.0), (10.0, 20, 404.0), (15.0, 40, 430.0), (20.0, 50, 410.0)]
    out = summarise(curve, parts=100, warmup_pct=10)
    assert out["warmup_parts"] == 10 and out["rss_warm_mb"] == 400.0  # the climb to 400 is warm-up
    assert out["growth_pct"] == 7.5 and out["end_growth_pct"] == 2.5 and out["flat"] is False
    assert summarise(curve[:4], parts=100, warmup_pct=10)["flat"] is False
    assert summarise(curve[:3], parts=100, warmup_pct=10)["flat"] is True
    assert summarise(curve[:1], parts=100, warmup_pct=10)["flat"] is None  # too short to judge


@pytest.mark.slow  # a served cell, node-opcua's session and a few parts: seconds
@pytest.mark.skipif(
    shutil.which("node") is None or not (REPO / "tests/opcua_client/node_modules/node-opcua-client").is_dir(),
    reason="needs node-opcua: node and tests/opcua_client/node_modules (sh scripts/setup.sh)",
)
def test_the_soak_command_runs_a_few_parts_and_prints_its_curve():
    args = [sys.executable, "-m", "cell", "bench", "soak", "--parts", "5", "--sample-s", "0.2"]
    run = subprocess.run(args, cwd=REPO, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-2000:]
    lines = run.stdout.splitlines()
    assert lines[0].split() == ["t_s", "parts", "rss_mib"]
    rows = [line.split() for line in lines[1:] if line[:1] == " " or line[:1].isdigit()]
    assert len(rows) >= 2 and all(len(r) == 3 and 50 < float(r[2]) < 4000 for r in rows), lines
    assert [int(r[1]) for r in rows] == sorted(int(r[1]) for r in rows)  # parts done only grow
    text = run.stdout
    assert "parts_done: 5" in text and "end_state: Complete" in text
    assert "'session_up_at_end': True" in text and "'subscription_up_at_end': True" in text
    assert "flat:" in text and "'login': 'HTTP/1.1 303 See Other'" in text, text[-1500:]
