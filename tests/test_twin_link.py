"""The twin link is closed to everyone but the user who serves it: a fresh key per serve, 0600 files."""

from __future__ import annotations

import os
import stat
from multiprocessing import AuthenticationError
from multiprocessing.managers import BaseManager
from pathlib import Path

import pytest

from sim_adapters.twin_link import TwinLinkError, connect_twin, key_path, serve_twin, stop_twin


class _Twin:
    def where(self) -> dict:
        return {"hopper": 3}


@pytest.fixture
def served(tmp_path):
    address = str(tmp_path / "twin.sock")
    server = serve_twin(_Twin(), address)
    yield address
    stop_twin(server, address)


def test_socket_and_key_are_private_to_the_user_and_the_key_is_fresh(served, tmp_path):
    for path in (served, key_path(served)):
        assert stat.S_IMODE(os.lstat(path).st_mode) == 0o600, path
    assert connect_twin(served).where() == {"hopper": 3}
    other = str(tmp_path / "other.sock")
    server = serve_twin(_Twin(), other)
    try:
        assert key_path(other).read_text() != key_path(served).read_text()  # no fixed key in the program
    finally:
        stop_twin(server, other)


def test_the_old_fixed_key_no_longer_opens_the_twin(served):
    class M(BaseManager):
        pass

    M.register("get_twin")
    with pytest.raises(AuthenticationError):
        M(address=served, authkey=b"washer-cell").connect()


def test_a_key_file_others_can_read_is_refused(served):
    os.chmod(key_path(served), 0o644)
    with pytest.raises(TwinLinkError, match="mode 0600"):
        connect_twin(served)


def test_an_existing_key_file_is_never_reused_or_overwritten(tmp_path):
    address = str(tmp_path / "twin.sock")
    key_path(address).write_text("planted")
    with pytest.raises(TwinLinkError, match="exists"):
        serve_twin(_Twin(), address)
    assert key_path(address).read_text() == "planted"


def test_cell_sim_twin_refuses_to_replace_a_file_that_is_not_a_socket(tmp_path):
    import yaml

    from cell.cli import main

    victim = tmp_path / "important.txt"
    victim.write_text("keep me")
    data = yaml.safe_load((Path(__file__).resolve().parents[1] / "cells" / "sim.yaml").read_text())
    data["simulation"].update(served_twin=True, twin_socket=str(victim))
    cfg = tmp_path / "c.yaml"
    cfg.write_text(yaml.safe_dump(data))
    assert main(["sim", "twin", "--config", str(cfg)]) == 2
    assert victim.read_text() == "keep me"
