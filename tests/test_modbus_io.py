"""Cell I/O adapter against the pymodbus remote-I/O simulator over real Modbus TCP on 127.0.0.1."""

from __future__ import annotations

import asyncio
import json
import re
import subprocess
import sys

import pytest
import structlog
from log_capture import captured_logs
from sim_process import start_simulator

import cell.cli
from adapters.errors import (
    DeviceError,
    DeviceFault,
    DeviceTimeout,
    Disconnected,
    InvalidCommand,
    ProtocolError,
)
from adapters.modbus_io import (
    EXCEPTION_ERRORS,
    INPUT_NAMES,
    OUTPUT_NAMES,
    IOMap,
    IOMapError,
    IOPoint,
    ModbusCellIO,
)
from adapters.protocols import CellIO, IOInputs, Light
from sim_adapters.modbus_sim import CouplerWiring, ModbusIOSim, free_port

ACTIVE_LOW_MAP = {
    "device_id": 3,
    "outputs": {
        "gripper_open": 8,
        "gripper_close": 10,
        "light_green": 0,
        "light_amber": 1,
        "light_red": 2,
        "buzzer": {"address": 5, "active_low": True},
    },
    "inputs": {
        "part_present": {"address": 4},
        "door_closed": {"address": 6, "active_low": True},
        "estop_ok": {"address": 7, "active_low": True},
    },
}


def run(coro):
    return asyncio.run(coro)


async def _with_sim(body, *, map_data: dict | None = None, **sim_kw):
    """The adapter and the simulator each read ``map_data`` (a cell config's ``io.map``) with their own
    parser and table: the simulator's wiring never comes from the adapter under test. The adapter waits
    3 s for a reply: the simulator shares the test's event loop, and on a loaded machine its first
    reply can take longer than a field coupler's; tests of a silent device set their own short timeout."""
    port = free_port()
    sim = ModbusIOSim(port=port, wiring=CouplerWiring.from_map(map_data), **sim_kw)
    await sim.start()
    io = ModbusCellIO("127.0.0.1", port, io_map=IOMap.from_dict(map_data), name="io.test", timeout_s=3.0)
    try:
        await io.connect()
        return await body(sim, io)
    finally:
        await io.close()
        await sim.stop()


# ------------------------------------------------------------------------------------------------ I/O map


def test_io_map_defaults_and_round_trip():
    m = IOMap.from_dict(None)
    assert tuple(m.outputs) == OUTPUT_NAMES and tuple(m.inputs) == INPUT_NAMES and m.device_id == 1
    m2 = IOMap.from_dict(ACTIVE_LOW_MAP)
    assert m2.outputs["buzzer"] == IOPoint(5, active_low=True) and m2.inputs["door_closed"].active_low
    assert IOMap.from_dict(m2.to_dict()) == m2
    assert "door_closed" in m2.describe() and "discrete input" in m2.describe()


@pytest.mark.parametrize(
    ("data", "key", "message"),
    [
        ({"outputs": {"lamp": 3}}, "io.outputs.lamp", "unknown signal"),
        ({"inputs": {"door_closed": -1}}, "io.inputs.door_closed.address", "0..65535"),
        ({"inputs": {"door_closed": {"adress": 1}}}, "io.inputs.door_closed.adress", "unknown key"),
        ({"inputs": {"door_closed": {"active_low": True}}}, "io.inputs.door_closed.address", "missing"),
        (
            {"inputs": {"estop_ok": {"address": 2, "active_low": "yes"}}},
            "io.inputs.estop_ok.active_low",
            "true or false",
        ),
        ({"outputs": {"buzzer": 2}}, "io.outputs.buzzer.address", "already used by light_green"),
        ({"device_id": 300}, "io.device_id", "0..255"),
        ({"devce_id": 1}, "io.devce_id", "unknown key"),
        ({"outputs": [1, 2]}, "io.outputs", "must be a mapping"),
        ({"inputs": {"part_present": "4"}}, "io.inputs.part_present.address", "integer"),
    ],
)
def test_io_map_errors_name_the_bad_key(data, key, message):
    with pytest.raises(IOMapError) as info:
        IOMap.from_dict(data)
    assert info.value.key == key and message in str(info.value)


# --------------------------------------------------------------------------------------- adapter vs simulator


