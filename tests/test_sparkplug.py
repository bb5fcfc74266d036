"""Sparkplug B telemetry: the cell (``cell run --mqtt``) publishing to Debian's mosquitto, started here on a free
loopback port, read by an independent host (MQTT.js and Eclipse Tahu's sparkplug-payload in node, not the
cell's paho and Python protobuf): part and state sequences against the trace, seq and bdSeq, store and forward
across a broker restart, the will (NDEATH) on kill -9, rebirth on request; and the cell-side payloads, metric
table and config checks in process."""

from __future__ import annotations

import json
import os
import pwd
import queue
import shutil
import signal
import sqlite3
import subprocess
import threading
import time
from pathlib import Path

import pytest

from cell.config import load_config
from cell.core.packml import Command
from cell.errors import ConfigError
from cell.sparkplug import metrics as mt
from cell.sparkplug import sparkplug_b_pb2 as pb
from cell.sparkplug.payload import BadCommand, Sample, Sequence, Topics, decode_command, encode
from sim_adapters.modbus_sim import free_port

ROOT = Path(__file__).resolve().parents[1]
SUBSCRIBER = ROOT / "tests" / "sparkplug_subscriber"
CELL = ROOT / ".venv" / "bin" / "cell"
GROUP, NODE, DEVICE = "washer-cells", "sim", "unit"

needs_broker = pytest.mark.skipif(
    shutil.which("mosquitto") is None
    or shutil.which("node") is None
    or not (SUBSCRIBER / "node_modules").is_dir(),
    reason="needs mosquitto (sh scripts/install-system-deps.sh) and the node subscriber (sh scripts/setup.sh)",
)


# ---------------------------------------------------------------------------------------------- in process
def test_seq_wraps_after_255_and_restarts_at_each_birth():
    s = Sequence()
    assert s.birth() == 0
    got = [s.next() for _ in range(300)]
    assert got[:3] == [1, 2, 3] and got[254] == 255 and got[255] == 0 and got[256] == 1
    assert s.birth() == 0 and s.next() == 1


def test_birth_carries_name_alias_datatype_data_the_alias_only():
    samples = [Sample("Admin/ProdProcessedCount", 7, 1000), Sample("Admin/StopReason", -1, 1001)]
    birth, data = pb.Payload(), pb.Payload()
    birth.ParseFromString(encode(samples, t_ms=5, seq=1, birth=True))
    data.ParseFromString(encode(samples, t_ms=6, seq=2, historical=True))
    assert [(m.name, m.alias, m.datatype) for m in birth.metrics] == [
        ("Admin/ProdProcessedCount", mt.ALIASES["Admin/ProdProcessedCount"], pb.Int64),
        ("Admin/StopReason", mt.ALIASES["Admin/StopReason"], pb.Int32),
    ]
    assert birth.seq == 1 and birth.metrics[0].long_value == 7
    assert birth.metrics[1].int_value == 0xFFFF_FFFF  # Int32 -1 in the uint32 field, two's complement
    assert all(not m.name and not m.HasField("datatype") and m.is_historical for m in data.metrics)
    death = pb.Payload()
    death.ParseFromString(encode([Sample("bdSeq", 3, 9)], t_ms=9, seq=None, birth=True))
    assert not death.HasField("seq") and death.metrics[0].long_value == 3


def test_table_types_match_the_proto_and_the_readme_lists_every_metric():
    for m in (*mt.NODE_METRICS, *mt.DEVICE_METRICS, *mt.COMMAND_METRICS):
        assert pb.DataType.Name(int(m.datatype)) == m.datatype.label
    assert len(set(mt.ALIASES.values())) == len(mt.ALIASES)
    readme = (ROOT / "README.md").read_text()
    assert mt.format_table() in readme, "README's Sparkplug metric list is stale: cell packtags sparkplug"


