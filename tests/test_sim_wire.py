"""The wire-level simulated cell: `cell sim serve` (twin + one simulator process per device) and a lot through
the real adapters with `cell sim lot --config cells/sim-wire.yaml`.

The lot tests make their own network namespace (`cell sim lot` re-executes itself under `unshare -n` as root
and adds 127.0.0.2 to that namespace's lo for the second fake camera); the serve tests make theirs with
`unshare -n` directly. They skip, with the reason, where Aravis is missing or `unshare -n` is not permitted.
"""

from __future__ import annotations

import json
import os
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from cell.cli import main
from cell.recipe import load_recipe
from cell.report.production import build_report

REPO = Path(__file__).resolve().parents[1]
WIRE_CFG = REPO / "cells" / "sim-wire.yaml"
LOCATIONS = ("hopper", "surface", "gripper", "pallet", "reject_bin", "purged", "floor")


def _platform_problem() -> str | None:
    try:
        import gi

        gi.require_version("Aravis", "0.8")
        from gi.repository import Aravis  # noqa: F401
    except (ImportError, ValueError) as exc:
        return f"Aravis is not available ({exc})"
    from cell.sim.wire_cell import private_netns_problem

    return private_netns_problem()


@pytest.fixture(scope="module")
def netns_ok():
    problem = _platform_problem()
    if problem:
        pytest.skip(f"wire-level cell cannot run here: {problem}")