def test_reads_inputs_and_follows_the_knobs():
    async def body(sim: ModbusIOSim, io: ModbusCellIO):
        assert isinstance(io, CellIO)
        seen = [await io.read_inputs()]
        sim.set_door(closed=False)
        seen.append(await io.read_inputs())
        sim.set_estop(pressed=True)
        sim.force_part(True)
        seen.append(await io.read_inputs())
        sim.set_door(closed=True)
        sim.set_estop(pressed=False)
        sim.force_part(None)
        seen.append(await io.read_inputs())
        return seen

    seen = run(_with_sim(body))
    assert seen == [
        IOInputs(part_present=False, door_closed=True, estop_ok=True),
        IOInputs(part_present=False, door_closed=False, estop_ok=True),
        IOInputs(part_present=True, door_closed=False, estop_ok=False),
        IOInputs(part_present=False, door_closed=True, estop_ok=True),
    ]


def test_active_low_inputs_and_outputs_are_inverted_on_the_wire():
    async def body(sim: ModbusIOSim, io: ModbusCellIO):
        inputs = await io.read_inputs()
        raw_in = await sim._server.async_getValues(3, 2, 0, 8)
        await io.set_light_tower(Light.GREEN, buzzer=False)
        raw_out = await sim._server.async_getValues(3, 1, 0, 8)
        outputs = await io.read_outputs()
        return inputs, raw_in, raw_out, outputs

    inputs, raw_in, raw_out, outputs = run(_with_sim(body, map_data=ACTIVE_LOW_MAP))
    assert inputs == IOInputs(part_present=False, door_closed=True, estop_ok=True)
    # door closed and e-stop OK are logical True, so their active-low wires read 0; part (active high) 0.
    assert (raw_in[4], raw_in[6], raw_in[7]) == (False, False, False)
    assert raw_out[0] is True and raw_out[5] is True  # green on; buzzer off = active-low wire high
    assert outputs["light_green"] and not outputs["buzzer"] and not outputs["light_red"]


def test_simulator_wiring_is_its_own_table_read_from_the_config():
    import sim_adapters.modbus_sim as modbus_sim

    probe = "import sys, sim_adapters.modbus_sim; print('adapters.modbus_io' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "False"  # the simulator serves without the adapter's table loaded
    w = CouplerWiring.from_map(ACTIVE_LOW_MAP)
    assert w.device_id == 3 and w.coils["buzzer"] == modbus_sim.Channel(5, True)
    assert (
        w.discrete_inputs["door_closed"] == modbus_sim.Channel(6, True)
        and w.coils["light_green"].address == 0
    )
    assert CouplerWiring.from_map({"device_id": 2, "gripper_on_io": True}).coils == modbus_sim.COILS
    for bad, words in (
        ({"outputs": {"lamp": 1}}, "io.outputs.lamp: the coupler has no such signal"),
        ({"inputs": {"estop_ok": -1}}, "io.inputs.estop_ok.address = -1"),
        ({"inputs": {"estop_ok": {"address": 2, "active_low": "yes"}}}, "active_low = 'yes'"),
        ({"device_id": 300}, "io.device_id = 300"),
        ([1, 2], "io: must be a mapping"),
    ):
        with pytest.raises(ValueError, match=re.escape(words)):
            CouplerWiring.from_map(bad)


@pytest.mark.parametrize("signal", ["part_present", "door_closed", "estop_ok"])
def test_each_input_signal_reaches_its_own_field_through_the_default_wiring(signal):
    """The adapter's default table against the coupler's documented terminals: one signal changed at a time."""
    changes = {
        "part_present": lambda sim: sim.force_part(True),
        "door_closed": lambda sim: sim.set_door(closed=False),
        "estop_ok": lambda sim: sim.set_estop(pressed=True),
    }

    async def body(sim: ModbusIOSim, io: ModbusCellIO):
        sim.force_part(False)
        before = await io.read_inputs()
        changes[signal](sim)
        return before, await io.read_inputs()

    before, after = run(_with_sim(body))
    assert before == IOInputs(part_present=False, door_closed=True, estop_ok=True)
    flipped = {
        f: getattr(after, f) != getattr(before, f) for f in ("part_present", "door_closed", "estop_ok")
    }
    assert flipped == {f: f == signal for f in flipped}


