"""PackTags served to the line: the Modbus TCP server with the outside client mbpoll (Debian package) and
pymodbus, and the HMI's HTTP security (logins, roles, CSRF, same origin), each against a running simulated lot.
The OPC UA server is checked with node-opcua in test_opcua_packml.py."""

from __future__ import annotations

import asyncio
import http.cookiejar
import re
import shutil
import subprocess
import time
import urllib.error
import urllib.request

import pytest
from served_cell import served_cell

from cell.core.packml import Command, State
from cell.packtags import modbus_map as mm
from cell.servers import Listen


# ------------------------------------------------------------------------------------------------ Modbus
def _mbpoll(port: int, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        ["mbpoll", "-m", "tcp", "-a", "1", "-p", str(port), "-1", "-t", "4", *args],
        capture_output=True,
        text=True,
        timeout=20,
    )


def _registers(out: str) -> dict[int, int]:
    return {int(r): int(v) for r, v in re.findall(r"^\[(\d+)\]:\s+(-?\d+)", out, flags=re.M)}


def _ref(name: str) -> int:
    return mm.BY_NAME[name].address + 1


@pytest.mark.skipif(shutil.which("mbpoll") is None, reason="needs mbpoll (sh scripts/install-system-deps.sh)")
def test_mbpoll_reads_state_and_counters_and_commands_the_cell(tmp_path):
    with served_cell(tmp_path, Listen(packtags_modbus="127.0.0.1:0")) as cell:
        port = int(cell.urls["packtags_modbus"].rsplit(":", 1)[1])
        cell.wait_for(lambda: cell.controller.stats.parts_done >= 2, what="2 parts")
        r = _mbpoll(port, "-r", "1", "-c", str(mm.BY_NAME["TargetParts"].address + 2), "127.0.0.1")
        assert r.returncode == 0, r.stderr
        regs = _registers(r.stdout)
        assert regs[_ref("StateCurrent")] == int(State.EXECUTE)
        processed = mm.decode(
            mm.BY_NAME["ProdProcessedCount"],
            [regs[_ref("ProdProcessedCount")], regs[_ref("ProdProcessedCount") + 1]],
        )
        assert processed >= 2
        assert regs[_ref("TargetParts") + 1] == 400

        # Hold: CntrlCmd and CmdChangeRequest in one write-multiple, as the map says
        r = _mbpoll(port, "-r", str(_ref("CntrlCmd")), "127.0.0.1", str(int(Command.HOLD)), "1")
        assert r.returncode == 0, r.stderr
        cell.wait_state(State.HELD)
        cell.wait_for(lambda: True)
        r = _mbpoll(port, "-r", str(_ref("CntrlCmd")), "-c", "12", "127.0.0.1")
        regs = _registers(r.stdout)
        assert (
            regs[_ref("CmdChangeRequest")] == 0 and regs[_ref("CmdAck")] == 1 and regs[_ref("CmdResult")] == 1
        )
        r = _mbpoll(port, "-r", "1", "-c", "1", "127.0.0.1")
        assert _registers(r.stdout)[1] == int(State.HELD)
        # a status register is not writable
        r = _mbpoll(port, "-r", "1", "127.0.0.1", "6")
        assert r.returncode != 0 and "Illegal data address" in (r.stdout + r.stderr)
        assert cell.controller.state == State.HELD
        # one address holds at most MAX_CONNECTIONS_PER_CLIENT connections: the next one is closed at once
        import socket

        from cell.packtags.modbus_server import MAX_CONNECTIONS_PER_CLIENT

        held = [
            socket.create_connection(("127.0.0.1", port), timeout=5)
            for _ in range(MAX_CONNECTIONS_PER_CLIENT)
        ]
        try:
            time.sleep(0.2)
            with socket.create_connection(("127.0.0.1", port), timeout=5) as extra:
                assert extra.recv(16) == b""  # closed by the server
        finally:
            for s in held:
                s.close()
        time.sleep(0.2)
        assert _registers(_mbpoll(port, "-r", "1", "-c", "1", "127.0.0.1").stdout)[1] == int(State.HELD)


def _pymodbus_write(port: int, address: int, values: list[int]):
    from pymodbus.client import AsyncModbusTcpClient

    async def go():
        client = AsyncModbusTcpClient("127.0.0.1", port=port, timeout=5)
        await client.connect()
        try:
            return await client.write_registers(address, values, device_id=1)
        finally:
            client.close()

    return asyncio.run(go())


@pytest.mark.parametrize(
    "changes", [{"writes_enabled": False}, {"writes_enabled": True, "allowed_writers": ["127.0.0.2"]}]
)
def test_modbus_writes_refused_unless_enabled_for_the_client(tmp_path, changes):
    with served_cell(
        tmp_path,
        Listen(packtags_modbus="127.0.0.1:0"),
        sections={"packtags_modbus": changes},
        autostart=False,
    ) as cell:
        port = int(cell.urls["packtags_modbus"].rsplit(":", 1)[1])
        reply = _pymodbus_write(port, mm.BY_NAME["CntrlCmd"].address, [int(Command.RESET), 1])
        assert reply.isError() and reply.exception_code == 1  # illegal function: writes not accepted
        assert cell.controller.state == State.STOPPED