@pytest.fixture
def wire_cfg(tmp_path: Path) -> Path:
    """cells/sim-wire.yaml with a twin socket of this test's own (the path is shared across namespaces)."""
    data = yaml.safe_load(WIRE_CFG.read_text())
    data["simulation"]["twin_socket"] = str(tmp_path / "twin.sock")
    data["simulation"]["time_scale"] = 0.0
    path = tmp_path / "sim-wire.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def _gone(pid: int) -> bool:
    """No such process (a zombie waiting for a reaper that is not ours counts as gone)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (FileNotFoundError, ProcessLookupError):
        return True
    return fields[0] == "Z"


def _wait_gone(pids, timeout_s: float = 10.0) -> list[int]:
    deadline = time.monotonic() + timeout_s
    left = list(pids)
    while left and time.monotonic() < deadline:
        left = [p for p in left if not _gone(p)]
        if left:
            time.sleep(0.1)
    return left


def _lot(cfg: Path, tmp_path: Path, *extra: str, timeout_s: float = 240.0) -> tuple[int, dict, str]:
    cmd = [
        sys.executable,
        "-m",
        "cell",
        "sim",
        "lot",
        "--config",
        str(cfg),
        "--db",
        str(tmp_path / "cell.db"),
        "--log-dir",
        str(tmp_path / "logs"),
        "--json",
        *extra,
    ]
    p = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=timeout_s)
    lines = [ln for ln in p.stdout.strip().splitlines() if ln.strip()]
    assert len(lines) == 1, (
        f"--json prints exactly one JSON object, got {p.stdout!r}\nstderr: {p.stderr[-2000:]}"
    )
    return p.returncode, json.loads(lines[0]), p.stderr


def _pids(outcome: dict) -> list[int]:
    return [*outcome["endpoints"]["pids"].values(), outcome["serve"]["pid"], outcome["run_pid"]]


@pytest.mark.gige
@pytest.mark.slow  # a long lot: the whole suite (CI) runs it, the quick loop does not
def test_full_lot_of_50_parts_through_the_real_adapters(netns_ok, wire_cfg, tmp_path):
    rc, o, err = _lot(wire_cfg, tmp_path, "--parts", "50", "--lot", "WIRE-50", "--timeout-s", "150")
    # a run that times out while Suspended on PALLET_FULL means nobody exchanged the pallet: the session must
    # give a wire-level cell the twin's operator (cell.sim.wire_cell.twin_pallet_operator)
    assert rc == 0, f"run did not complete (timed out: {o['timed_out']}): {o.get('run')}\n{err[-3000:]}"
    assert not o["timed_out"] and o["run"]["end_state"] == "Complete"

    # the trace: 50 parts (a pallet of 40 is exchanged once), each with exactly one record and a final verdict
    with sqlite3.connect(tmp_path / "cell.db") as db:
        rows = db.execute("SELECT part_id, verdict FROM parts WHERE lot_id = 'WIRE-50'").fetchall()
    assert len(rows) == 50 and len({r[0] for r in rows}) == 50
    verdicts = [r[1] for r in rows]
    good, reject = verdicts.count("good"), verdicts.count("reject")
    assert good + reject == 50
    report = build_report(tmp_path / "cell.db", "WIRE-50")
    assert (report.parts, report.good, report.reject, report.lost) == (50, good, reject, 0)

    # the twin (hidden truth in the serve process): every washer somewhere, each traced part where the trace says
    twin = o["twin"]
    assert twin["ok"] is True
    assert sum(twin[k] for k in LOCATIONS) == twin["total"] == 400
    assert twin["pallet"] == good and twin["reject_bin"] == reject
    assert twin["gripper"] == 0 and twin["floor"] == 0
    pallet = load_recipe("ka-real").pallet
    assert twin["pallets_done"] == (good - 1) // (pallet.rows * pallet.cols), (
        "the operator exchanged full pallets"
    )

    # clean shut-down: every simulator stopped on request, no process left, the twin socket removed
    final = o["serve"]["final"]
    assert o["serve"]["exit_code"] == 0
    assert {name: c["exit_code"] for name, c in final["children"].items()} == dict.fromkeys(
        ("inspection_camera", "feeder_camera", "io", "robot", "feeder"), 0
    )
    assert final["twin_socket_removed"] and not (tmp_path / "twin.sock").exists()
    assert _wait_gone(_pids(o), 5.0) == []


@pytest.mark.gige
@pytest.mark.slow  # the whole suite (CI) runs it; the quick loop does not
def test_feeder_servo_error_injected_on_the_wire_aborts_the_run(netns_ok, wire_cfg, tmp_path):
    rc, o, err = _lot(
        wire_cfg,
        tmp_path,
        "--parts",
        "5",
        "--lot",
        "WIRE-FAULT",
        "--timeout-s",
        "60",
        "--inject",
        'feeder={"cmd": "servo_error", "motor": 2}',
    )
    assert not o["timed_out"], "an aborted run must end by itself"
    assert rc == 1 and o["run_exit_code"] == 1
    assert o["run"]["end_state"] == "Aborted"
    with sqlite3.connect(tmp_path / "cell.db") as db:
        alarms = db.execute("SELECT code, message FROM alarms WHERE lot_id = 'WIRE-FAULT'").fetchall()
    assert any(code == "DEVICE_FAULT" and "m23" in msg and "feeder" in msg for code, msg in alarms), alarms
    assert o["twin"]["ok"] is True and o["twin"]["gripper"] == 0
    assert _wait_gone(_pids(o), 5.0) == []


def _serve_in_netns(cfg: Path, tmp_path: Path) -> subprocess.Popen:
    setup = 'ip link set lo up && ip addr add 127.0.0.2/8 dev lo && exec "$@"'
    cmd = [
        "unshare",
        "--net",
        "--",
        "sh",
        "-c",
        setup,
        "sh",
        sys.executable,
        "-m",
        "cell",
        "sim",
        "serve",
        "--config",
        str(cfg),
        "--log-dir",
        str(tmp_path / "logs"),
    ]
    return subprocess.Popen(
        cmd,
        cwd=REPO,
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
        bufsize=1,
    )


@pytest.mark.slow  # `cell sim serve` started and stopped as a process: about 4 s
@pytest.mark.gige
def test_serve_stops_every_simulator_on_sigterm_and_removes_the_socket(netns_ok, wire_cfg, tmp_path):
    proc = _serve_in_netns(wire_cfg, tmp_path)
    try:
        ready = json.loads(proc.stdout.readline())
        assert ready["ready"] and set(ready["pids"]) == {
            "feeder",
            "robot",
            "io",
            "feeder_camera",
            "inspection_camera",
        }
        assert ready["feeder"]["url"] == "socket://127.0.0.1:4001" and ready["robot"]["port"] == 1234
        assert ready["inspection_camera"]["device_id"] == "Aravis-Fake-INSPECT"
        assert (tmp_path / "twin.sock").exists()
        # the console answers a knob and a twin query while serving
        proc.stdin.write('feeder {"cmd": "status"}\ntwin\n')
        proc.stdin.flush()
        knob, twin = json.loads(proc.stdout.readline()), json.loads(proc.stdout.readline())
        assert knob["device"] == "feeder" and knob["ok"] and knob["initialized"] is False
        assert twin["ok"] and twin["hopper"] == twin["total"] == 400
        proc.send_signal(signal.SIGTERM)
        final = json.loads(proc.stdout.readline())
        assert proc.wait(30) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert final["stopped"] and all(c["exit_code"] == 0 for c in final["children"].values())
    assert not (tmp_path / "twin.sock").exists()
    assert _wait_gone(ready["pids"].values(), 5.0) == []


@pytest.mark.slow  # `cell sim serve` started and killed as a process: about 3 s
@pytest.mark.gige
def test_a_killed_serve_leaves_no_simulator_behind(netns_ok, wire_cfg, tmp_path):
    proc = _serve_in_netns(wire_cfg, tmp_path)
    try:
        ready = json.loads(proc.stdout.readline())
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert _wait_gone(ready["pids"].values(), 10.0) == [], "simulators outlived their serve process"


# ----------------------------------------------------------------------------- no devices needed


def test_endpoints_lists_one_simulator_per_device_on_the_configured_ports(capsys):
    assert main(["sim", "endpoints", "--config", str(WIRE_CFG), "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    by_name = {c["name"]: c for c in d["children"]}
    assert list(by_name) == ["feeder", "robot", "io", "feeder_camera", "inspection_camera"]
    assert by_name["feeder"]["args"][:2] == ["--tcp", "4001"]
    assert by_name["robot"]["args"][:2] == ["--port", "1234"]
    assert by_name["io"]["args"][:2] == ["--port", "5020"]
    assert by_name["inspection_camera"]["args"][:2] == ["--ip", "127.0.0.2"]
    assert all("--twin" in c["args"] for c in d["children"]) and d["problems"] == []


def test_serve_refuses_the_in_process_cell_naming_the_field(capsys):
    assert main(["sim", "serve", "--config", str(REPO / "cells" / "sim.yaml")]) == 2
    err = capsys.readouterr().err
    assert "sim.yaml" in err and "devices.feeder.kind" in err


def test_serve_refuses_adapters_that_would_miss_their_simulator(tmp_path, capsys):
    data = yaml.safe_load(WIRE_CFG.read_text())
    data["devices"]["robot"]["port"] = 4321
    cfg = tmp_path / "bad.yaml"
    cfg.write_text(yaml.safe_dump(data))
    assert main(["sim", "endpoints", "--config", str(cfg)]) == 2
    err = capsys.readouterr().err
    assert "bad.yaml" in err and "devices.robot" in err and "4321" in err and "robot_port" in err


@pytest.mark.parametrize("spec", ["printer={}", "feeder=not json", "feeder", "io="])
def test_lot_refuses_a_bad_injection(spec, capsys):
    assert main(["sim", "lot", "--config", str(WIRE_CFG), "--inject", spec]) == 2
    assert "--inject" in capsys.readouterr().err


def test_loopback_setup_refuses_a_namespace_it_did_not_make(monkeypatch):
    from cell.sim.wire_cell import NETNS_ENV, WireSimError, netns_inode, setup_private_loopback

    monkeypatch.delenv(NETNS_ENV, raising=False)
    with pytest.raises(WireSimError, match="did not create"):
        setup_private_loopback(["127.0.0.2"])
    monkeypatch.setenv(NETNS_ENV, str(netns_inode()))  # "made by us" but it is this very namespace
    with pytest.raises(WireSimError, match="did not create"):
        setup_private_loopback(["127.0.0.2"])


@pytest.mark.gige
@pytest.mark.slow  # a long lot: the whole suite (CI) runs it, the quick loop does not
def test_two_lots_in_a_row_against_one_served_cell_keep_the_pallet(netns_ok, wire_cfg, tmp_path):
    """The second lot continues on the pallet the first one left: no washer on the floor, no slot twice, and
    the trace DB's pallet map is the twin's."""
    rc, o, err = _lot(
        wire_cfg, tmp_path, "--parts", "25", "--lots", "2", "--lot", "TWO", "--timeout-s", "150"
    )
    assert rc == 0, f"{[r['run'] for r in o.get('runs', [])]}\n{err[-3000:]}"
    assert [r["run"]["end_state"] for r in o["runs"]] == ["Complete", "Complete"]
    twin = o["twin"]
    assert twin["floor"] == 0 and twin["gripper"] == 0
    from cell.trace import TraceDB

    with TraceDB(tmp_path / "cell.db", readonly=True) as db:
        db_slots = sorted(list(k) for k in db.pallet_map())
        parts = db.parts()
    assert db_slots == twin["pallet_slots"]
    assert len(db_slots) == len({tuple(k) for k in db_slots}) == twin["pallet"]
    assert len(parts) == 50 and twin["pallet"] + twin["reject_bin"] == 50
    assert {p for p, _r, _c in map(tuple, db_slots)} == {1, 2}  # 50 parts on a 40-slot pallet: one exchange


@pytest.mark.gige
@pytest.mark.slow  # a wire lot: the whole suite (CI) runs it, the quick loop does not
def test_a_lot_with_cellserver_run_by_the_v_plus_interpreter_as_the_robot(netns_ok, wire_cfg, tmp_path):
    """simulation.robot_server: interpreter - the shipped cellserver.V2 is the robot's TCP server; the lot
    completes and the twin's washers are where the trace DB says."""
    data = yaml.safe_load(wire_cfg.read_text())
    data["simulation"]["robot_server"] = "interpreter"
    wire_cfg.write_text(yaml.safe_dump(data, sort_keys=False))
    rc, o, err = _lot(wire_cfg, tmp_path, "--parts", "20", "--lot", "VM-20", "--timeout-s", "150")
    assert rc == 0, f"{o.get('run')}\n{err[-3000:]}"
    assert o["run"]["end_state"] == "Complete" and o["run"]["parts"] == 20
    twin = o["twin"]
    assert twin["ok"] and twin["floor"] == 0 and twin["gripper"] == 0
    from cell.trace import TraceDB

    with TraceDB(tmp_path / "cell.db", readonly=True) as db:
        db_slots = sorted(list(k) for k in db.pallet_map())
        parts = db.parts()
    assert db_slots == twin["pallet_slots"] and len(db_slots) == twin["pallet"] == o["run"]["good"]
    assert len(parts) == 20 and twin["pallet"] + twin["reject_bin"] == 20
    assert o["serve"]["final"]["children"]["robot"]["exit_code"] == 0