@pytest.mark.parametrize(
    ("light", "lit"), [(Light.GREEN, "light_green"), (Light.AMBER, "light_amber"), (Light.RED, "light_red")]
)
def test_each_light_lights_its_own_terminal_through_the_default_wiring(light, lit):
    async def body(sim: ModbusIOSim, io: ModbusCellIO):
        await io.set_light_tower(light, buzzer=True)
        return await sim.coils()

    coils = run(_with_sim(body))
    assert {n for n, on in coils.items() if on} == {lit, "buzzer"}


def test_light_tower_and_valves_write_coils_and_read_back():
    async def body(sim: ModbusIOSim, io: ModbusCellIO):
        states = []
        for light, buzzer in (
            (Light.GREEN, False),
            (Light.AMBER, True),
            (Light.RED, True),
            (Light.RED, True),
            (Light.OFF, False),
        ):
            await io.set_light_tower(light, buzzer=buzzer)
            states.append((await io.read_outputs(), await sim.coils()))
        await io.set_gripper_valve(open_=True)
        opened = await io.read_outputs()
        await io.set_gripper_valve(open_=False)
        closed = await io.read_outputs()
        await io.write_output("gripper_open", True)  # through the pair interlock
        interlocked = await io.read_outputs()
        with pytest.raises(InvalidCommand, match="unknown output 'lamp'"):
            await io.write_output("lamp", True)
        return states, opened, closed, interlocked, sim.gripper_events, sim.requests

    states, opened, closed, interlocked, events, requests = run(_with_sim(body))
    lit = [
        tuple(n for n in ("light_green", "light_amber", "light_red", "buzzer") if client[n])
        for client, _ in states
    ]
    assert lit == [
        ("light_green",),
        ("light_amber", "buzzer"),
        ("light_red", "buzzer"),
        ("light_red", "buzzer"),
        (),
    ]
    assert all(client == server for client, server in states)  # read back over the wire == simulator memory
    assert opened["gripper_open"] and not opened["gripper_close"]
    assert closed["gripper_close"] and not closed["gripper_open"]
    assert interlocked["gripper_open"] and not interlocked["gripper_close"]
    assert events == [True, False, True]
    # default map: the four light/buzzer coils 2..5 are contiguous, written in one FC15 request
    assert (15, 2, [True, False, False, False]) in requests


def test_twin_part_present_and_gripper_forwarding():
    class Twin:
        def __init__(self) -> None:
            self.part = False
            self.gripper: list[tuple[bool, object]] = []

        def io_inputs(self) -> dict:
            return {"part_present": self.part, "door_closed": True, "estop_ok": True}

        def robot_gripper(self, grip: bool, pose=None) -> None:
            self.gripper.append((grip, pose))

    twin, quiet = Twin(), Twin()

    async def body(sim: ModbusIOSim, io: ModbusCellIO):
        first = (await io.read_inputs()).part_present
        twin.part = True
        second = (await io.read_inputs()).part_present
        sim.force_part(False)  # a forced value wins over the twin
        forced = (await io.read_inputs()).part_present
        await io.set_gripper_valve(open_=False)
        return first, second, forced

    assert run(_with_sim(body, twin=twin, forward_gripper=True)) == (False, True, False)
    assert twin.gripper == [(False, None)]

    async def not_forwarded(sim, io):
        await io.set_gripper_valve(open_=True)
        return sim.gripper_events

    assert run(_with_sim(not_forwarded, twin=quiet)) == [True]
    assert quiet.gripper == []  # the gripper normally hangs on the robot's signals


