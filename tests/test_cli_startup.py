"""`cell --help` loads only the command line itself: no numerical, database or vision library (each group's
module loads when that group is chosen); `cell report` reads through the bare DB-API driver of its DB only (no
SQLAlchemy, no structlog: they take longer to load than a report's query)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

HEAVY = ("sqlalchemy", "sklearn", "cv2", "matplotlib", "numpy", "scipy", "structlog", "pymodbus", "asyncua")


def _imported(*args: str) -> set[str]:
    """Top-level packages `python -X importtime -m cell ARGS` imports."""
    run = subprocess.run(
        [sys.executable, "-X", "importtime", "-m", "cell", *args], capture_output=True, text=True, timeout=60
    )
    names = set()
    for line in run.stderr.splitlines():
        if line.startswith("import time:") and "|" in line:
            names.add(line.rsplit("|", 1)[1].strip().split(".")[0])
    return names, run


def test_help_imports_no_heavy_library():
    names, run = _imported("--help")
    assert run.returncode == 0 and "COMMAND" in run.stdout
    assert names.isdisjoint(HEAVY), sorted(names & set(HEAVY))
    for group in ("run", "report", "vision", "sim"):  # every group is still listed
        assert group in run.stdout


@pytest.mark.parametrize("group", ["packml", "recipe"])
def test_a_group_loads_what_it_needs_only(group):
    names, run = _imported(group, "--help")
    assert run.returncode == 0, run.stderr[-500:]
    assert "sklearn" not in names and "matplotlib" not in names


@pytest.mark.parametrize(
    "args",
    [
        ("--group-by", "cell"),
        ("--cell", "all", "--lot", "L1", "--json"),
        ("--cell", "A", "--group-by", "cell"),
    ],
)
def test_a_report_loads_its_driver_only(trace_db, args):
    from cell.trace import TraceDB

    with TraceDB(trace_db, cell_id="A") as db:
        lot = db.start_lot("L1", recipe_name="r", recipe_digest="d", ideal_cycle_s=6.0, t=1_800_000_000.0)
        db.new_part(lot, verdict="good")
    names, run = _imported("report", "--db", trace_db, *args)
    assert run.returncode == 0, run.stderr[-500:]
    if "--json" in args:  # the lot's detail: its one good part
        out = json.loads(run.stdout)
        assert (out["lot_ids"], out["parts"], out["good"]) == (["L1"], 1, 1)
    else:  # cell A: cells, lots, parts, good
        assert run.stdout.splitlines()[1].split()[:5] == ["A", "A", "1", "1", "1"]
    assert names.isdisjoint(HEAVY), sorted(names & set(HEAVY))
    driver, other = ("psycopg", "sqlite3") if "://" in trace_db else ("sqlite3", "psycopg")
    assert driver in names and other not in names


def test_an_unknown_group_is_one_line_and_exit_2():
    run = subprocess.run([sys.executable, "-m", "cell", "nosuch"], capture_output=True, text=True, timeout=60)
    assert run.returncode == 2
    assert "invalid choice: 'nosuch'" in run.stderr
