"""One trace DB that holds several cells: every reader (HMI pages, `cell lot`, `cell report`) reads the cell its
config names, never a refusal or a 500 because other cells' rows are there too."""

from __future__ import annotations

import json

import pytest

from cell.cli import main
from cell.servers import Listen
from cell.trace import TraceDB
from tests.served_cell import served_cell
from tests.test_packtags_servers import _Browser


def _other_cell(db, cell: str = "sim-wire", lot: str = "WIRE-1") -> None:
    """What `cell run --config cells/sim-wire.yaml` leaves in a DB: its own lot, pallet, part and alarm rows."""
    with TraceDB(db, cell_id=cell) as t:
        t.start_lot(lot, recipe_name="ka-real", recipe_digest="d")
        t.load_pallet(4, 6)
        pid = t.new_part(lot, status="done", verdict="good")
        t.raise_alarm(lot, "OTHER_CELL_ALARM", "warning", "an alarm of the other cell", part_id=pid)


def test_cell_lot_and_report_read_the_cell_of_their_config(tmp_path, capsys):
    db = tmp_path / "cell.db"
    with TraceDB(db, cell_id="sim") as t:
        t.start_lot("SIM-1", recipe_name="ka-real", recipe_digest="d")
        t.load_pallet(5, 8)
        t.new_part("SIM-1", status="done", verdict="reject")
    _other_cell(db)
    capsys.readouterr()
    assert main(["lot", "status", "--db", str(db), "--json"]) == 0  # the default config's cell: sim
    s = json.loads(capsys.readouterr().out)
    assert s["open_lots"] == ["SIM-1"] and (s["pallet"]["rows"], s["pallet"]["cols"]) == (5, 8)
    assert main(["lot", "status", "--db", str(db), "--config", "cells/sim-wire.yaml", "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["open_lots"] == ["WIRE-1"] and (s["pallet"]["rows"], s["pallet"]["cols"]) == (4, 6)
    assert main(["lot", "bin", "--db", str(db), "--config", "cells/sim-wire.yaml"]) == 0
    assert capsys.readouterr().out == "reject bin emptied\n"
    with TraceDB(db, cell_id="sim-wire", readonly=True) as t, TraceDB(db, cell_id="sim", readonly=True) as u:
        assert [a["action"] for a in t.operator_actions()] == ["bin_emptied"] and u.operator_actions() == []
    assert main(["report", "--db", str(db), "--json"]) == 0
    groups = json.loads(capsys.readouterr().out)["groups"]
    assert [(g["key"], g["cells"]) for g in groups] == [("SIM-1", ["sim"])]
    assert main(["report", "--db", str(db), "--config", "cells/sim-wire.yaml", "--json"]) == 0
    assert [g["key"] for g in json.loads(capsys.readouterr().out)["groups"]] == ["WIRE-1"]
    assert main(["report", "--db", str(db), "--cell", "all", "--json"]) == 0
    assert {g["key"] for g in json.loads(capsys.readouterr().out)["groups"]} == {"SIM-1", "WIRE-1"}


@pytest.mark.slow  # a served cell with its HMI: seconds
def test_hmi_history_pages_of_a_db_with_another_cell(tmp_path):
    _other_cell(tmp_path / "cell.db")
    # the HMI stays up after the short lot's Complete: the pages are read after it
    with served_cell(
        tmp_path, Listen(hmi="127.0.0.1:0"), parts=3, time_scale=0.0, exit_states=frozenset()
    ) as cell:
        cell.wait_for(lambda: cell.controller.stats.parts_done >= 1, what="a part done")
        op = _Browser(cell.urls["hmi"])
        op.login("viewer", "viewer")
        parts, lot, alarms = op.get("parts"), op.get("lot"), op.get("alarms")  # each 200, or urlopen raises
        assert "LOT-SRV-" in parts and "WIRE-1" not in parts
        assert "LOT-SRV" in lot
        assert "OTHER_CELL_ALARM" not in alarms


def test_a_report_of_a_cell_without_lots_says_which_cells_the_db_holds(tmp_path, capsys):
    db = tmp_path / "cell.db"
    _other_cell(db, cell="press-7", lot="P1")
    with TraceDB(db, cell_id="press-7") as t:
        t.new_part("P1", status="done", verdict="good")
    capsys.readouterr()
    assert main(["report", "--db", str(db), "--json"]) == 0  # the default config's cell (sim) has no lots
    out = capsys.readouterr()
    assert json.loads(out.out)["groups"] == []
    assert "holds no lots of cell sim; its cells: press-7 (--cell NAME, --cell all)" in out.err
    assert main(["report", "--db", str(db), "--cell", "press-7", "--json"]) == 0
    assert [g["key"] for g in json.loads(capsys.readouterr().out)["groups"]] == ["P1"]
