"""The one line transport layer: framing, limits, the timeout contract and the transcript format.

The same rules hold for the serial, TCP and scripted transports, so these tests run the TCP transport
against a loopback peer and the scripted one side by side.
"""

from __future__ import annotations

import asyncio

import pytest

from adapters.errors import DeviceTimeout, Disconnected, InvalidCommand, ProtocolError
from adapters.transport import (
    CR,
    CRLF,
    MAX_LINE_BYTES,
    LineFramer,
    LineTransport,
    Mark,
    RecordingTransport,
    ScriptedTransport,
    SerialLineTransport,
    TcpLineTransport,
    TranscriptRecorder,
    WireEvent,
    format_transcript,
    parse_transcript,
    raw_rx,
)


def test_framer_splits_strips_and_limits():
    f = LineFramer("dev", CRLF)
    f.feed(b"a:1\r\nb:2\nc")
    assert [f.pop(), f.pop(), f.pop()] == ["a:1", "b:2", None]  # a bare LF ends a line too
    f.feed(b"\xff\r\n")
    assert f.pop() == "c\xff"  # Latin-1: every byte kept
    f.feed(b"x" * (MAX_LINE_BYTES + 1))
    with pytest.raises(ProtocolError, match="without a line end"):
        f.pop()
    assert f.pop() is None  # the garbage was discarded: the link can resynchronise
    f.feed(b"ok\r\n")
    assert f.pop() == "ok"


def test_every_transport_has_the_same_interface():
    for t in (
        SerialLineTransport("loop://", name="s"),
        TcpLineTransport("127.0.0.1", 1, name="t"),
        ScriptedTransport([], name="x"),
        RecordingTransport(ScriptedTransport([]), TranscriptRecorder()),
    ):
        assert isinstance(t, LineTransport)


@pytest.mark.parametrize("line", ["x=1\rx=7", "a\nb", "caf\u00e9"])
def test_a_line_that_would_put_a_second_command_or_non_ascii_on_the_wire_is_refused(line):
    async def go():
        tr = ScriptedTransport([WireEvent("tx", line)])
        await tr.open()
        await tr.write_line(line)

    with pytest.raises(InvalidCommand, match="nothing sent"):
        asyncio.run(go())


def test_tcp_transport_timeout_eof_and_long_line_are_typed():
    async def go():
        async def peer(reader, writer):
            await reader.readline()
            writer.write(b"one\r\ntwo")  # a partial line, then the peer closes
            await writer.drain()
            await asyncio.sleep(0.2)
            writer.close()

        server = await asyncio.start_server(peer, "127.0.0.1", 0)
        port = server.sockets[0].getsockname()[1]
        tr = TcpLineTransport("127.0.0.1", port, name="robot")
        await tr.open()
        with pytest.raises(DeviceTimeout):
            await tr.read_line(0.05)
        await tr.write_line("hello")
        assert await tr.read_line(1.0) == "one"
        with pytest.raises(Disconnected) as info:
            await tr.read_line(1.0)
        assert info.value.code == "EOF" and "two" in info.value.detail and not tr.is_open
        server.close()
        await server.wait_closed()

        async def flood(reader, writer):
            writer.write(b"z" * (MAX_LINE_BYTES + 10))
            await writer.drain()
            await asyncio.sleep(0.3)
            writer.close()

        server = await asyncio.start_server(flood, "127.0.0.1", 0)
        tr = TcpLineTransport("127.0.0.1", server.sockets[0].getsockname()[1], name="robot")
        await tr.open()
        with pytest.raises(ProtocolError, match="limit"):
            await tr.read_line(1.0)
        await tr.close()
        server.close()
        await server.wait_closed()

    asyncio.run(go())


def test_tcp_connection_refused_is_disconnected():
    async def go():
        server = await asyncio.start_server(lambda r, w: None, "127.0.0.1", 0)
        port = server.sockets[0].getsockname()[1]
        server.close()
        await server.wait_closed()
        await TcpLineTransport("127.0.0.1", port, name="robot", refused_hint="start it").open()

    with pytest.raises(Disconnected, match="refused: start it"):
        asyncio.run(go())


def test_scripted_transport_frames_raw_bytes_and_serves_drops():
    async def go():
        tr = ScriptedTransport(
            [WireEvent("drop", "m10"), WireEvent("tx", "x=1"), raw_rx(b"m11\rm1"), raw_rx(b"0\r")], eol=CR
        )
        await tr.open()
        assert await tr.drain_input() == ["m10"]
        await tr.write_line("x=1")
        lines = [await tr.read_line(1.0), await tr.read_line(1.0)]
        with pytest.raises(DeviceTimeout):  # the recording ends: silence, at once
            await tr.read_line(10.0)
        return lines, tr.done

    assert asyncio.run(go()) == (["m11", "m10"], True)


def test_transcript_format_round_trips_any_byte():
    rec = TranscriptRecorder()
    rec.mark("init")
    rec.record("tx", "x=16")
    rec.record("rx", "\x00\xff m10 \\ \t")
    rec.record("drop", "")
    rec.outcome("ok")
    text = rec.text("header line\nsecond")
    assert text.startswith("# header line\n# second\n@ init\ntx ")
    entries = parse_transcript(text)
    assert [type(e) for e in entries] == [Mark, WireEvent, WireEvent, WireEvent, Mark]
    assert [(e.direction, e.line) for e in entries if isinstance(e, WireEvent)] == [
        ("tx", "x=16"),
        ("rx", "\x00\xff m10 \\ \t"),
        ("drop", ""),
    ]
    assert parse_transcript(format_transcript(entries)) == entries
    with pytest.raises(ValueError, match="line 2"):
        parse_transcript("tx - ok\n> old style\n")