def test_commands_decode_by_name_or_alias_and_garbage_is_refused():
    p = pb.Payload()
    m = p.metrics.add()
    m.alias, m.int_value = mt.ALIASES["Command/CntrlCmd"], 4
    m = p.metrics.add()
    m.name, m.boolean_value = "Node Control/Rebirth", True
    assert [(x.name, v) for x, v in decode_command(p.SerializeToString())] == [
        ("Command/CntrlCmd", 4),
        ("Node Control/Rebirth", True),
    ]
    with pytest.raises(BadCommand, match="not a Sparkplug B payload"):
        decode_command(b"\xff\xff\xff")
    q = pb.Payload()
    q.metrics.add(name="Nope/Nothing", int_value=1)
    with pytest.raises(BadCommand, match="unknown metric"):
        decode_command(q.SerializeToString())
    assert Topics("g", "n", "d").device("DDATA") == "spBv1.0/g/DDATA/n/d"


@pytest.mark.parametrize(
    ("mqtt", "expected"),
    [
        ({"group_id": "a/b"}, "mqtt.group_id"),
        ({"commands_enabled": True}, "mqtt.commands_enabled"),
        ({"password_env": "PW"}, "mqtt.password_env"),
        ({"broker": "host:x"}, "mqtt.broker"),
        ({"tls": {"ca_file": "ca.pem", "cert_file": "c.pem"}}, "mqtt.tls.cert_file"),
    ],
)
def test_bad_mqtt_sections_are_refused_naming_the_field(tmp_path, mqtt, expected):
    text = (ROOT / "cells" / "sim.yaml").read_text() + "\nmqtt: " + json.dumps(mqtt) + "\n"
    (tmp_path / "bad.yaml").write_text(text)
    with pytest.raises(ConfigError) as exc:
        load_config(tmp_path / "bad.yaml")
    assert expected in str(exc.value)


# ---------------------------------------------------------------------------------------------- a real broker
class Broker:
    """Debian's mosquitto on a loopback port, with a config of its own (no persistence: a restart forgets)."""

    def __init__(self, tmp_path: Path, login: tuple[str, str] | None = None, tls: Path | None = None) -> None:
        self.port = free_port()
        self.conf = tmp_path / "mosquitto.conf"
        lines = [f"listener {self.port} 127.0.0.1", "persistence false"]
        if tls is not None:  # the files of _certificates()
            lines += [
                f"cafile {tls / 'ca.pem'}",
                f"certfile {tls / 'server.pem'}",
                f"keyfile {tls / 'server.key'}",
            ]
        if login is None:
            lines.append("allow_anonymous true")
        else:  # only this user, its password hashed by mosquitto's own tool
            passwd = tmp_path / "mosquitto.passwd"
            subprocess.run(
                ["mosquitto_passwd", "-b", "-c", str(passwd), *login], check=True, capture_output=True
            )
            lines += ["allow_anonymous false", f"password_file {passwd}"]
        # run as root, mosquitto drops to its own user, which cannot read the test's folder: stay who we are
        lines.append(f"user {pwd.getpwuid(os.geteuid()).pw_name}")
        self.conf.write_text("\n".join(lines) + "\n")
        self.log = tmp_path / "mosquitto.log"
        self.proc: subprocess.Popen | None = None

    def start(self) -> None:
        self.proc = subprocess.Popen(
            ["mosquitto", "-c", str(self.conf)], stdout=self.log.open("ab"), stderr=subprocess.STDOUT
        )
        _wait_port(self.port)

    def stop(self) -> None:
        if self.proc is not None:
            self.proc.terminate()
            self.proc.wait(10)
            self.proc = None


def _wait_port(port: int, timeout_s: float = 10.0) -> None:
    import socket

    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.05)
    raise AssertionError(f"nothing listens on {port}")


