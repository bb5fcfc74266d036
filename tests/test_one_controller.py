"""One controller per cell: a second controller or an offline action for a held cell is refused with one line naming
the holder, before it touches the trace; a lease left by a dead process is taken over; other cells of the same DB
are not held; on a plant server an advisory lock per cell keeps two PCs apart."""

from __future__ import annotations

import json
import os
import signal
import sqlite3
import subprocess
import sys
from pathlib import Path

import pytest

from cell.cell_lock import CONTROLLER, controller_lease, hold_cell, lock_path
from cell.cli import EXIT_CELL_BUSY, main
from cell.errors import CellBusy
from cell.logs import lot_log_path
from cell.trace import TraceDB, resolve

REPO = Path(__file__).resolve().parents[1]
SCENARIO = REPO / "tests" / "two_controllers_scenario.py"


def _sim_db(tmp_path: Path) -> Path:
    db = tmp_path / "cell.db"
    with TraceDB(db, cell_id="sim") as t:
        t.start_lot("L", recipe_name="ka-real", recipe_digest="d")
        t.load_pallet(5, 8)
    return db


def test_a_held_cell_refuses_a_second_holder_and_offline_actions_naming_the_holder(tmp_path, capsys):
    db = _sim_db(tmp_path)
    where = resolve(db, cell_id="sim")
    with hold_cell(where, CONTROLLER, lease=True) as held:
        assert held.stale is None and lock_path(db, "sim").is_file()
        holder, age_s = controller_lease(where)
        assert (holder.pid, holder.what) == (os.getpid(), CONTROLLER) and 0 <= age_s < 5
        with pytest.raises(CellBusy) as info:
            hold_cell(where, CONTROLLER, lease=True)
        assert f"cell sim is held by pid {os.getpid()} on " in str(info.value) and "since" in str(info.value)
        capsys.readouterr()
        for action in (
            ["pallet"],
            ["bin"],
            ["hopper"],
            ["close", "L", "--reason", "r"],
            ["confirm", "X", "--gone"],
        ):
            assert main(["lot", *action, "--db", str(db)]) == EXIT_CELL_BUSY
            err = capsys.readouterr().err
            assert err.count("\n") == 1 and f"pid {os.getpid()}" in err and "its controller is running" in err
        assert main(["lot", "status", "--db", str(db)]) == 0  # reading is never refused
        assert f"controller  pid {os.getpid()} on" in capsys.readouterr().out
        with hold_cell(resolve(db, cell_id="sim-wire"), CONTROLLER, lease=True):
            pass  # another cell of the same DB is not held
    with TraceDB(db, cell_id="sim", readonly=True) as t:
        assert t.operator_actions() == [] and t.physical_state().pallet_id == 1, "nothing written behind it"
        assert [lot.end_state for lot in t.lots()] == [None]
    assert controller_lease(where) is None, "a released hold leaves no lease"
    assert main(["lot", "pallet", "--db", str(db)]) == 0  # no controller: the same path as before


def test_a_lease_left_by_a_killed_process_is_taken_over(tmp_path, capsys):
    db = _sim_db(tmp_path)
    code = (
        "import sys, time; from cell.cell_lock import hold_cell; from cell.trace.where import resolve\n"
        f"h = hold_cell(resolve({str(db)!r}, cell_id='sim'), 'cell run', lease=True)\n"
        "print('held', flush=True); time.sleep(60)\n"
    )
    p = subprocess.Popen([sys.executable, "-c", code], cwd=REPO, stdout=subprocess.PIPE, text=True)
    assert "held\n" in iter(p.stdout.readline, ""), "the child did not hold the cell"
    with pytest.raises(CellBusy, match=f"pid {p.pid} "):
        hold_cell(resolve(db, cell_id="sim"), CONTROLLER, lease=True)
    p.send_signal(signal.SIGKILL)
    p.wait(10)
    assert controller_lease(resolve(db, cell_id="sim"))[0].pid == p.pid  # the dead process's lease stays
    with sqlite3.connect(db) as conn:  # a minute later, unrenewed
        conn.execute("UPDATE leases SET t_heartbeat = t_heartbeat - 60")
    capsys.readouterr()
    assert main(["lot", "status", "--db", str(db), "--json"]) == 0
    c = json.loads(capsys.readouterr().out)["controller"]
    assert c["pid"] == p.pid and not c["renewed"] and c["heartbeat_age_s"] >= 60
    with hold_cell(resolve(db, cell_id="sim"), CONTROLLER, lease=True) as held:
        assert held.stale is not None and held.stale.pid == p.pid
        assert controller_lease(resolve(db, cell_id="sim"))[0].pid == os.getpid()