# ------------------------------------------------------------------------------------------------ HMI HTTP
class _Browser:
    def __init__(self, base: str) -> None:
        self.base = base
        self.opener = urllib.request.build_opener(
            urllib.request.HTTPCookieProcessor(http.cookiejar.CookieJar())
        )

    def get(self, path: str) -> str:
        return self.opener.open(self.base + path, timeout=10).read().decode()

    def post(self, path: str, body: str, headers: dict | None = None) -> tuple[int, str]:
        req = urllib.request.Request(
            self.base + path, data=body.encode(), headers={"X-Requested-With": "hmi", **(headers or {})}
        )
        try:
            r = self.opener.open(req, timeout=10)
            return r.status, r.read().decode()
        except urllib.error.HTTPError as exc:
            return exc.code, exc.read().decode()

    def login(self, user: str, password: str) -> str:
        self.opener.open(self.base + "login", data=f"user={user}&password={password}".encode(), timeout=10)
        page = self.get("")
        return re.search(r'name="csrf" value="([^"]+)"', page).group(1)


def test_hmi_needs_a_login_a_token_the_same_origin_and_the_operator_role(tmp_path):
    with served_cell(tmp_path, Listen(hmi="127.0.0.1:0"), autostart=False) as cell:
        base = cell.urls["hmi"]
        anon = _Browser(base)
        assert "Log in" in anon.get("")  # redirected to the login page
        assert anon.post("command", "cmd=Reset") == (401, '{"ok":false,"message":"refused: log in first"}')
        with pytest.raises(urllib.error.HTTPError) as exc:
            anon.opener.open(base + "login", data=b"user=operator&password=nope", timeout=10)
        assert exc.value.code == 401

        viewer = _Browser(base)
        token = viewer.login("viewer", "viewer")
        status, body = viewer.post("command", f"csrf={token}&cmd=Reset")
        assert status == 403 and "viewer" in body

        op = _Browser(base)
        token = op.login("operator", "operator")
        stale = '{"ok":false,"message":"refused: stale or missing form token; reload the page"}'
        assert op.post("command", "cmd=Reset") == (403, stale)  # no CSRF token
        assert op.post("command", "csrf=forged&cmd=Reset")[0] == 403
        assert op.post("command", f"csrf={token}&cmd=Reset", {"Origin": "http://evil.example"}) == (
            403,
            '{"ok":false,"message":"refused: cross-site request"}',
        )
        assert cell.controller.state == State.STOPPED
        status, body = op.post(
            "command", f"csrf={token}&cmd=Start"
        )  # the state table refuses Start in Stopped
        assert status == 409 and "Start is not accepted in Stopped" in body
        own = base.rstrip("/")  # a browser's POST carries its page's origin: this host, which passes
        status, body = op.post("command", f"csrf={token}&cmd=Reset", {"Origin": own})
        assert status == 200, body
        cell.wait_state(State.IDLE)
        # the mode changes at rest, through the same queue
        assert op.post("mode", f"csrf={token}&mode=Maintenance")[0] == 200
        assert cell.controller.machine.mode.label == "Maintenance"
        assert '"unit_mode":"Maintenance"' in op.get("api/packtags")
        # an irreversible physical action needs the operator's confirmation (the page asks, then sends it)
        status, body = op.post("action", f"csrf={token}&action=bin")
        assert status == 400 and "confirmation" in body
        assert op.post("action", f"csrf={token}&action=bin&confirmed=yes")[0] == 202
        assert op.post("action", f"csrf={token}&action=hopper")[0] == 202  # reversible: no question


def _pymodbus_write_from(source: str, port: int, address: int, values: list[int]):
    """A write-multiple from a client bound to ``source`` (a loopback address other than the server's)."""
    from pymodbus.client import AsyncModbusTcpClient

    async def go():
        client = AsyncModbusTcpClient("127.0.0.1", port=port, timeout=5, source_address=(source, 0))
        await client.connect()
        try:
            return await client.write_registers(address, values, device_id=1)
        finally:
            client.close()

    return asyncio.run(go())


def test_modbus_write_gate_by_client_address_and_by_every_register(tmp_path):
    with served_cell(
        tmp_path,
        Listen(packtags_modbus="127.0.0.1:0"),
        sections={"packtags_modbus": {"writes_enabled": True, "allowed_writers": ["127.0.0.1"]}},
        autostart=False,
    ) as cell:
        port = int(cell.urls["packtags_modbus"].rsplit(":", 1)[1])
        cmd = mm.BY_NAME["CntrlCmd"].address
        reply = _pymodbus_write_from("127.0.0.2", port, cmd, [int(Command.RESET), 1])
        assert reply.isError() and reply.exception_code == 1  # an address not on the allow-list
        assert cell.controller.state == State.STOPPED
        # from an allowed client, a block that reaches one register past the command registers is refused whole
        last = max(mm.WRITABLE)
        reply = _pymodbus_write_from("127.0.0.1", port, last, [1, 1])
        assert reply.isError() and reply.exception_code == 2
        first = min(mm.WRITABLE)
        reply = _pymodbus_write_from("127.0.0.1", port, first - 1, [0, 0])
        assert reply.isError() and reply.exception_code == 2
        assert cell.controller.state == State.STOPPED
        # and a Reset from the allowed client is taken
        reply = _pymodbus_write_from("127.0.0.1", port, cmd, [int(Command.RESET), 1])
        assert not reply.isError()
        cell.wait_state(State.IDLE)