class Host:
    """The independent subscriber (node): every message it decoded, as dicts, in arrival order."""

    def __init__(self, port: int, login: tuple[str, str] | None = None, ca: Path | None = None) -> None:
        env = dict(os.environ)
        if login is not None:
            env["MQTT_USERNAME"], env["MQTT_PASSWORD"] = login
        if ca is not None:
            env["MQTT_CA"] = str(ca)
        url = f"{'mqtts' if ca else 'mqtt'}://{'localhost' if ca else '127.0.0.1'}:{port}"
        self.proc = subprocess.Popen(
            ["node", str(SUBSCRIBER / "subscribe.js"), url, GROUP, NODE, DEVICE],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
            env=env,
        )
        self.messages: list[dict] = []
        self._lines: queue.Queue = queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()
        self.wait(lambda m: m.get("event") == "subscribed", what="the subscription")

    def _read(self) -> None:
        for line in self.proc.stdout:
            msg = json.loads(line)
            self.messages.append(msg)
            self._lines.put(msg)

    def wait(self, predicate, timeout_s: float = 30.0, what: str = "a message") -> dict:
        t_end = time.monotonic() + timeout_s
        while time.monotonic() < t_end:
            try:
                msg = self._lines.get(timeout=0.1)
            except queue.Empty:
                continue
            if predicate(msg):
                return msg
        raise AssertionError(
            f"no {what} in {timeout_s} s; got {[m.get('type', m) for m in self.messages][-10:]}"
        )

    def send(self, line: str) -> None:
        self.proc.stdin.write(line + "\n")
        self.proc.stdin.flush()

    def close(self) -> None:
        self.proc.stdin.close()
        try:
            self.proc.wait(5)
        except subprocess.TimeoutExpired:
            self.proc.kill()


def _config(tmp_path: Path, **mqtt) -> Path:
    path = tmp_path / "sim-mqtt.yaml"
    text = (ROOT / "cells" / "sim.yaml").read_text()
    path.write_text(text + "\nmqtt: " + json.dumps({"behind_alarm_s": 1.0, **mqtt}) + "\n")
    return path


def _cell(tmp_path: Path, port: int, parts: int, time_scale: float, env=None, **mqtt) -> subprocess.Popen:
    return subprocess.Popen(
        [
            str(CELL), "run", "--config", str(_config(tmp_path, **mqtt)), "--mqtt", f"127.0.0.1:{port}",
            "--parts", str(parts), "--time-scale", str(time_scale), "--quiet", "--json",
            "--db", str(tmp_path / "cell.db"), "--log", str(tmp_path / "cell.jsonl"), "--lot", "LOT-MQTT",
        ],
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=ROOT,  # the simulated cell's model is trained once and cached in out/models
        env=env,
    )  # fmt: skip


def check_sequence_numbers(messages: list[dict]) -> int:
    """Every NBIRTH has seq 0; every DBIRTH/NDATA/DDATA/DDEATH after it the next seq mod 256; each NDEATH's
    bdSeq is its session's NBIRTH bdSeq; a new connection's bdSeq is one more, a rebirth's the same. Returns
    the sessions (connections) seen."""
    seq, bd, died, sessions = None, None, False, 0
    for m in messages:
        kind = m.get("type")
        if kind == "NBIRTH":
            assert m["seq"] == 0, m
            bd_now = _value(m, "bdSeq")
            if bd is not None:
                after = (bd + 1) % 256
                assert bd_now == after if died else bd_now in (bd, after), f"bdSeq {bd} then {bd_now}"
            sessions += bd_now != bd
            seq, bd, died = 0, bd_now, False
        elif kind in ("DBIRTH", "NDATA", "DDATA", "DDEATH"):
            assert seq is not None, f"{kind} before any NBIRTH"
            assert m["seq"] == (seq + 1) % 256, f"seq {seq} then {m['seq']} ({kind})"
            seq = m["seq"]
        elif kind == "NDEATH":
            assert m["seq"] is None and _value(m, "bdSeq") == bd, m
            seq, died = None, True
    return sessions


