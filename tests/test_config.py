"""Cell configs: a bad one is refused with exit 2 and one line naming the file, the field path and the value;
the shipped ones validate."""

from __future__ import annotations

import copy
from pathlib import Path

import pytest
import yaml

from cell.cli import main
from cell.config import CELLS_DIR, load_config
from cell.errors import ConfigError
from cell.sim.wire_cell import endpoint_mismatches

BASE = yaml.safe_load((CELLS_DIR / "sim-wire.yaml").read_text())


def _write(tmp_path: Path, edit=None, text: str | None = None, name: str = "cell.yaml") -> Path:
    path = tmp_path / name
    if text is None:
        data = copy.deepcopy(BASE)
        edit(data)
        text = yaml.safe_dump(data, sort_keys=False)
    path.write_text(text)
    return path


def _refused(argv: list[str], capsys) -> str:
    assert main(argv) == 2
    captured = capsys.readouterr()
    assert captured.out == "", "nothing on stdout when the input is refused"
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1, captured.err
    return lines[0]


def _set(path: str, value):
    def edit(data):
        *parents, last = path.split(".")
        node = data
        for key in parents:
            node = node[key]
        node[last] = value

    return edit


BAD = [
    # (case, edit, substrings the message must contain: field path and value)
    (
        "unknown key in a device",
        _set("devices.robot.speed", 3),
        ["devices.robot", "speed", "3", "unknown key"],
    ),
    (
        "unknown key in simulation",
        _set("simulation.feeder_prot", 4001),
        ["simulation.feeder_prot", "4001", "unknown key"],
    ),
    ("unknown top-level key", _set("cameras", {}), ["cameras", "unknown key"]),
    ("wrong device kind", _set("devices.feeder.kind", "anyfed"), ["devices.feeder", "anyfed", "anyfeed"]),
    (
        "device port out of range",
        _set("devices.robot.port", 70000),
        ["devices.robot", "port", "70000", "65535"],
    ),
    ("simulator port out of range", _set("simulation.io_port", 80), ["simulation.io_port", "80", "1024"]),
    (
        "pose outside the workspace",
        _set("poses.safe", [2000.0, 0.0, 260.0, 0.0, 180.0, 0.0]),
        ["poses.safe", "2000.0", "outside the workspace"],
    ),
    ("pose with 3 numbers", _set("poses.inspection", [1.0, 2.0, 3.0]), ["poses.inspection.3", "missing"]),
    (
        "both calibration sources",
        _set("calibration.file", "cal.json"),
        ["calibration.file", "cal.json", "exactly one of 'file' or 'synthetic'"],
    ),
    (
        "no calibration source",
        _set("calibration", {}),
        ["calibration.file", "exactly one of 'file' or 'synthetic'"],
    ),
    (
        "workspace min above max",
        _set("workspace.z_mm", [700.0, 0.0]),
        ["workspace.z_mm", "700.0", "min < max"],
    ),
    ("no model source", _set("model", {"seed": 3}), ["model.file", "exactly one of"]),
    (
        "PLC product number 0",
        _set("plc_orders", {"products": {0: "ka-20"}}),
        ["plc_orders.products.0", "= 0", "must be >= 1"],
    ),
]


@pytest.mark.parametrize("case,edit,expect", BAD, ids=[b[0] for b in BAD])
def test_bad_config_is_refused_naming_file_field_and_value(case, edit, expect, tmp_path, capsys):
    cfg = _write(tmp_path, edit)
    line = _refused(["run", "--config", str(cfg), "--parts", "1", "--db", str(tmp_path / "x.db")], capsys)
    assert str(cfg) in line, line
    for text in expect:
        assert text in line, f"{case}: {text!r} not in {line!r}"
    assert not (tmp_path / "x.db").exists(), "nothing written for a refused config"


def test_yaml_syntax_error_names_the_file(tmp_path, capsys):
    cfg = _write(tmp_path, text="schema_version: 1\nname: [unclosed\n")
    line = _refused(["run", "--config", str(cfg)], capsys)
    assert str(cfg) in line and "YAML syntax" in line


def test_missing_file_is_refused(tmp_path, capsys):
    line = _refused(["run", "--config", str(tmp_path / "nope.yaml")], capsys)
    assert "nope.yaml" in line and "not found" in line


def test_a_directory_is_not_a_config(tmp_path, capsys):
    line = _refused(["run", "--config", str(tmp_path)], capsys)
    assert str(tmp_path) in line and "directory" in line


def test_empty_file_is_refused(tmp_path, capsys):
    cfg = _write(tmp_path, text="")
    line = _refused(["run", "--config", str(cfg)], capsys)
    assert str(cfg) in line


def test_bad_io_map_is_refused_by_the_wire_cell_naming_the_signal(tmp_path, capsys):
    cfg = _write(tmp_path, _set("devices.io.map.inputs.door_closed", {"address": 0}))
    line = _refused(["sim", "endpoints", "--config", str(cfg)], capsys)
    assert str(cfg) in line and "devices.io.map.inputs.door_closed.address" in line and "part_present" in line


def test_two_cameras_on_one_address_are_refused(tmp_path, capsys):
    def edit(data):
        data["simulation"]["inspection_camera_ip"] = "127.0.0.1"
        data["devices"]["inspection_camera"]["id"] = "127.0.0.1"

    line = _refused(["sim", "serve", "--config", str(_write(tmp_path, edit))], capsys)
    assert "simulation.inspection_camera_ip" in line and "127.0.0.1" in line


def _local_configs() -> set[str]:
    """Configs a user makes in cells/ during bring-up (git-ignored there, e.g. the README's cells/lab.yaml):
    theirs to check with `cell config validate`, not part of what ships."""
    ignore = CELLS_DIR.parent / ".gitignore"
    lines = ignore.read_text().splitlines() if ignore.exists() else []
    return {x.removeprefix("/cells/") for x in lines if x.startswith("/cells/")}


SHIPPED = sorted(p for p in CELLS_DIR.glob("*.yaml") if p.name not in _local_configs())


def test_a_local_copy_is_not_taken_for_a_shipped_config():
    assert "lab.yaml" in _local_configs() and "lab-example.yaml" in {p.name for p in SHIPPED}


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.name)
def test_shipped_configs_validate(path):
    cfg, where = load_config(path)
    assert where == path and cfg.name == path.stem
    for name in ("safe", "inspection", "pallet_origin", "reject_drop"):
        assert cfg.workspace.contains(cfg.pose(name))


def test_shipped_configs_resolve_by_name():
    assert load_config("sim")[0].all_simulated
    wire, _ = load_config("sim-wire")
    assert not wire.all_simulated
    assert endpoint_mismatches(wire) == [], "every adapter of sim-wire.yaml points at its simulator"


def test_unknown_config_name_is_an_input_error():
    with pytest.raises(ConfigError, match="file not found"):
        load_config("no-such-cell")
