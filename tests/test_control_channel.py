"""The simulators' control ports take knobs and shutdown only with the run's token, and bind loopback."""

from __future__ import annotations

import json
import os
import socket
import stat
from pathlib import Path

import pytest
from sim_process import start_simulator

from sim_adapters.anyfeed_sim import AnyfeedSim, _Pending
from sim_adapters.control_channel import REFUSED, send_control, write_token_file

REPO = Path(__file__).resolve().parents[1]


def _raw(port: int, line: bytes) -> list[str]:
    """Every reply line until the simulator closes the connection."""
    with socket.create_connection(("127.0.0.1", port), timeout=5) as s:
        s.sendall(line + b"\n" + json.dumps({"cmd": "status"}).encode() + b"\n")
        return s.makefile("r").read().splitlines()


@pytest.fixture(scope="module")
def vplus(tmp_path_factory):
    token_file = tmp_path_factory.mktemp("ctl") / "vplus.token"
    proc, ready = start_simulator(
        "vplus_sim", "--port", "0", "--time-scale", "0", "--control-token-file", str(token_file)
    )
    try:
        yield proc, ready, token_file
    finally:
        proc.terminate()
        proc.wait(10)


@pytest.mark.parametrize(
    "line",
    [
        json.dumps({"cmd": "shutdown"}).encode(),
        json.dumps({"cmd": "estop", "on": True, "token": "0" * 32}).encode(),
        json.dumps({"cmd": "shutdown", "token": None}).encode(),
        b"not json",
    ],
    ids=["no-token", "wrong-token", "null-token", "garbage"],
)
def test_vplus_control_without_the_token_is_refused_and_changes_nothing(vplus, line):
    proc, ready, _ = vplus
    assert _raw(ready["control_port"], line) == [json.dumps(REFUSED)]  # and the connection is closed
    assert proc.poll() is None, "the simulator was shut down without the token"
    status = send_control(ready["control_port"], ready["control_token"], {"cmd": "status"})
    assert status["ok"] and status["estop"] is False


def test_vplus_token_is_per_run_in_the_ready_line_and_a_private_file(vplus):
    _, ready, token_file = vplus
    token = ready["control_token"]
    assert len(token) == 32 and token_file.read_text().strip() == token
    assert stat.S_IMODE(token_file.stat().st_mode) == 0o600
    assert send_control(ready["control_port"], token, {"cmd": "estop", "on": True})["estop"] is True
    assert send_control(ready["control_port"], token, {"cmd": "estop", "on": False})["estop"] is False


def test_vplus_shutdown_with_the_token_stops_and_removes_its_token_file(tmp_path):
    token_file = tmp_path / "t"
    proc, ready = start_simulator(
        "vplus_sim", "--port", "0", "--time-scale", "0", "--control-token-file", str(token_file)
    )
    try:
        other, other_ready = start_simulator("vplus_sim", "--port", "0")  # a second run gets another token
        try:
            assert other_ready["control_token"] != ready["control_token"]
        finally:
            other.terminate()
            other.wait(10)
        assert send_control(ready["control_port"], ready["control_token"], {"cmd": "shutdown"}) == {
            "ok": True
        }
        assert proc.wait(10) == 0
        assert not token_file.exists()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_a_token_file_never_replaces_an_existing_path(tmp_path):
    victim = tmp_path / "victim"
    victim.write_text("keep me")
    link = tmp_path / "link"
    link.symlink_to(victim)
    for path in (victim, link):
        with pytest.raises(FileExistsError):
            write_token_file(path, "secret")
    assert victim.read_text() == "keep me"


def test_anyfeed_control_needs_the_token_and_binds_loopback(tmp_path):
    sim = AnyfeedSim(tcp_port=0, time_scale=0.0, control_port=0).start()
    try:
        host = sim._control_server.sockets[0].getsockname()[0]
        assert host == "127.0.0.1"
        assert _raw(sim.control_port, json.dumps({"cmd": "servo_error", "motor": 1}).encode()) == [
            json.dumps(REFUSED)
        ]
        assert sim._pending == _Pending(), "a knob was applied without the token"
        assert send_control(sim.control_port, sim.control_token, {"cmd": "servo_error", "motor": 1}) == {
            "ok": True
        }
        assert sim._pending != _Pending()
    finally:
        sim.stop()


def test_two_simulators_get_different_tokens():
    a = AnyfeedSim(tcp_port=0, control_port=0)
    b = AnyfeedSim(tcp_port=0, control_port=0)
    assert a.control_token != b.control_token and len(a.control_token) == 32
    assert os.environ.get("SIM_CONTROL_TOKEN") is None  # nothing global to fall back on