def _value(msg: dict, name: str):
    return next(x["value"] for x in msg["metrics"] if x["name"] == name)


def _data(messages: list[dict]) -> list[dict]:
    """DDATA metrics in arrival order; a historical sample sent again after a lost connection (same metric,
    same time) counts once, as a host's historian keeps it."""
    seen, out = set(), []
    for m in messages:
        if m.get("type") != "DDATA":
            continue
        for x in m["metrics"]:
            key = (x["name"], x["timestamp"], json.dumps(x["value"]))
            if key in seen:
                assert x["historical"], f"a live sample twice: {x}"
                continue
            seen.add(key)
            out.append(x)
    return out


def _trace(tmp_path: Path, lot: str = "LOT-MQTT") -> tuple[list[str], list[str], str, list[str]]:
    db = sqlite3.connect(tmp_path / "cell.db")
    parts = [
        r[0]
        for r in db.execute("SELECT part_id FROM parts WHERE lot_id=? AND status='done' ORDER BY n", (lot,))
    ]
    states = [r[0] for r in db.execute("SELECT state_name FROM state_changes ORDER BY id")]
    (end,) = db.execute("SELECT end_state FROM lots WHERE lot_id=?", (lot,)).fetchone()
    alarms = [r[0] for r in db.execute("SELECT code FROM alarms ORDER BY id")]
    db.close()
    return parts, states, end, alarms


def _has_part(m: dict) -> bool:
    return m.get("type") == "DDATA" and any(x["name"] == "Part/ID" for x in m["metrics"])


def _entered(state: str):
    return lambda m: (
        m.get("type") == "DDATA"
        and any(x["name"] == "Status/StateCurrentName" and x["value"] == state for x in m["metrics"])
    )


@needs_broker
@pytest.mark.slow  # one cell process (its start-up is most of it) and a broker restart: ~15 s alone
def test_a_lot_over_a_broker_restart_commands_rebirth_and_ndeath_when_killed(tmp_path):
    login = ("cell-3", "a-long-broker-password")
    broker = Broker(tmp_path, login)
    broker.start()
    host = Host(broker.port, login)
    env = dict(os.environ, CELL_MQTT_PASSWORD=login[1])
    cell = _cell(tmp_path, broker.port, 400, 0.03, env, username=login[0], password_env="CELL_MQTT_PASSWORD",
                 commands_enabled=True)  # fmt: skip
    try:
        first = host.wait(lambda m: m.get("type") == "NBIRTH", timeout_s=120, what="an NBIRTH")
        host.wait(_has_part, what="a first finished part")
        broker.stop()  # mid-lot: the cell keeps running and keeps what it publishes
        time.sleep(3.0)
        broker.start()
        second = host.wait(lambda m: m.get("type") == "NBIRTH", what="the NBIRTH after the restart")
        host.wait(
            lambda m: _has_part(m) and not any(x["historical"] for x in m["metrics"]), what="a live part"
        )
        host.send("rebirth")
        again = host.wait(lambda m: m.get("type") == "NBIRTH", what="the NBIRTH of the rebirth")
        host.wait(lambda m: m.get("type") == "DBIRTH", what="the DBIRTH of the rebirth")
        for cmd, state in ((Command.HOLD, "Held"), (Command.UNHOLD, "Execute"), (Command.STOP, "Stopped")):
            host.send(f"dcmd Command/CntrlCmd {int(cmd)}")
            host.wait(_entered(state), what=state)
        os.kill(cell.pid, signal.SIGKILL)
        death = host.wait(lambda m: m.get("type") == "NDEATH" and _value(m, "bdSeq") == _value(second, "bdSeq"),
                          what="the NDEATH (the will)")  # fmt: skip
        cell.wait(10)
    finally:
        if cell.poll() is None:
            cell.kill()
        host.close()
        broker.stop()
    parts, states, _end, alarms = _trace(tmp_path)
    data = _data(host.messages)
    assert parts and [x["value"] for x in data if x["name"] == "Part/ID"] == parts  # each once, in order
    published = [x["value"] for x in data if x["name"] == "Status/StateCurrentName"]
    assert published[:-1] == states[1:] and published[-1] == "Stopped"  # the trace's rows are the states left
    assert any(x["historical"] for x in data), "what waited in the buffer is flagged historical"
    assert "MQTT_BEHIND" in alarms  # the broker was away longer than behind_alarm_s
    # seq runs on in each session, bdSeq one more per connection, the same in a rebirth and in the will
    assert check_sequence_numbers(host.messages) == 2
    assert (
        _value(second, "bdSeq")
        == _value(first, "bdSeq") + 1
        == _value(again, "bdSeq")
        == _value(death, "bdSeq")
    )
    assert death["seq"] is None
    births = [m for m in host.messages if m.get("type") == "DBIRTH"]
    names = {m.name for m in (*mt.DEVICE_METRICS, *mt.COMMAND_METRICS)}
    assert all(
        {x["name"] for x in b["metrics"]} == names and all(x["type"] for x in b["metrics"]) for b in births
    )
    log = [json.loads(line) for line in (tmp_path / "cell.jsonl").read_text().splitlines()]
    source = f"mqtt:127.0.0.1:{broker.port}"
    assert [(e["command"], e["source"], e["refused"]) for e in log if e.get("event") == "mqtt.command"] == [
        ("Hold", source, None),
        ("Unhold", source, None),
        ("Stop", source, None),
    ]
    assert any(e.get("event") == "mqtt.rebirth_requested" for e in log)


