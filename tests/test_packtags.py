"""PackTags without a network: the alarm action table, the snapshot of a running lot, the Modbus map, the
passwords, the same-origin rule, and the terminal's progress line naming the alarm and its action."""

from __future__ import annotations

import asyncio
import io

import pytest

from cell.auth import Users, hash_password, verify_password
from cell.config import UserSection, load_config
from cell.core import alarm_actions
from cell.core.interlocks import DEFAULT_TABLE
from cell.core.packml import Command, State
from cell.hmi.security import same_origin
from cell.packtags import modbus_map as mm
from cell.ports.hub import Hub
from cell.recipe import load_recipe
from cell.session import open_session


def test_alarm_actions_have_one_row_with_the_hmi_and_the_console_words():
    hmi = alarm_actions.action_text("PALLET_FULL", pallet=3)
    console = alarm_actions.action_text("PALLET_FULL", pallet=3, console=True)
    assert "pallet 3" in hmi and "Pallet exchanged" in hmi and "`" not in hmi and "type" not in hmi
    assert console == "exchange pallet 3, then type `pallet`"
    assert "`bin`" in alarm_actions.action_text("REJECT_BIN_FULL", console=True)
    for a in (*alarm_actions.TABLE, alarm_actions.OTHER_DEVICE, alarm_actions.UNKNOWN):
        assert "`" not in a.hmi and "type " not in a.hmi, f"{a.code}: console words on the HMI: {a.hmi}"
    # an interlock alarm's action is the interlock table's remedy, on both screens; a config's remedy wins
    door = next(r for r in DEFAULT_TABLE if r.alarm == "DOOR_OPEN")
    assert (
        alarm_actions.action_text("DOOR_OPEN")
        == door.remedy
        == alarm_actions.action_text("DOOR_OPEN", console=True)
    )
    assert alarm_actions.action_text("DOOR_OPEN", remedies={"DOOR_OPEN": "shut it"}) == "shut it"
    assert alarm_actions.lookup("DEVICE_NOT_INITIALIZED").number == alarm_actions.OTHER_DEVICE.number
    numbers = [a.number for a in alarm_actions.TABLE]
    assert len(numbers) == len(set(numbers))
    assert "pallet N" in alarm_actions.format_table()
    assert "type `pallet`" in alarm_actions.format_table(console=True)


def test_modbus_map_has_no_overlap_and_round_trips():
    used: set[int] = set()
    for r in mm.REGISTERS:
        span = set(range(r.address, r.address + r.words))
        assert not span & used, f"{r.name} overlaps"
        used |= span
    assert {100, 101, 102, 103, 104, *range(120, 126)} == mm.WRITABLE  # commands, the order registers
    reg = mm.BY_NAME["ProdProcessedCount"]
    assert mm.encode(reg, 70000) == [1, 70000 - 65536]
    assert mm.decode(reg, mm.encode(reg, 70000)) == 70000
    speed = mm.BY_NAME["CurMachSpeed"]
    assert mm.encode(speed, 12.34) == [123] and mm.decode(speed, [123]) == pytest.approx(12.3)
    assert mm.encode(speed, -5) == [0] and mm.encode(speed, 1e9) == [65535]
    text = mm.format_map()
    assert "101  100" in text and "CmdChangeRequest" in text


def test_passwords_and_roles():
    stored = hash_password("s3cret-pass")
    assert verify_password("s3cret-pass", stored) and not verify_password("other", stored)
    assert not verify_password("x", "not-a-hash")
    users = Users([UserSection(name="op", role="operator", password_hash=stored)])
    assert users.check("op", "s3cret-pass").may_command
    assert users.check("op", "wrong") is None and users.check("nobody", "s3cret-pass") is None
    cfg, _ = load_config("sim")
    roles = {u.name: u.role for u in cfg.users}
    assert roles == {"operator": "operator", "engineer": "engineer", "viewer": "viewer"}
    assert not Users(cfg.users).check("viewer", "viewer").may_command
    # the engineer authors and approves recipes but commands nothing (the HMI and OPC UA read one table)
    engineer = Users(cfg.users).check("engineer", "engineer")
    assert engineer.may_author and not engineer.may_command
    assert not Users(cfg.users).may_command("engineer")
    assert not users.check("op", "s3cret-pass").may_author


