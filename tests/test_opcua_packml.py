"""The OPC 30050 (PackML) model of the OPC UA server, checked with node-opcua, a stack other than the server's
(tests/opcua_client, installed by scripts/setup.sh): found by type, states, modes, counters with AccCount, a
subscription, the command methods and the TR88 handshake, and refused without a user or as a viewer."""

from __future__ import annotations

import json
import shutil
import subprocess
import time
from pathlib import Path

import pytest
from served_cell import served_cell

from cell.bench.soak import client_certificate
from cell.core.packml import State
from cell.servers import Listen
from cell.trace import TraceDB

CLIENT = Path(__file__).parent / "opcua_client"
needs_node_client = pytest.mark.skipif(
    shutil.which("node") is None or not (CLIENT / "node_modules" / "node-opcua-client").is_dir(),
    reason="needs node-opcua: node and tests/opcua_client/node_modules (sh scripts/setup.sh)",
)


def _client_certificate(tmp_path: Path) -> tuple[Path, Path]:
    return client_certificate(tmp_path, "node-opcua-check")


def start_node_client(script: str, cert: Path, key: Path, *args: str) -> subprocess.Popen:
    """A node-opcua script of tests/opcua_client, started before the cell: node loads node-opcua while the cell
    starts, then reads the endpoint from the first line of its stdin."""
    return subprocess.Popen(
        ["node", str(CLIENT / script), str(cert), str(key), *args],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def _earlier_lot(db: Path) -> None:
    """A finished lot already in the trace DB: 3 parts done (1 rejected) and 1 lost."""
    trace = TraceDB(db, cell_id="sim")
    try:
        trace.start_lot("LOT-OLD", recipe_name="ka-real", recipe_digest="x", target_parts=4)
        for verdict, status in (("good", "done"), ("good", "done"), ("reject", "done"), ("lost", "lost")):
            pid = trace.new_part("LOT-OLD", recipe_name="ka-real", recipe_digest="x")
            trace.update_part(pid, verdict=verdict, status=status)
        trace.end_lot("LOT-OLD", end_state="complete")
    finally:
        trace.close()


@pytest.mark.slow  # ~15 s: a served cell and node-opcua's sessions
@needs_node_client
def test_node_opcua_finds_the_packml_unit_reads_it_and_commands_it_by_methods(tmp_path):
    _earlier_lot(tmp_path / "cell.db")
    cert, key = _client_certificate(tmp_path)
    sections = {"opcua": {"certificate_dir": str(tmp_path / "pki")}}
    node = start_node_client("check_cell.js", cert, key)
    try:
        with served_cell(tmp_path, Listen(opcua="127.0.0.1:0"), sections=sections) as cell:
            cell.wait_for(lambda: cell.controller.stats.parts_done >= 2, what="2 parts")
            stdout, stderr = node.communicate(cell.urls["opcua"] + "\n", timeout=120)
            t_end = time.monotonic() + 30  # Completing finishes the washer in the gripper; then the run ends
            while cell.controller.state == State.COMPLETING and time.monotonic() < t_end:
                time.sleep(0.05)
            final = cell.controller.state
            lot_counts = cell.controller.stats
    finally:
        node.kill()
        node.wait()
    run = subprocess.CompletedProcess(node.args, node.returncode, stdout, stderr)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    out = json.loads(run.stdout.strip().splitlines()[-1])

    # refused without a user (no anonymous token offered) and with a wrong password
    assert out["anonymous"].startswith("refused") and "ANONYMOUS" in out["anonymous"].upper()
    assert out["badPassword"].startswith("refused")
    # found by its type, in the PackML namespace
    assert out["unit"] == {
        "nodeId": f"ns={out['namespaces']['cell']};s=WasherCell",
        "browseName": "WasherCell",
        "typeDefinition": "PackMLBaseObjectType",
    }
    # the nested state machines: Cleared > Running > Execute, StateNumber 6
    assert out["state"] == {"base": "Cleared", "machine": "Running", "execute": "Execute", "number": 6}
    assert set(out["availableTransitions"]) >= {
        "ExecuteToHolding",
        "ExecuteToSuspending",
        "ExecuteToCompleting",
    }
    assert out["unitMode"] == 1
    assert out["unitSupportedModes"] == {
        "dataType": "ProductionMaintenanceModeEnum",
        "modes": [
            {"value": 0, "name": "Invalid"},
            {"value": 1, "name": "Produce"},
            {"value": 2, "name": "Maintenance"},
            {"value": 3, "name": "Manual"},
        ],
    }
    # counters: this lot's Count, and AccCount over every lot of the trace DB (the earlier lot: 3 done, 1 reject,
    # 1 lost)
    (processed,) = out["counters"]["ProdProcessedCount"]
    (defective,) = out["counters"]["ProdDefectiveCount"]
    (consumed,) = out["counters"]["ProdConsumedCount"]
    assert processed["Count"] >= 2 and processed["AccCount"] == processed["Count"] + 3
    assert defective["AccCount"] == defective["Count"] + 1
    assert consumed["AccCount"] == consumed["Count"] + 4 and consumed["Count"] >= processed["Count"]
    assert processed["Unit"] == "pcs" and processed["Name"] == "washers processed"
    assert out["stateCumulativeTimeDims"] == [4, 18]  # [unit mode, state]
    # the methods: Hold and Unhold seen by the subscription, Start refused in Held by the state table
    assert out["calls"]["Hold"] == "Good" and out["heldSeen"]
    assert out["calls"]["StartInHeld"] == "BadInvalidState"
    assert out["calls"]["Unhold"] == "Good" and out["executeAgainSeen"]
    # the TR88 handshake stays
    assert (
        out["handshakeHold"] == {"write": ["Good", "Good"], "result": "Hold: done"}
        and out["handshakeHeldSeen"]
    )
    assert out["calls"]["UnholdAgain"] == "Good"
    # the unit's setpoint methods
    assert out["calls"]["SetMachSpeed"] == "Good" and out["machSpeed"] == 12.5
    assert out["calls"]["SetUnitModeInExecute"] == "BadInvalidState"  # the mode changes only at rest
    assert out["calls"]["SetParameter"] == "Good"  # a PackMLDescriptorDataType[] that node-opcua encoded
    assert out["calls"]["SetParameterUnknown"] == "BadInvalidArgument"  # no parameter with ID 99
    # a viewer reads, but its method call is refused and changes nothing
    assert out["viewerReads"] in ("Execute", "Suspending", "Suspended", "Unsuspending")
    assert "BadUserAccessDenied" in out["viewerHold"]
    assert "BadUserAccessDenied" in out["viewerWrite"]  # nor a TR88 command write
    assert out["operatorWritesStatus"].startswith("Bad")  # status nodes are read-only for everyone
    assert out["stateAfterViewer"] != "Held"
    # Complete (ToComplete, CntrlCmd 10) ends the lot
    assert out["calls"]["ToComplete"] == "Good" and out["completingSeen"]
    assert final == State.COMPLETE
    assert processed["AccCount"] - processed["Count"] == 3 and lot_counts.parts_done >= processed["Count"]


def test_part_counts_over_the_other_lots(tmp_path):
    db = tmp_path / "cell.db"
    _earlier_lot(db)
    trace = TraceDB(db, cell_id="sim")
    try:
        assert trace.part_counts() == {"done": 3, "reject": 1, "lost": 1}
        assert trace.part_counts(exclude_lot="LOT-OLD") == {"done": 0, "reject": 0, "lost": 0}
    finally:
        trace.close()
    other = TraceDB(db, cell_id="other")
    try:
        assert other.part_counts() == {"done": 0, "reject": 0, "lost": 0}
    finally:
        other.close()


@pytest.mark.slow  # builds the address space: a few seconds
def test_the_address_space_is_the_packml_types_with_stable_string_nodeids_as_the_readme_shows(capsys):
    from cell.cli import main

    assert main(["packtags", "map", "--opcua"]) == 0
    text = capsys.readouterr().out
    table = text.split("\n\n", 1)[1].rstrip("\n")
    readme = (Path(__file__).parents[1] / "README.md").read_text()
    assert f"```\n{table}\n```" in readme, "README: paste `cell packtags map --opcua` (from the table on)"
    for line in (
        "cell:WasherCell  Object  PackMLBaseObjectType",
        "PackML:ProdProcessedCount  Variable  PackMLCountDataType[]  r  WasherCell.Admin.ProdProcessedCount",
        "PackML:ToComplete  Method  method  call  WasherCell.BaseStateMachine.MachineState.ExecuteState.ToComplete",
        "PackML:UnitModeCurrent  Variable  ProductionMaintenanceModeEnum  r  WasherCell.Status.UnitModeCurrent",
        "cell:CntrlCmd  Variable  Int32  rw  WasherCell.Command.CntrlCmd",
    ):
        assert _squeezed(line) in _squeezed(text)


def _squeezed(text: str) -> str:
    return " ".join(text.split())


@needs_node_client
def test_the_served_nodeset_is_the_one_node_opcua_nodesets_ships():
    from cell.packtags.opcua_server import NODESET

    shipped = CLIENT / "node_modules" / "node-opcua-nodesets" / "nodesets" / NODESET.name
    assert NODESET.read_bytes() == shipped.read_bytes()


def test_every_packml_state_sits_in_the_nodesets_state_machines_with_its_number():
    """state_path against the specification's nodeset itself (read as XML, no server)."""
    import xml.etree.ElementTree as ET

    from cell.core.packml import Command
    from cell.packtags.opcua_server import _MACHINES, METHOD_COMMANDS, NODESET, SERVED, state_path

    ns = {"u": "http://opcfoundation.org/UA/2011/03/UANodeSet.xsd"}
    nodes = {n.get("NodeId"): n for n in ET.parse(NODESET).getroot() if n.get("NodeId")}
    by_name = {
        n.get("BrowseName").split(":", 1)[-1]: i for i, n in nodes.items() if n.tag.endswith("ObjectType")
    }

    def refs(node) -> set[tuple[str, str, str]]:
        return {
            (r.get("ReferenceType"), r.get("IsForward", "true"), r.text)
            for r in node.find("u:References", ns)
        }

    def states_of(type_name: str) -> dict[str, int]:
        """The type's states (StateType children) and their StateNumber."""
        out = {}
        for node in nodes.values():
            r = refs(node)
            if ("HasComponent", "false", by_name[type_name]) in r and (
                "HasTypeDefinition",
                "true",
                "i=2307",
            ) in r:
                (prop,) = [nodes[t] for k, f, t in r if k == "HasProperty" and f == "true"]
                out[node.get("BrowseName").split(":", 1)[1]] = int(
                    "".join(prop.find("u:Value", ns).itertext())
                )
        return out

    machines = [states_of(SERVED[m][0]) for m in _MACHINES]
    for state in State:
        path = state_path(state)
        leaf = max(i for i, name in enumerate(path) if name)
        assert machines[leaf][path[leaf]] == int(state), state
        for level, name in enumerate(path):
            assert name is None or name in machines[level], (state, level, name)
    assert set(METHOD_COMMANDS.values()) == set(Command)  # every PackML command is a method


def test_alarm_history_dates_raise_acknowledge_and_clear():
    from cell.ports.alarm_history import AlarmHistory
    from cell.ports.snapshot import AlarmTag

    h = AlarmHistory(size=2)

    def tag(alarm_id, code, acknowledged_by=None):
        return AlarmTag(alarm_id, 3, code, "warning", code.lower(), "see to it", acknowledged_by, "see to it")

    door = tag(7, "DOOR_OPEN")
    (seen,) = h.observe([door], 100.0)
    assert (seen.raised_t_s, seen.acked_t_s, seen.active) == (100.0, None, True)
    (seen,) = h.observe([tag(7, "DOOR_OPEN", "hmi:anna")], 105.0)
    assert (seen.raised_t_s, seen.acked_t_s) == (100.0, 105.0)
    assert h.observe([], 110.0) == ()
    (old,) = h.recent
    assert old.active is False and old.acked_t_s == 105.0
    h.observe([tag(8, "ESTOP")], 120.0)
    h.observe([tag(9, "ESTOP")], 130.0)
    assert [a.alarm_id for a in h.recent] == [9, 8]  # newest first, the oldest dropped beyond the size


def test_a_server_stop_that_never_ends_is_cut_short_and_its_connections_aborted(monkeypatch):
    """asyncua's stop waits until every client connection is gone; a client that connects while it closes
    (a reconnecting one) would keep the cell from stopping. The stop is bounded and aborts what is left."""
    import asyncio

    import cell.packtags.opcua_server as ops
    from cell.auth import Users

    aborted = []

    class _Transport:
        def abort(self) -> None:
            aborted.append(self)

    opc = ops.PackTagsOpcUa(None, Users([]), "127.0.0.1", 0)

    async def never_ends() -> None:
        await asyncio.Event().wait()

    monkeypatch.setattr(opc.server, "stop", never_ends)
    monkeypatch.setattr(opc.server, "bserver", type("B", (), {"iserver": type("I", (), {})()})())
    opc.server.bserver.iserver.asyncio_transports = [_Transport(), _Transport()]
    monkeypatch.setattr(ops, "STOP_TIMEOUT_S", 0.2)
    t0 = time.monotonic()
    asyncio.run(opc.stop())
    assert time.monotonic() - t0 < 2.0 and len(aborted) == 2
