"""The Modbus write gate decided on its own: writes off unless enabled, only from the listed addresses, and a
multi-register write only when every register it reaches is a command register; an accepted write acts on
what was written where, a refused one is recorded and acts on nothing."""

from __future__ import annotations

import asyncio
from types import SimpleNamespace

import pytest
from log_capture import captured_logs

from cell.packtags import modbus_map as mm
from cell.packtags import modbus_server as ms

COMMAND_REGISTERS = {
    a for r in mm.REGISTERS if r.access == "rw" for a in range(r.address, r.address + r.words)
}


def _server(*, enabled: bool = True, writers=("127.0.0.1",), hub=None) -> ms.PackTagsModbus:
    section = SimpleNamespace(device_id=1, writes_enabled=enabled, allowed_writers=list(writers))
    return ms.PackTagsModbus(hub, "127.0.0.1", 0, section=section)


def test_writes_are_refused_while_disabled_or_from_an_unlisted_client():
    cmd = mm.BY_NAME["CntrlCmd"].address
    assert _server(enabled=False).write_refusal("127.0.0.1", cmd, 2) == (
        1,
        "writes are disabled (packtags_modbus.writes_enabled)",
    )
    gate = _server(writers=("127.0.0.1", "10.0.0.5"))
    assert gate.write_refusal("127.0.0.1", cmd, 2) is None and gate.write_refusal("10.0.0.5", cmd, 1) is None
    for client in ("127.0.0.2", "10.0.0.50", "", None):
        assert gate.write_refusal(client, cmd, 1) == (
            1,
            f"client {client} is not in packtags_modbus.allowed_writers",
        )


@pytest.mark.parametrize("count", [1, 2, 3, 5, 6])
def test_a_block_is_written_only_when_every_register_is_a_command_register(count):
    gate = _server()
    for address in range(min(COMMAND_REGISTERS) - 8, mm.SIZE + 2):
        reached = set(range(address, address + count))
        refusal = gate.write_refusal("127.0.0.1", address, count)
        if reached <= COMMAND_REGISTERS:
            assert refusal is None, (address, count)
        else:
            assert refusal == (
                2,
                f"registers {address}..{address + count - 1} are not all command registers",
            ), (address, count)


class Hub:
    def __init__(self) -> None:
        self.speeds: list[tuple[float, str]] = []

    def set_mach_speed(self, value: float, source: str) -> None:
        self.speeds.append((value, source))


def _act(gate, client, fc, address, values):
    async def go():
        ms._peer.set(client)
        result = await gate._action(fc, address, address, len(values), values, values)
        await asyncio.gather(*list(gate._pending))
        return result

    return asyncio.run(go())


def test_an_accepted_write_acts_on_the_value_written_at_each_register():
    hub = Hub()
    gate = _server(hub=hub)
    speed = mm.BY_NAME["MachSpeedCmd"]
    # UnitMode, UnitModeChangeRequest = 0 (no request), MachSpeedCmd = 12.5 parts/min
    words = [3, 0, mm.encode(speed, 12.5)[0]]
    assert _act(gate, "127.0.0.1", 16, speed.address - 2, words) is None
    assert hub.speeds == [(12.5, "modbus:127.0.0.1")] and gate.refused == []
    assert _act(gate, "127.0.0.1", 6, speed.address, mm.encode(speed, 7.0)) is None
    assert hub.speeds[-1] == (7.0, "modbus:127.0.0.1")


def test_a_refused_write_is_recorded_and_acts_on_nothing():
    hub = Hub()
    gate = _server(hub=hub)
    speed = mm.BY_NAME["MachSpeedCmd"].address
    with captured_logs() as logs:
        result = _act(gate, "127.0.0.9", 16, speed, [99])
    assert int(result) == 1 and hub.speeds == []
    why = "client 127.0.0.9 is not in packtags_modbus.allowed_writers"
    refused = [e for e in logs if e["event"] == "packtags_modbus.write_refused"]
    assert [(e["client"], e["address"], e["reason"], e["log_level"]) for e in refused] == [
        ("127.0.0.9", speed, why, "warning")
    ], "a refused write is logged once, naming the client, the register and why"
    assert gate.refused == [
        ("127.0.0.9", 16, speed, "client 127.0.0.9 is not in packtags_modbus.allowed_writers")
    ]
    result = _act(gate, "127.0.0.1", 16, speed, [99, 1])  # one register past the last command register
    assert int(result) == 2 and hub.speeds == [] and gate.refused[-1][0] == "127.0.0.1"


def test_reads_and_the_server_s_own_updates_pass_the_gate():
    gate = _server(enabled=False)
    assert _act(gate, "127.0.0.9", ms.FC_READ_HOLDING, 0, [0, 0]) is None

    async def own_update():
        ms._internal.set(True)
        return await gate._action(16, 0, 0, 2, [0, 0], [1, 1])

    assert asyncio.run(own_update()) is None and gate.refused == []
    for fc in sorted(ms.WRITE_FCS):
        assert _act(gate, "127.0.0.9", fc, 0, [0]) is not None, fc