class _Hub:
    """Only what EdgeNode's command path touches (a unit test of its decision, no runner)."""

    def __init__(self) -> None:
        self.commands: list = []

    async def command(self, cmd, source):
        self.commands.append((cmd, source))


def _dcmd(name: str, value: int) -> bytes:
    p = pb.Payload()
    p.metrics.add(name=name, int_value=value & 0xFFFF_FFFF)
    return p.SerializeToString()


def test_dcmd_is_refused_unless_commands_are_enabled_and_ncmd_asks_rebirth(tmp_path):
    import asyncio

    from cell.config import MqttSection
    from cell.sparkplug.edge_node import EdgeNode, _Link

    hub = _Hub()
    node = EdgeNode(hub, "127.0.0.1", 1883, section=MqttSection(), cell_name="sim")
    link = _Link(0)
    node._on_message(link, node.topics.device("DCMD"), _dcmd("Command/CntrlCmd", int(Command.HOLD)))
    node._on_message(link, node.topics.node("NCMD"), _dcmd("Node Control/Rebirth", 0))
    assert not node._pending and not hub.commands and not link.rebirth
    rebirth = pb.Payload()
    rebirth.metrics.add(name="Node Control/Rebirth", boolean_value=True)
    node._on_message(link, node.topics.node("NCMD"), rebirth.SerializeToString())
    assert link.rebirth

    section = MqttSection(username="u", commands_enabled=True)
    loop = asyncio.new_event_loop()
    try:
        node = EdgeNode(hub, "127.0.0.1", 1883, section=section, cell_name="sim")
        node._loop = loop
        node._on_message(link, node.topics.device("DCMD"), _dcmd("Command/CntrlCmd", 99))  # no such command
        node._on_message(link, node.topics.device("DCMD"), _dcmd("Status/StateCurrent", 4))  # not writable
        node._on_message(link, node.topics.device("DCMD"), b"\x08garbage")
        node._on_message(link, node.topics.device("DCMD"), _dcmd("Command/CntrlCmd", int(Command.HOLD)))
        loop.run_until_complete(asyncio.sleep(0.05))
    finally:
        loop.close()
    assert hub.commands == [(Command.HOLD, "mqtt:127.0.0.1:1883")]