def test_same_origin_rule():
    assert same_origin({"origin": "http://127.0.0.1:8080"}, "127.0.0.1:8080")
    assert not same_origin({"origin": "http://evil.example"}, "127.0.0.1:8080")
    assert not same_origin({"referer": "http://evil.example/x"}, "127.0.0.1:8080")
    assert not same_origin({"origin": "null"}, "127.0.0.1:8080")
    assert same_origin({}, "127.0.0.1:8080")  # no browser: the CSRF token still has to match


def test_config_servers_bind_loopback_unless_named():
    cfg, _ = load_config("sim")
    assert cfg.hmi.host_port == ("127.0.0.1", 8080) and not cfg.hmi.enabled
    assert cfg.opcua.host_port[0] == "127.0.0.1" and cfg.packtags_modbus.host_port[0] == "127.0.0.1"
    from cell.config import parse_listen

    assert parse_listen("9000") == ("127.0.0.1", 9000)
    assert parse_listen("0.0.0.0:9000") == ("0.0.0.0", 9000)
    with pytest.raises(ValueError):
        parse_listen("host:port")


def test_snapshot_of_a_lot_and_the_progress_line_with_the_pallet_full_action(tmp_path, monkeypatch):
    """A small pallet and nobody to exchange it: the lot suspends blocked on PALLET_FULL; the snapshot says so
    and the terminal's progress line names the action."""
    from cell.cli.run import _Progress

    cfg, path = load_config("sim")
    cfg = cfg.model_copy(update={"simulation": cfg.simulation.model_copy(update={"operator": False})})
    recipe = load_recipe("ka-real")
    recipe = recipe.model_copy(update={"pallet": recipe.pallet.model_copy(update={"rows": 1, "cols": 4})})
    s = open_session(cfg, path, recipe, db_path=tmp_path / "cell.db", lot_id="LOT-P", parts=200)
    rows, cols = s.controller.settings.pallet_rows, s.controller.settings.pallet_cols
    err = io.StringIO()
    monkeypatch.setattr("sys.stderr", err)
    progress = _Progress(200)
    s.controller.on_progress = progress

    async def main():
        hub = Hub(s.controller)
        task = asyncio.create_task(s.run())
        for _ in range(2000):
            if s.controller.state == State.SUSPENDED and s.controller.active_alarm == "PALLET_FULL":
                break
            if task.done():
                break
            await asyncio.sleep(0.02)
        tags = hub.snapshot()
        version = hub.version
        s.controller.send(Command.ABORT, source="test")
        await hub.wait(version, timeout_s=5)
        s.controller.shutdown()
        await task
        return tags

    tags = asyncio.run(main())
    assert tags.state == State.SUSPENDED and tags.blocked and not tags.starved
    assert len(tags.pallet_occupied) == rows * cols == tags.good
    assert tags.processed == tags.good + tags.defective and tags.consumed >= tags.processed
    assert [a.code for a in tags.alarms] == ["PALLET_FULL"]
    assert tags.stop_reason == alarm_actions.BY_CODE["PALLET_FULL"].number
    assert Command.UNSUSPEND in tags.available_commands and Command.START not in tags.available_commands
    assert (
        tags.refusal(Command.START) == "Start is not accepted in Suspended"
        and tags.refusal(Command.HOLD) is None
    )
    assert tags.alarms[0].action.startswith(f"put an empty pallet in place of pallet {tags.pallet_id}")
    d = tags.to_dict()
    assert d["state"] == "Suspended" and d["state_number"] == 5 and "0,0" in d["pallet_occupied"]
    lines = err.getvalue()
    assert f"PALLET_FULL: exchange pallet {tags.pallet_id}, then type `pallet`" in lines
