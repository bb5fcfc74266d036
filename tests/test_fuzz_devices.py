"""Device replies fuzzed at the transport: every byte string is a typed DeviceError or a valid reply.

The Anyfeed and V+ drivers run over the shared ``ScriptedTransport`` with the device's bytes fed through
the same ``LineFramer`` as the serial and TCP transports (``raw_rx``), so framing, the line-length limit,
decoding and the drivers' parsers all see the fuzzed bytes. The Modbus adapter runs its real pymodbus client
against a loopback TCP peer that answers every request with the fuzzed bytes.

Runs are bounded (``max_examples``, ``derandomize``) so the fast suite stays fast; the example counts are
in each ``settings``.
"""

from __future__ import annotations

import asyncio
import math
import struct

import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from adapters.anyfeed import EOL as ANYFEED_EOL
from adapters.anyfeed import AnyfeedFeeder, FeederTiming, Readiness
from adapters.errors import DeviceError, ProtocolError
from adapters.modbus_io import ModbusCellIO
from adapters.protocols import IOInputs, Pose, RobotState
from adapters.transport import MAX_LINE_BYTES, ScriptedTransport, WireEvent, raw_rx
from adapters.vplus import EOL as VPLUS_EOL
from adapters.vplus import VPlusRobot, WorkspaceEnvelope, parse_reply, sequential_ids

FUZZ = settings(max_examples=150, deadline=None, derandomize=True, suppress_health_check=list(HealthCheck))
FAST_FEEDER = FeederTiming(ack_s=0.01, margin_s=0.01, safety=1.0, init_s=0.05, settle_s=0.01)
STATE_OK = "s0000001:state:power=1,estop=0,moving=0,prog=1,speed=20,err=0"
CELL_BOX = WorkspaceEnvelope(-500.0, 900.0, -600.0, 600.0, -100.0, 700.0)

#: Bytes that look like the protocols (tokens, separators, numbers, terminators) mixed with any byte, so
#: the fuzzer reaches the parsers' branches and not only "unknown reply".
_ANYFEED_PIECES = st.sampled_from(
    [b"m10", b"m20", b"m11", b"m21", b"m1", b"m23", b"m16", b"x=16", b"\r", b"\n", b"\x00", b"\xff", b" "]
)
_VPLUS_PIECES = st.sampled_from(
    [
        b"s0000002",
        b":",
        b",",
        b"done",
        b"error",
        b"state",
        b"E_ESTOP",
        b"E_VPLUS",
        b"1.000",
        b"-0.5",
        b"nan",
        b"inf",
        b"1e999",
        b"99999",
        b"power=1",
        b"estop=",
        b"speed=250",
        b"\r\n",
        b"\n",
        b"\x00",
        b"\xe9",
    ]
)


@st.composite
def _mutated(draw, valid: bytes) -> bytes:
    """A valid reply with a few bytes replaced, inserted or deleted (or none: the valid reply itself)."""
    data = bytearray(valid)
    for _ in range(draw(st.integers(0, 3))):
        op = draw(st.sampled_from(["replace", "insert", "delete"]))
        i = draw(st.integers(0, max(0, len(data) - 1)))
        if op == "delete" and data:
            del data[i]
        elif op == "insert":
            data.insert(i, draw(st.integers(0, 255)))
        elif data:
            data[i] = draw(st.integers(0, 255))
    return bytes(data)


ANYFEED_VALID = b"x=16\rm11\rm21\rm10\rm20\r"
VPLUS_VALID_POSE = b"s0000002:done:0.100,0.200:400.000,0.000,300.000,0.000,180.000,0.000\r\n"
VPLUS_VALID_STATE = b"s0000002:state:power=1,estop=0,moving=0,prog=1,speed=20,err=0\r\n"


def _mixed(pieces: st.SearchStrategy[bytes], valid: bytes) -> st.SearchStrategy[bytes]:
    return st.one_of(
        _mutated(valid),
        st.binary(max_size=300),
        st.lists(st.one_of(pieces, st.binary(max_size=4)), max_size=40).map(b"".join),
        st.binary(min_size=MAX_LINE_BYTES, max_size=MAX_LINE_BYTES + 50),  # no line end, over the limit
    )


# --- Anyfeed ----------------------------------------------------------------------------------------------