# ---------------------------------------------------------------------------------------------- in-process cell
def _certificates(folder: Path) -> Path:
    """A CA and a broker certificate for localhost signed by it (openssl), as a plant's PKI would issue."""
    folder.mkdir()

    def ssl(*args: str) -> None:
        subprocess.run(["openssl", *args], check=True, capture_output=True, cwd=folder)

    ssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "1", "-subj", "/CN=test plant CA",
        "-keyout", "ca.key", "-out", "ca.pem")  # fmt: skip
    ssl(
        "req",
        "-newkey",
        "rsa:2048",
        "-nodes",
        "-subj",
        "/CN=localhost",
        "-keyout",
        "server.key",
        "-out",
        "server.csr",
    )
    (folder / "ext.cnf").write_text("subjectAltName=DNS:localhost,IP:127.0.0.1\n")
    ssl("x509", "-req", "-in", "server.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial", "-days", "1",
        "-extfile", "ext.cnf", "-out", "server.pem")  # fmt: skip
    return folder


@needs_broker
@pytest.mark.skipif(shutil.which("openssl") is None, reason="needs openssl")
@pytest.mark.slow  # an in-process lot, two RSA keys and a broker started late: ~10 s alone
def test_tls_broker_and_a_broker_away_never_stops_the_lot(tmp_path):
    from cell.config import MqttTlsSection
    from cell.ports.snapshot import snapshot
    from cell.servers import Listen
    from tests.served_cell import served_cell

    pki = _certificates(tmp_path / "pki")
    broker = Broker(tmp_path, tls=pki)  # not started yet: the cell begins with its broker away
    tls = MqttTlsSection(ca_file=str(pki / "ca.pem"))
    sections = {
        "mqtt": {"enabled": True, "tls": tls, "behind_alarm_s": 0.3, "broker": f"localhost:{broker.port}"}
    }
    with served_cell(tmp_path, Listen(), parts=400, time_scale=0.02, sections=sections) as cell:
        c = cell.controller
        cell.wait_for(
            lambda: "MQTT_BEHIND" in c.link_alarms and c.stats.parts_done >= 2, what="behind, parts on"
        )
        # shown where the HMI and the PLC read warnings
        assert "MQTT_BEHIND" in cell.call(lambda: [a.code for a in snapshot(c).warnings])
        broker.start()
        try:
            host = Host(broker.port, ca=pki / "ca.pem")
            try:
                host.send("rebirth")  # the cell may have been born before this host subscribed
                birth = host.wait(lambda m: m.get("type") == "DBIRTH", what="a DBIRTH over TLS")
                host.wait(_has_part, what="a part over TLS")
            finally:
                host.close()
            cell.wait_for(lambda: "MQTT_BEHIND" not in c.link_alarms, what="MQTT_BEHIND cleared")
        finally:
            broker.stop()
    assert _value(birth, "Lot/ID") == "LOT-SRV"


def test_missing_certificates_and_passwords_are_refused_before_anything_connects(tmp_path, monkeypatch):
    from cell.config import MqttSection, MqttTlsSection
    from cell.sparkplug.edge_node import EdgeNode

    missing = MqttSection(tls=MqttTlsSection(ca_file=str(tmp_path / "ca.pem")))
    with pytest.raises(ConfigError, match=r"mqtt\.tls\.ca_file: .*ca\.pem: no such file"):
        EdgeNode(_Hub(), "127.0.0.1", 8883, section=missing, cell_name="sim")
    monkeypatch.delenv("CELL_TEST_MQTT_PW", raising=False)
    unset = MqttSection(username="cell", password_env="CELL_TEST_MQTT_PW")
    with pytest.raises(ConfigError, match="mqtt.password_env: CELL_TEST_MQTT_PW is not set"):
        EdgeNode(_Hub(), "127.0.0.1", 1883, section=unset, cell_name="sim")