def test_exception_responses_are_typed_and_name_the_address():
    far = {"inputs": {"part_present": 0, "door_closed": 1, "estop_ok": 2}, "outputs": {"buzzer": 60}}

    async def body(sim: ModbusIOSim, io: ModbusCellIO):
        errors = []
        sim.set_fault(4)
        try:
            await io.read_inputs()
        except DeviceFault as exc:
            errors.append(exc)
        sim.set_fault(6)
        try:
            await io.set_light_tower(Light.GREEN)
        except DeviceFault as exc:
            errors.append(exc)
        sim.set_fault(None)
        # an address the coupler does not have: the adapter's map says 100, the simulator has 64 bits
        beyond = ModbusCellIO(
            io.host,
            io.port,
            io_map=IOMap.from_dict({"inputs": {"estop_ok": 100}}),
            name="io.far",
            timeout_s=0.5,
        )
        try:
            await beyond.read_inputs()
        except ProtocolError as exc:
            errors.append(exc)
        finally:
            await beyond.close()
        wrong_unit = ModbusCellIO(io.host, io.port, io_map=IOMap(device_id=9), name="io.unit9", timeout_s=0.5)
        try:
            await wrong_unit.read_inputs()
        except DeviceTimeout as exc:
            errors.append(exc)
        finally:
            await wrong_unit.close()
        ok = await io.read_inputs()
        return errors, ok

    errors, ok = run(_with_sim(body, map_data=far))
    assert [e.code for e in errors] == ["modbus:4", "modbus:6", "modbus:2", "modbus:11"]
    assert "read discrete inputs at address 0..2" in str(errors[0]) and "server device failure" in str(
        errors[0]
    )
    assert "write coils at address 2..4" in str(errors[1]) or "write coil" in str(errors[1])
    assert (
        errors[2].device == "io.far"
        and "address 100" in str(errors[2])
        and "illegal data address" in str(errors[2])
    )
    assert "unit 9" in str(errors[3])
    assert ok.door_closed  # the connection survives exception responses
    assert set(EXCEPTION_ERRORS) >= {1, 2, 3, 4, 6, 10, 11}


@pytest.mark.slow  # waits for a real reconnect after a server restart: about 3 s
def test_server_shutdown_gives_disconnected_then_reconnects():
    async def body():
        port = free_port()
        sim = await ModbusIOSim(port=port).start()
        io = ModbusCellIO("127.0.0.1", port, name="io.test", timeout_s=3.0)
        try:
            await io.read_inputs()
            await sim.stop()
            errors = []
            for _ in range(2):  # first the lost connection, then the refused reconnect
                try:
                    await io.read_inputs()
                except Disconnected as exc:
                    errors.append(str(exc))
            sim = await ModbusIOSim(port=port).start()
            sim.set_door(closed=False)
            after = await io.read_inputs()
            return errors, after
        finally:
            await io.close()
            await sim.stop()

    errors, after = run(body())
    assert len(errors) == 2 and all("io.test" in e and "127.0.0.1:" in e for e in errors)
    assert "cannot connect" in errors[1]
    assert after.door_closed is False


