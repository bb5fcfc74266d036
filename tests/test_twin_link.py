"""The twin link carries JSON, not pickle; it serves only what SERVED lists; it never replaces or deletes a
file this run did not create."""

from __future__ import annotations

import json
import os
import pickle
import socket
import stat
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from sim_adapters.twin_link import (
    SERVED,
    TwinLinkError,
    _remove_if_ours,
    connect_twin,
    serve_twin,
    stop_twin,
)

REPO = Path(__file__).resolve().parents[1]


class _Twin:
    def __init__(self) -> None:
        self.calls: list[tuple] = []

    def where(self) -> Counter:
        return Counter(hopper=3)

    def pallet_contents(self) -> dict:
        return {(1, 0, 2): 7}

    def render(self, camera: str) -> np.ndarray:
        return np.arange(12, dtype=np.uint8).reshape(3, 4) + (0 if camera == "feeder" else 100)

    def robot_at(self, pose) -> None:
        self.calls.append(("robot_at", pose))

    def feeder_action(self, action, reps, speed) -> None:
        if action == "wobble":
            raise ValueError(f"twin: unknown feeder action {action!r}")
        self.calls.append(("feeder_action", action, reps, speed))

    def motions(self) -> int:
        raise KeyError("broken twin")

    def __reduce__(self):  # pragma: no cover - proves nothing pickles the twin
        raise AssertionError("the twin was pickled")


@pytest.fixture
def twin():
    return _Twin()


@pytest.fixture
def served(tmp_path, twin):
    address = str(tmp_path / "twin.sock")
    server = serve_twin(twin, address)
    yield address
    stop_twin(server, address)


def _raw(address: str, data: bytes) -> bytes:
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(5)
        s.connect(address)
        s.sendall(data)
        return s.makefile("rb").readline()


def test_the_served_methods_round_trip_with_their_types(served, twin):
    client = connect_twin(served)
    assert client.where() == Counter(hopper=3) and isinstance(client.where(), Counter)
    assert client.pallet_contents() == {(1, 0, 2): 7}
    image = client.render("inspection")
    assert image.dtype == np.uint8 and image.shape == (3, 4) and image[0, 0] == 100
    client.robot_at((400, 0, 300, 0, 180, 0))
    client.feeder_action("flip", 2, 50)
    assert twin.calls == [
        ("robot_at", (400.0, 0.0, 300.0, 0.0, 180.0, 0.0)),
        ("feeder_action", "flip", 2, 50),
    ]


def test_the_socket_is_private_to_the_user(served):
    assert stat.S_IMODE(os.lstat(served).st_mode) == 0o600


def test_a_pickle_payload_is_not_unpickled(served, tmp_path):
    marker = tmp_path / "pwned"

    class Exploit:
        def __reduce__(self):
            return (os.system, (f"touch {marker}",))

    reply = json.loads(_raw(served, pickle.dumps(Exploit()) + b"\n"))
    assert reply["ok"] is False and not marker.exists()
    # and the multiprocessing manager's handshake gets nothing either
    reply = json.loads(_raw(served, b"\x00\x00\x00\x14#CHALLENGE#" + os.urandom(8) + b"\n"))
    assert reply["ok"] is False and not marker.exists()


@pytest.mark.parametrize(
    "request_, why",
    [
        ({"method": "__class__"}, "not served"),
        ({"method": "_move", "args": []}, "not served"),
        ({"method": "add_to_hopper", "args": [10**9]}, "count"),
        ({"method": "robot_at", "args": [[1, 2, 3]]}, "6 numbers"),
        ({"method": "robot_at", "args": [[1, 2, 3, 4, 5, "nan"]]}, "finite"),
        ({"method": "render", "args": ["../../etc/passwd"]}, "camera"),
        ({"method": "where", "args": [1, 2]}, "at most 0"),
        (["where"], "a request is"),
    ],
)
def test_only_the_served_methods_with_checked_arguments_run(served, twin, request_, why):
    reply = json.loads(_raw(served, json.dumps(request_).encode() + b"\n"))
    assert reply["ok"] is False and why in reply["error"] and twin.calls == []


def test_an_oversized_request_is_refused(served):
    reply = json.loads(_raw(served, b"x" * (70 * 1024) + b"\n"))
    assert reply == {"ok": False, "error": "request too long"}


