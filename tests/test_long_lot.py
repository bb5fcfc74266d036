"""Lots finish: an empty hopper is reported at once (and refilled only by a simulated operator the config
asks for), and a 300-part lot on the default recipe and seed completes."""

from __future__ import annotations

import asyncio
import re
from pathlib import Path

import pytest

from cell.cli import main
from cell.config import load_config
from cell.core.packml import State
from cell.recipe import load_recipe
from cell.session import open_session

SIM_YAML = Path(__file__).resolve().parents[1] / "cells" / "sim.yaml"


def _config_without_operator(tmp_path: Path) -> Path:
    text = SIM_YAML.read_text(encoding="utf-8")
    assert "refill_parts: 400" in text
    p = tmp_path / "sim-no-refill.yaml"
    p.write_text(text.replace("refill_parts: 400", "refill_parts: 0"), encoding="utf-8")
    return p


def test_hopper_refills_are_off_unless_the_config_asks(tmp_path):
    from cell.config import SimulationSection

    assert SimulationSection().refill_parts == 0 and not SimulationSection().operator
    cfg, _ = load_config("sim")
    assert cfg.simulation.operator and cfg.simulation.refill_parts == 400
    cfg2, _ = load_config(str(_config_without_operator(tmp_path)))
    assert cfg2.simulation.refill_parts == 0


def test_hopper_zero_without_an_operator_raises_hopper_empty_and_ends(tmp_path, capsys):
    # An empty hopper is a config's choice (simulation.hopper_parts: 0); the --hopper option asks for >= 1
    # washers (tests/test_bad_input.py).
    cfg = _config_without_operator(tmp_path)
    text = cfg.read_text(encoding="utf-8")
    cfg.write_text(re.sub(r"hopper_parts: \d+", "hopper_parts: 0", text, count=1), encoding="utf-8")
    assert "hopper_parts: 0" in cfg.read_text(encoding="utf-8")
    args = ["run", "--config", str(cfg), "--parts", "5", "--quiet"]
    args += ["--db", str(tmp_path / "c.db"), "--log", str(tmp_path / "c.jsonl"), "--lot", "LOT-H0"]
    assert main(args) == 1
    out = capsys.readouterr().out
    assert "end state: Suspended" in out
    assert "alarm HOPPER_EMPTY" in out


def test_hopper_zero_with_the_simulated_operator_is_refilled_and_completes(tmp_path):
    cfg, path = load_config("sim")
    s = open_session(
        cfg, path, load_recipe("ka-real"), db_path=tmp_path / "c.db", lot_id="LOT-R", parts=3, hopper_parts=0
    )
    assert s.controller.operator.refill_parts == 400
    final = asyncio.run(s.run())
    assert final == State.COMPLETE
    assert [code for code, _ in s.controller.alarms if code != "PALLET_FULL"][0] == "HOPPER_EMPTY"
    books = s.sim.twin.conservation()
    assert books["ok"] and books["total"] == 400  # one refill poured in
    assert books["pallet"] + books["reject_bin"] == 3


@pytest.mark.slow
def test_300_part_lot_on_the_default_recipe_and_seed_completes(tmp_path, capsys):
    # Before piles were counted this lot ended Held with FLIP_BUDGET at 254 parts.
    args = ["run", "--sim", "--parts", "300", "--quiet", "--lot", "LOT-300"]
    args += ["--db", str(tmp_path / "c.db"), "--log", str(tmp_path / "c.jsonl")]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "end state: Complete" in out
    assert "FLIP_BUDGET" not in out