def test_silent_coupler_times_out():
    async def body():
        async def swallow(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
            await reader.read(1024)  # accepts the request, never answers
            await asyncio.sleep(5)

        server = await asyncio.start_server(swallow, "127.0.0.1", 0)
        port = server.sockets[0].getsockname()[1]
        io = ModbusCellIO("127.0.0.1", port, name="io.silent", timeout_s=0.3)
        try:
            with pytest.raises(DeviceTimeout) as info:
                await io.read_inputs()
            return str(info.value)
        finally:
            await io.close()
            server.close()

    message = run(body())
    assert "io.silent" in message and "read discrete inputs at address 0..2" in message and "0.3 s" in message


def test_connect_to_nothing_is_disconnected():
    io = ModbusCellIO("127.0.0.1", free_port(), name="io.none", timeout_s=0.3)
    with pytest.raises(Disconnected, match="cannot connect to Modbus TCP 127.0.0.1"):
        run(io.connect())


# ------------------------------------------------------------------------------------------------ processes


@pytest.fixture
def cli_main():
    """``cell`` as its users call it (only the chosen group's module loads)."""
    yield cell.cli.main
    structlog.reset_defaults()


@pytest.fixture
def sim_process():
    port = free_port()
    proc, ready = start_simulator("modbus_sim", "--quit-on-eof", "--port", str(port), stdin=True)

    def command(line: str) -> dict:
        proc.stdin.write(line + "\n")
        proc.stdin.flush()
        return json.loads(proc.stdout.readline())

    yield port, ready, command
    if proc.poll() is None:
        proc.stdin.write("quit\n")
        proc.stdin.flush()
        try:
            proc.wait(5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)
    for stream in (proc.stdin, proc.stdout):
        stream.close()


def test_cli_read_and_write_against_the_simulator_process(sim_process, cli_main, capsys, tmp_path):
    port, ready, command = sim_process
    assert ready == {"ready": True, "host": "127.0.0.1", "port": port, "device_id": 1}
    base = ["device", "io", "--host", "127.0.0.1", "--port", str(port)]

    assert command("door open")["door_closed"] is False
    assert command("part on")["part_present"] is True
    assert cli_main([*base, "read", "--json"]) == 0
    snap = json.loads(capsys.readouterr().out)
    assert snap["inputs"] == {"part_present": True, "door_closed": False, "estop_ok": True}
    assert set(snap["outputs"]) == set(OUTPUT_NAMES) and not any(snap["outputs"].values())

    assert cli_main([*base, "write", "light_red", "on", "--json"]) == 0
    wrote = json.loads(capsys.readouterr().out)
    assert wrote["wrote"] == {"light_red": True} and wrote["outputs"]["light_red"] is True

    assert cli_main([*base, "write", "buzzer", "on"]) == 0
    text = capsys.readouterr().out
    assert "buzzer -> on" in text and "light_red" in text

    assert command("estop pressed")["estop_ok"] is False
    assert cli_main([*base, "read"]) == 0
    assert "estop_ok       off" in capsys.readouterr().out

    assert command("fault 4")["fault"] == 4
    assert cli_main([*base, "read"]) == 1
    err = capsys.readouterr().err
    assert "io:" in err and "server device failure" in err and err.count("\n") == 1
    assert command("fault off")["fault"] is None
    assert command("bogus")["ok"] is False

    bad_map = tmp_path / "map.yaml"
    bad_map.write_text("io:\n  inputs:\n    door_closd: 3\n")
    assert cli_main([*base, "--map", str(bad_map), "read"]) == 2
    assert "io.inputs.door_closd: unknown signal" in capsys.readouterr().err


def test_cli_bad_arguments_and_no_server(cli_main, capsys, tmp_path):
    port = free_port()
    base = ["device", "io", "--host", "127.0.0.1"]
    for bad, option in (
        (["--port", "70000"], "--port"),
        (["--port", str(port), "--timeout-s", "0"], "--timeout-s"),
    ):
        with pytest.raises(SystemExit) as info:  # refused by the argument parser itself
            cli_main([*base, *bad, "read"])
        assert info.value.code == 2 and option in capsys.readouterr().err
    assert cli_main([*base, "--port", str(port), "--map", str(tmp_path / "none.yaml"), "read"]) == 2
    capsys.readouterr()
    with pytest.raises(SystemExit) as info:
        cli_main([*base, "--port", str(port), "write", "lamp", "on"])
    assert info.value.code == 2
    capsys.readouterr()
    assert cli_main([*base, "--port", str(port), "--timeout-s", "0.3", "read", "--json"]) == 1
    out = capsys.readouterr()
    assert json.loads(out.out)["error"]["kind"] == "disconnected" and "cannot connect" in out.err


# ------------------------------------------------------------------ exact messages, limits and logs


@pytest.mark.parametrize(
    ("data", "text"),
    [
        ([1, 2], "io: must be a mapping, got list"),
        ({"devce_id": 1}, "io.devce_id: unknown key (allowed: device_id, gripper_on_io, inputs, outputs)"),
        ({"device_id": 256}, "io.device_id: 256: must be an integer 0..255"),
        ({"device_id": -1}, "io.device_id: -1: must be an integer 0..255"),
        ({"device_id": True}, "io.device_id: True: must be an integer 0..255"),
        ({"device_id": "1"}, "io.device_id: '1': must be an integer 0..255"),
        ({"gripper_on_io": "yes"}, "io.gripper_on_io: 'yes': must be true or false"),
        ({"outputs": (1, 2)}, "io.outputs: must be a mapping of signal -> address, got tuple"),
        (
            {"inputs": {"lamp": 1}},
            "io.inputs.lamp: unknown signal (allowed: part_present, door_closed, estop_ok)",
        ),
        (
            {"inputs": {"estop_ok": {"adress": 2}}},
            "io.inputs.estop_ok.adress: unknown key (allowed: active_low, address)",
        ),
        ({"inputs": {"estop_ok": {"active_low": True}}}, "io.inputs.estop_ok.address: missing"),
        ({"outputs": {"buzzer": 65536}}, "io.outputs.buzzer.address: 65536: must be an integer 0..65535"),
        ({"outputs": {"buzzer": True}}, "io.outputs.buzzer.address: True: must be an integer 0..65535"),
    ],
)
def test_io_map_error_lines_are_exact(data, text):
    with pytest.raises(IOMapError) as info:
        IOMap.from_dict(data)
    assert str(info.value) == text


def test_io_map_limits_and_flags_from_the_config():
    assert IOMap.from_dict({"device_id": 0}).device_id == 0
    assert IOMap.from_dict({"device_id": 255}).device_id == 255
    top = IOMap.from_dict({"outputs": {"buzzer": 65535}, "inputs": {"estop_ok": {"address": 0xFFFF}}})
    assert top.outputs["buzzer"] == IOPoint(65535) and top.inputs["estop_ok"] == IOPoint(65535)
    assert IOMap.from_dict({}).gripper_on_io is False
    assert IOMap.from_dict({"gripper_on_io": True}).gripper_on_io is True
    with pytest.raises(IOMapError, match=r"^cell\.io\.device_id: "):
        IOMap.from_dict({"device_id": 300}, where="cell.io")


def test_an_io_map_built_in_code_is_checked_too():
    def points(names, **override):
        return {n: override.get(n, IOPoint(i)) for i, n in enumerate(names)}

    cases = [
        (dict(inputs={"part_present": IOPoint(0)}), "inputs.door_closed: missing"),
        (
            dict(outputs={**points(OUTPUT_NAMES), "lamp": IOPoint(9)}),
            "outputs.lamp: unknown signal (allowed: " + ", ".join(OUTPUT_NAMES) + ")",
        ),
        (
            dict(inputs=points(INPUT_NAMES, estop_ok=IOPoint(65536))),
            "inputs.estop_ok.address: 65536: must be 0..65535",
        ),
        (
            dict(inputs=points(INPUT_NAMES, estop_ok=IOPoint(-1))),
            "inputs.estop_ok.address: -1: must be 0..65535",
        ),
        (dict(device_id=256), "device_id: 256: must be 0..255"),
        (dict(device_id=-1), "device_id: -1: must be 0..255"),
    ]
    for kwargs, text in cases:
        with pytest.raises(IOMapError) as info:
            IOMap(**kwargs)
        assert str(info.value) == text
    assert IOMap(device_id=0).device_id == 0 and IOMap(device_id=255).device_id == 255
    assert IOMap(inputs=points(INPUT_NAMES, estop_ok=IOPoint(65535))).inputs["estop_ok"].address == 65535


def test_io_map_table_lists_every_signal_with_its_kind_address_and_wiring():
    lines = IOMap.from_dict(ACTIVE_LOW_MAP).describe().split("\n")
    assert lines[0].split() == ["signal", "kind", "address", "active_low"]
    rows = {line[:14].strip(): (line[15:29].strip(), *line[30:].split()) for line in lines[1:]}
    assert rows == {
        "gripper_open": ("coil", "8", "no"),
        "gripper_close": ("coil", "10", "no"),
        "light_green": ("coil", "0", "no"),
        "light_amber": ("coil", "1", "no"),
        "light_red": ("coil", "2", "no"),
        "buzzer": ("coil", "5", "yes"),
        "part_present": ("discrete input", "4", "no"),
        "door_closed": ("discrete input", "6", "yes"),
        "estop_ok": ("discrete input", "7", "yes"),
    }


def test_adapter_defaults_and_a_non_positive_timeout():
    io = ModbusCellIO("10.0.0.7")
    assert (io.name, io.endpoint, io.timeout_s, io.connected) == ("io", "10.0.0.7:502 unit 1", 1.0, False)
    for bad in (0, -1):
        with pytest.raises(InvalidCommand) as info:
            ModbusCellIO("h", timeout_s=bad, name="io.x")
        assert info.value.device == "io.x" and f"timeout_s={bad}: must be > 0" in str(info.value)


def test_logs_carry_the_device_context_and_what_was_switched():
    with captured_logs() as logs:

        async def body(sim: ModbusIOSim, io: ModbusCellIO):
            await io.set_gripper_valve(open_=True)
            await io.set_light_tower(Light.AMBER)
            return sim.port

        port = run(_with_sim(body))
    events = [(e["event"], {k: e.get(k) for k in ("open", "light", "buzzer") if k in e}) for e in logs]
    assert events == [
        ("io_connected", {}),
        ("gripper_valve", {"open": True}),
        ("light_tower", {"light": "amber", "buzzer": False}),
        ("io_closed", {}),
    ]
    assert all(
        (e["io"], e["host"], e["port"], e["device_id"]) == ("io.test", "127.0.0.1", port, 1) for e in logs
    )


def test_light_tower_without_buzzer_argument_is_silent_and_close_disconnects():
    async def body(sim: ModbusIOSim, io: ModbusCellIO):
        assert io.connected
        await io.set_light_tower(Light.RED)
        coils = await sim.coils()
        await io.close()
        return coils, io.connected

    coils, connected = run(_with_sim(body))
    assert {n for n, on in coils.items() if on} == {"light_red"} and connected is False


VALVE_MAPS = {
    "adjacent": {"outputs": {"gripper_open": 6, "gripper_close": 7, "buzzer": 8}},
    "apart": ACTIVE_LOW_MAP,
}


@pytest.mark.parametrize("wiring", list(VALVE_MAPS))
def test_the_released_valve_is_written_first_or_both_in_one_request(wiring):
    """Adjacent valve coils switch in one FC15 request; apart, the valve released goes first, so both
    solenoids are never energised together."""

    async def body(sim: ModbusIOSim, io: ModbusCellIO):
        def writes():  # the requests that set coils (the simulator also lists its own read-backs)
            out = [r for r in sim.requests if r[2] is not None]
            sim.requests.clear()
            return out

        await io.set_gripper_valve(open_=True)
        opened = writes()
        await io.write_output("gripper_close", True)  # through the pair rule as well
        return opened, writes(), await io.read_outputs()

    opened, closed, outputs = run(_with_sim(body, map_data=VALVE_MAPS[wiring]))
    if wiring == "adjacent":

        async def faulted(sim: ModbusIOSim, io: ModbusCellIO):
            sim.set_fault(6)
            with pytest.raises(DeviceFault) as info:
                await io.set_gripper_valve(open_=False)
            return str(info.value)

        assert "write coils at address 6..7 (" in run(_with_sim(faulted, map_data=VALVE_MAPS[wiring]))
    if wiring == "adjacent":
        assert opened == [(15, 6, [True, False])] and closed == [(15, 6, [False, True])]
    else:
        assert opened == [(5, 10, [False]), (5, 8, [True])] and closed == [(5, 8, [False]), (5, 10, [True])]
    assert outputs["gripper_close"] and not outputs["gripper_open"]


def test_exception_messages_name_the_request_and_its_address_range():
    async def body(sim: ModbusIOSim, io: ModbusCellIO):
        sim.set_fault(4)
        errors = []
        for call in (
            io.read_outputs(),
            io.read_inputs(),
            io.write_output("buzzer", True),
            io.set_gripper_valve(open_=True),  # 8 and 10 apart: single coils, the released one first
            io.set_light_tower(Light.GREEN),  # 0..2 and 5
        ):
            with pytest.raises(DeviceFault) as info:
                await call
            errors.append(str(info.value))
        with pytest.raises(InvalidCommand) as info:
            await io.write_output("lamp", True)
        errors.append(str(info.value))
        return errors

    errors = run(_with_sim(body, map_data=ACTIVE_LOW_MAP))
    endpoint = "unit 3): exception 4 (server device failure)"
    assert [e.split(" (127.0.0.1:")[0] for e in errors[:5]] == [
        "io.test: modbus:4 read coils at address 0..2",
        "io.test: modbus:4 read discrete inputs at address 4",
        "io.test: modbus:4 write coil at address 5",
        "io.test: modbus:4 write coil at address 10",
        "io.test: modbus:4 write coils at address 0..2",
    ]
    assert all(e.endswith(endpoint) for e in errors[:5]), errors
    assert errors[5] == (
        "io.test: unknown output 'lamp' (outputs: gripper_open, gripper_close, light_green, light_amber, "
        "light_red, buzzer)"
    )


class _Reply:
    """A pymodbus response as the client hands it over (what a misbehaving coupler can produce)."""

    def __init__(self, *, error: bool = False, bits=(), **attrs) -> None:
        self._error, self.bits = error, list(bits)
        self.__dict__.update(attrs)

    def isError(self) -> bool:  # noqa: N802 - pymodbus' name
        return self._error


def _failing_read(monkeypatch, io: ModbusCellIO, outcome):
    async def read(*_args, **_kw):
        if isinstance(outcome, BaseException):
            raise outcome
        return outcome

    monkeypatch.setattr(io._client, "read_discrete_inputs", read)


@pytest.mark.parametrize(
    ("outcome", "cls", "text"),
    [
        (
            "conn",
            Disconnected,
            "read discrete inputs at address 0..2 ({ep}): connection lost: Modbus Error: [Connection] boom",
        ),
        ("modbus", Disconnected, "read discrete inputs at address 0..2 ({ep}): Modbus Error: boom"),
        ("os", Disconnected, "read discrete inputs at address 0..2 ({ep}): boom"),
        (
            "no_code",
            DeviceFault,
            "modbus:0 read discrete inputs at address 0..2 ({ep}): exception 0 (exception)",
        ),
        (
            "code_12",
            DeviceFault,
            "modbus:12 read discrete inputs at address 0..2 ({ep}): exception 12 (exception)",
        ),
        ("short", ProtocolError, "discrete inputs 0: 1 bits returned, 3 asked"),
    ],
)
def test_transport_failures_and_odd_replies_become_typed_errors_naming_the_request(
    monkeypatch, outcome, cls, text
):
    from pymodbus.exceptions import ConnectionException, ModbusException

    outcomes = {
        "conn": ConnectionException("boom"),
        "modbus": ModbusException("boom"),
        "os": OSError("boom"),
        "no_code": _Reply(error=True),
        "code_12": _Reply(error=True, exception_code=12),
        "short": _Reply(bits=[True]),
    }

    async def body(sim: ModbusIOSim, io: ModbusCellIO):
        client = io._client
        _failing_read(monkeypatch, io, outcomes[outcome])
        with pytest.raises(DeviceError) as info:
            await io.read_inputs()
        dropped = io._client is None and not client.connected
        monkeypatch.undo()
        return info.value, dropped, await io.read_inputs(), io.endpoint

    err, dropped, after, endpoint = run(_with_sim(body))
    assert type(err) is cls and err.device == "io.test"
    assert str(err) == "io.test: " + text.format(ep=endpoint)
    # a lost transport is closed and reopened by the next call; an answer, however odd, keeps the connection
    assert dropped is (cls is Disconnected)
    assert after.door_closed


@pytest.mark.parametrize(
    ("exc", "reason"), [(OSError("no route"), "no route"), (TimeoutError(), "TimeoutError")]
)
def test_a_connect_that_raises_is_disconnected_with_its_reason(monkeypatch, exc, reason):
    from pymodbus.client import AsyncModbusTcpClient

    async def connect(self):
        raise exc

    monkeypatch.setattr(AsyncModbusTcpClient, "connect", connect)
    io = ModbusCellIO("127.0.0.1", free_port(), name="io.none", timeout_s=0.3)
    with pytest.raises(Disconnected) as info:
        run(io.connect())
    assert str(info.value).endswith(f"cannot connect to Modbus TCP 127.0.0.1:{io.port}: {reason}")
    assert not io.connected


def test_a_refused_connect_says_so():
    io = ModbusCellIO("127.0.0.1", free_port(), name="io.none", timeout_s=0.3)
    with pytest.raises(Disconnected) as info:
        run(io.connect())
    assert (
        str(info.value)
        == f"io.none: cannot connect to Modbus TCP 127.0.0.1:{io.port}: connection refused or unreachable"
    )


def test_a_request_that_times_out_is_sent_once():
    """pymodbus' own retries are off: the cell decides whether to ask again."""

    async def body():
        received: list[bytes] = []

        async def swallow(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
            while data := await reader.read(1024):
                received.append(data)

        server = await asyncio.start_server(swallow, "127.0.0.1", 0)
        port = server.sockets[0].getsockname()[1]
        io = ModbusCellIO("127.0.0.1", port, name="io.silent", timeout_s=0.2)
        try:
            with pytest.raises(DeviceTimeout):
                await io.read_inputs()
            await asyncio.sleep(0.5)  # a retry would arrive within this
            return received
        finally:
            await io.close()
            server.close()

    assert len(run(body())) == 1