def test_errors_in_the_twin_reach_the_client_and_the_server_keeps_serving(served):
    from sim_adapters.twin_link import TwinCallError

    client = connect_twin(served)
    with pytest.raises(ValueError, match="unknown feeder action"):
        client.feeder_action("wobble", 1, 1)
    with pytest.raises(TwinCallError, match="broken twin"):
        client.motions()
    assert client.where() == Counter(hopper=3)


def test_every_served_method_exists_on_the_real_twin():
    from sim_adapters.twin import Twin

    assert all(callable(getattr(Twin, name, None)) for name in SERVED)


@pytest.mark.parametrize("kind", ["file", "socket", "symlink"])
def test_an_existing_path_is_refused_and_left_alone(tmp_path, twin, kind):
    address = tmp_path / "twin.sock"
    victim = tmp_path / "victim.txt"
    victim.write_text("keep me")
    if kind == "file":
        address.write_text("keep me")
    elif kind == "symlink":
        address.symlink_to(victim)
    else:
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        s.bind(str(address))
        s.close()  # a socket left behind by a killed process
    with pytest.raises(TwinLinkError, match="not created by this run"):
        serve_twin(twin, str(address))
    assert os.path.lexists(address) and victim.read_text() == "keep me"
    if kind == "file":
        assert address.read_text() == "keep me"


def test_stop_removes_only_the_socket_it_created(tmp_path, twin):
    address = tmp_path / "twin.sock"
    server = serve_twin(twin, str(address))
    created = server.server.created
    address.unlink()
    address.write_text("someone else's file now")  # the path was replaced while serving
    stop_twin(server, str(address))
    assert address.read_text() == "someone else's file now"
    _remove_if_ours(created)
    assert address.exists()


def test_stop_removes_its_own_socket(tmp_path, twin):
    address = tmp_path / "twin.sock"
    stop_twin(serve_twin(twin, str(address)), str(address))
    assert not os.path.lexists(address)


def test_a_client_refuses_a_socket_served_by_another_user(served, monkeypatch):
    import sim_adapters.twin_link as link

    monkeypatch.setattr(link, "_peer_uid", lambda sock: os.getuid() + 4242)
    with pytest.raises(TwinLinkError, match="another user"):
        connect_twin(served)


def _sim_config(tmp_path: Path, socket_path: Path) -> Path:
    import yaml

    data = yaml.safe_load((REPO / "cells" / "sim.yaml").read_text())
    data["simulation"].update(served_twin=True, twin_socket=str(socket_path))
    cfg = tmp_path / "c.yaml"
    cfg.write_text(yaml.safe_dump(data))
    return cfg


@pytest.mark.parametrize("kind", ["file", "socket"])
def test_cell_sim_twin_refuses_a_path_it_did_not_create(tmp_path, capsys, kind):
    from cell.cli import main

    victim = tmp_path / "important"
    if kind == "file":
        victim.write_text("keep me")
    else:
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        s.bind(str(victim))
        s.close()
    assert main(["sim", "twin", "--config", str(_sim_config(tmp_path, victim))]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "simulation.twin_socket" in err[0] and "not created by this run" in err[0]
    assert os.path.lexists(victim) and (kind != "file" or victim.read_text() == "keep me")


class _ScaledTwin(_Twin):
    def time_scale(self) -> float:
        return 0.25


def test_a_wire_level_cell_waits_at_its_served_twins_time_scale_and_a_real_cell_in_real_time(tmp_path):
    """The gripper settle and the starved retry of a cell whose devices are real adapters run at the time
    scale of the simulators its served twin stands for; with no twin served (a real cell) in real time."""
    from cell.config import load_config
    from cell.runner.runner import RunSettings
    from cell.sim.wire_cell import served_time_scale

    cfg, _ = load_config(REPO / "cells" / "sim-wire.yaml")
    address = tmp_path / "twin.sock"
    cfg = cfg.model_copy(
        update={"simulation": cfg.simulation.model_copy(update={"twin_socket": str(address)})}
    )
    assert served_time_scale(cfg) is None  # nothing served: the runner keeps RunSettings' real time
    assert RunSettings.__dataclass_fields__["device_time_scale"].default == 1.0
    server = serve_twin(_ScaledTwin(), str(address))
    try:
        assert served_time_scale(cfg) == 0.25
    finally:
        stop_twin(server, str(address))
    sim_cfg, _ = load_config(REPO / "cells" / "sim.yaml")
    assert sim_cfg.all_simulated and served_time_scale(sim_cfg) is None  # its SimClock gives the scale