@FUZZ
@given(data=_mixed(_ANYFEED_PIECES, ANYFEED_VALID))
def test_anyfeed_any_reply_bytes_give_a_typed_error_or_success(data):
    tr = ScriptedTransport([WireEvent("tx", "x=16"), raw_rx(data)], name="feeder", eol=ANYFEED_EOL)
    feeder = AnyfeedFeeder(tr, timing=FAST_FEEDER)
    try:
        asyncio.run(feeder.init())
    except DeviceError as exc:
        event(type(exc).__name__)
        assert exc.device == "feeder" and str(exc)
        assert feeder.readiness is not Readiness.READY  # a failed exchange never leaves it ready
    else:
        event("ok")
        assert feeder.readiness is Readiness.READY
        # success needs a final token from each motor among the received lines
        lines = data.replace(b"\n", b"").split(b"\r")
        assert b"m10" in lines and b"m20" in lines


# --- V+ ----------------------------------------------------------------------------------------------------


def _robot(reply: bytes, skill_line: str) -> tuple[VPlusRobot, ScriptedTransport]:
    tr = ScriptedTransport(
        [
            WireEvent("tx", "s0000001:get_state"),
            WireEvent("rx", STATE_OK),
            WireEvent("tx", skill_line),
            raw_rx(reply),
        ],
        name="robot",
        eol=VPLUS_EOL,
    )
    return VPlusRobot(transport=tr, ids=sequential_ids("s"), envelope=CELL_BOX), tr


def _connect_and(robot: VPlusRobot, call: str):
    """Connect, then ``robot.<call>()``: its result, or the DeviceError it raised (any other exception
    propagates and fails the property)."""

    async def go():
        await robot.connect()
        return await getattr(robot, call)()

    try:
        result = asyncio.run(go())
    except DeviceError as exc:
        event(type(exc).__name__)
        assert exc.device == "robot" and str(exc)
        return exc
    event("ok")
    return result


@FUZZ
@given(data=_mixed(_VPLUS_PIECES, VPLUS_VALID_POSE))
def test_vplus_any_reply_bytes_to_get_pose_give_a_typed_error_or_a_valid_pose(data):
    robot, _ = _robot(data, "s0000002:get_pose")
    pose = _connect_and(robot, "pose")
    if not isinstance(pose, DeviceError):
        assert isinstance(pose, Pose)
        assert all(math.isfinite(v) for v in pose.as_tuple())
        assert CELL_BOX.violation(pose) is None


@FUZZ
@given(data=_mixed(_VPLUS_PIECES, VPLUS_VALID_STATE))
def test_vplus_any_reply_bytes_to_get_state_give_a_typed_error_or_a_state(data):
    robot, _ = _robot(data, "s0000002:get_state")
    state = _connect_and(robot, "state")
    if isinstance(state, DeviceError):
        assert not robot.known
    else:
        assert isinstance(state, RobotState) and state.known
        for flag in (state.power_on, state.estop, state.moving, state.program_running):
            assert flag is None or isinstance(flag, bool)
        assert state.speed_pct is None or 0 <= state.speed_pct <= 100


@FUZZ
@given(
    values=st.lists(
        st.floats(allow_nan=True, allow_infinity=True, width=64) | st.integers(-(10**6), 10**6),
        min_size=6,
        max_size=6,
    )
)
def test_vplus_pose_reply_values_are_finite_and_in_the_workspace_or_refused(values):
    line = "s0000002:done:0.100,0.200:" + ",".join(str(v) for v in values)
    robot, _ = _robot(line.encode("ascii") + b"\r\n", "s0000002:get_pose")

    async def go():
        await robot.connect()
        return await robot.pose()

    try:
        pose = asyncio.run(go())
    except ProtocolError as exc:
        event("refused")
        # the message names the offending field
        assert any(f in exc.detail for f in ("x_mm", "y_mm", "z_mm", "yaw_deg", "pitch_deg", "roll_deg"))
        assert not robot.known
    else:
        event("ok")
        assert CELL_BOX.violation(pose) is None and pose.as_tuple() == tuple(float(v) for v in values)


@pytest.mark.parametrize(
    ("reply", "field"),
    [
        ("s0000002:done:0.1,0.2:nan,0,300,0,180,0", "x_mm"),
        ("s0000002:done:0.1,0.2:400,inf,300,0,180,0", "y_mm"),
        ("s0000002:done:0.1,0.2:400,0,1e999,0,180,0", "z_mm"),
        ("s0000002:done:0.1,0.2:400,0,-inf,0,180,0", "z_mm"),
        ("s0000002:done:0.1,0.2:2000,0,300,0,180,0", "x_mm"),  # outside the cell's box
        ("s0000002:done:0.1,0.2:400,0,300,0,NaN,0", "pitch_deg"),
    ],
)
def test_non_finite_or_out_of_workspace_arrival_is_a_protocol_error(reply, field):
    tr = ScriptedTransport(
        [
            WireEvent("tx", "s0000001:get_state"),
            WireEvent("rx", STATE_OK),
            WireEvent("tx", "s0000002:move_to:500.000,0.000,300.000,0.000,180.000,0.000"),
            WireEvent("rx", reply),
        ],
        name="robot",
        eol=VPLUS_EOL,
    )
    robot = VPlusRobot(transport=tr, ids=sequential_ids("s"), envelope=CELL_BOX)

    async def go():
        await robot.connect()
        await robot.move_to(Pose(500.0, 0.0, 300.0))

    with pytest.raises(ProtocolError, match=field):
        asyncio.run(go())
    assert not robot.known and robot.last_pose is None