def test_one_log_per_cell_and_lot():
    assert lot_log_path("sim", "L1") == Path("out/logs/sim-L1.jsonl")
    assert lot_log_path("sim", "L1") != lot_log_path("sim-wire", "L1")


def test_two_cell_pcs_on_one_server_are_kept_apart_by_the_advisory_lock(pg_url, tmp_path, capsys):
    assert main(["db", "upgrade", "--db", pg_url, "--cell", "press-7"]) == 0
    first = resolve(pg_url, cell_id="press-7", trace_cfg=None)
    first = type(first)(first.target, "press-7", tmp_path / "pc1" / "spool.db")
    second = type(first)(first.target, "press-7", tmp_path / "pc2" / "spool.db")  # another PC: its own spool
    with hold_cell(first, CONTROLLER, lease=True):
        with pytest.raises(CellBusy) as info:
            hold_cell(second, CONTROLLER, lease=True)
        assert f"pid {os.getpid()} on " in str(info.value) and "(cell run)" in str(info.value)
        other = type(first)(first.target, "press-8", tmp_path / "pc3" / "spool.db")
        hold_cell(other, CONTROLLER, lease=True).release()  # another cell on the server is free
    with hold_cell(second, CONTROLLER, lease=True):  # released: the other PC may now run the cell
        pass
    # a role the server does not know: one line, no traceback
    url = pg_url.replace("://cell@", "://missing-role@", 1)
    assert "missing-role" in url
    capsys.readouterr()
    assert main(["db", "version", "--db", url]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and 'role "missing-role" does not exist' in err and "Traceback" not in err


def _scenario(mode: str, tmp_path: Path, trials: int, parts: int, end: str) -> dict:
    """One trial here: lot A is stopped (SIGTERM) once the second run and the offline action were refused, which
    keeps the suite quick; the count of completed lots is run by hand (``python tests/two_controllers_scenario.py
    inproc|wire out/two 20``)."""
    p = subprocess.run(
        [sys.executable, str(SCENARIO), mode, str(tmp_path / "work"), str(trials), str(parts), end],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert p.returncode == 0, p.stderr[-3000:]
    out = json.loads(p.stdout.strip().splitlines()[-1])
    assert out["trials"] == trials and out["takeovers"] == out["a_ended_first"] == 0, json.dumps(out)[:3000]
    assert out["refused"] == out["ended_as_they_should"] == out["twin_equals_db"] == trials
    for r in out["results"]:
        for second in r["second"].values():
            assert second["exit_code"] == EXIT_CELL_BUSY and second["stderr_lines"] == 1, second
            assert f"pid {r['a_pid']} " in second["stderr"][0], second
    return out


@pytest.mark.slow  # two cell run processes and a served twin: tens of seconds
def test_two_cell_runs_on_one_db_in_process_devices(tmp_path):
    _scenario("inproc", tmp_path, trials=1, parts=500, end="stop")


@pytest.mark.gige
@pytest.mark.slow
def test_two_cell_runs_on_one_db_over_the_wire(tmp_path):
    from tests.test_sim_wire import _platform_problem

    problem = _platform_problem()
    if problem:
        pytest.skip(f"wire-level cell cannot run here: {problem}")
    _scenario("wire", tmp_path, trials=1, parts=500, end="stop")


def test_a_server_away_at_start_does_not_stop_the_cell(tmp_path):
    from cell.trace import CellTrace, parse_target

    where = CellTrace(parse_target("postgresql://cell@127.0.0.1:1/trace"), "press-7", tmp_path / "spool.db")
    with hold_cell(where, CONTROLLER, lease=True) as held:  # the OS lock beside the spool holds the cell
        assert held.stale is None and lock_path(tmp_path / "spool.db", "press-7").is_file()
        with pytest.raises(CellBusy, match="cell press-7 is held by pid"):
            hold_cell(where, CONTROLLER)


def test_a_symlink_in_place_of_the_lock_file_is_refused_in_one_line(tmp_path, capsys):
    db = _sim_db(tmp_path)
    target = tmp_path / "elsewhere"
    lock_path(db, "sim").symlink_to(target)
    assert main(["lot", "bin", "--db", str(db)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "lock file" in err and not target.exists()