def test_a_state_reply_without_a_field_says_unknown_not_a_default():
    reply = parse_reply("s1:state:power=1,err=0")
    state = reply.to_state()
    assert state.power_on is True
    assert (state.estop, state.moving, state.program_running, state.speed_pct) == (None, None, None, None)
    for bad in ("s1:state:power=2", "s1:state:estop=yes", "s1:state:speed=-1", "s1:state:speed=101"):
        with pytest.raises(ValueError, match="state field"):
            parse_reply(bad)


def test_legacy_state_reports_unknown_power_and_estop():
    tr = ScriptedTransport(
        [
            WireEvent("tx", "s0000001:break"),
            WireEvent("rx", "s0000001:done:0.1,0.1:400.000,0.000,300.000,0.000,180.000,0.000"),
            WireEvent("tx", "s0000002:break"),
            WireEvent("rx", "s0000002:done:0.2,0.2:400.000,0.000,300.000,0.000,180.000,0.000"),
        ],
        name="robot",
        eol=VPLUS_EOL,
    )
    robot = VPlusRobot(transport=tr, legacy=True, ids=sequential_ids("s"))

    async def go():
        await robot.connect()
        return await robot.state()

    state = asyncio.run(go())
    assert state.known and state.program_running
    assert state.power_on is None and state.estop is None and state.moving is None
    assert state.speed_pct is None  # never set by this adapter, so not known


def test_legacy_state_is_printed_as_unknown_by_the_cli():
    from cell.cli.device_robot import _text

    state = RobotState(known=True, program_running=True)
    out = {"command": "state", "device": "robot", "mode": "legacy", "state": state.__dict__}
    line = _text(out)
    assert "power=unknown estop=unknown" in line and "power=on" not in line and "estop=ok" not in line


def test_unknown_robot_fields_keep_interlocks_open():
    from cell.core.interlocks import robot_values

    assert robot_values(RobotState(known=True, power_on=True)) == {
        "robot.estop": None,
        "robot.power_on": True,
    }


# --- Modbus ------------------------------------------------------------------------------------------------


def _mbap_reply(request: bytes, pdu: bytes) -> bytes:
    """A reply with the request's transaction id and unit and a correct length: the PDU is what is fuzzed."""
    tid, _, _, unit = struct.unpack(">HHHB", request[:7])
    return struct.pack(">HHHB", tid, 0, len(pdu) + 1, unit) + pdu


async def _ask_modbus(reply_for) -> IOInputs:
    async def handle(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            request = await reader.read(260)
            if len(request) >= 7:
                writer.write(reply_for(request))
                await writer.drain()
            await reader.read(1)  # keep the connection open until the client gives up
        except (ConnectionError, OSError):
            pass  # the client under test hung up: this fuzzed connection is over
        finally:
            writer.close()

    server = await asyncio.start_server(handle, "127.0.0.1", 0)
    port = server.sockets[0].getsockname()[1]
    io = ModbusCellIO("127.0.0.1", port, timeout_s=0.05)
    try:
        return await io.read_inputs()
    finally:
        await io.close()
        server.close()
        await server.wait_closed()


MODBUS_FUZZ = settings(
    max_examples=40, deadline=None, derandomize=True, suppress_health_check=list(HealthCheck)
)


@MODBUS_FUZZ
@given(
    pdu=st.one_of(
        st.binary(max_size=20),
        st.tuples(st.sampled_from([2, 0x82, 1, 0x81, 3]), st.binary(max_size=8)).map(
            lambda t: bytes([t[0]]) + t[1]
        ),
    ),
    framed=st.booleans(),
)
def test_modbus_any_reply_bytes_give_a_typed_error_or_inputs(pdu, framed):
    try:
        inputs = asyncio.run(_ask_modbus(lambda req: _mbap_reply(req, pdu) if framed else pdu))
    except DeviceError as exc:
        event(type(exc).__name__)
        assert exc.device == "io" and str(exc)
    else:
        event("ok")
        assert isinstance(inputs, IOInputs)
        assert all(isinstance(v, bool) for v in inputs.__dict__.values())
