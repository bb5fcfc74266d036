"""The README against the code: the command reference exists (``--help`` exits 0 at every listed level),
every ``cell`` command shown in the README names a real command, every command the CLI has is in the
reference, the set-up commands are what CI runs, the example lab config validates, and the README's
pictures exist, are small and come from the docs script."""

from __future__ import annotations

import argparse
import functools
import importlib.util
import re
import struct
from pathlib import Path

import pytest

from cell.cli import build_parser
from cell.config import CellConfig, load_config, resolve_path

REPO = Path(__file__).resolve().parents[1]
README = REPO / "README.md"
LAB = REPO / "cells" / "lab-example.yaml"
SETUP_RUN = "sh scripts/setup.sh && .venv/bin/cell run --sim --parts 100"
SETUP_TEST = "sh scripts/setup.sh && .venv/bin/python -m pytest -q -n 2 --dist loadfile"


def _readme() -> str:
    return README.read_text(encoding="utf-8")


def _section(text: str, heading: str) -> str:
    """The body of the ``## heading`` section (up to the next ``## ``)."""
    m = re.search(rf"^## {re.escape(heading)}\n(.*?)(?=^## |\Z)", text, flags=re.M | re.S)
    assert m, f"README has no '## {heading}' section"
    return m.group(1)


def _code_lines(text: str) -> list[str]:
    """Lines inside fenced code blocks."""
    lines, inside = [], False
    for line in text.splitlines():
        if line.startswith("```"):
            inside = not inside
            continue
        if inside:
            lines.append(line)
    return lines


@functools.cache
def _parser() -> argparse.ArgumentParser:
    """The CLI's parser, built once: these tests read it (and print help from it) hundreds of times."""
    return build_parser()


def _subparsers(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return dict(action.choices)
    return {}


def _command_path(tokens: list[str]) -> tuple[str, ...]:
    """The nested sub-commands of ``cell`` named in ``tokens``, skipping the options (and their values) given
    between them, e.g. ``device robot --host H state`` -> ``("device", "robot", "state")``."""
    parser, path = _parser(), []
    it = iter(tokens)
    for tok in it:
        if tok.startswith("-"):
            action = parser._option_string_actions.get(tok.split("=", 1)[0])
            if action is not None and action.nargs != 0 and "=" not in tok:
                next(it, None)  # the option's value
            continue
        subs = _subparsers(parser)
        if tok not in subs:
            break
        path.append(tok)
        parser = subs[tok]
    return tuple(path)


def _all_leaf_commands() -> set[tuple[str, ...]]:
    """Every command path of the CLI that has no further sub-commands."""
    out: set[tuple[str, ...]] = set()

    def walk(parser: argparse.ArgumentParser, path: tuple[str, ...]) -> None:
        subs = _subparsers(parser)
        if not subs:
            out.add(path)
        for name, sub in subs.items():
            walk(sub, (*path, name))

    walk(_parser(), ())
    return out


def _reference_commands() -> list[tuple[str, ...]]:
    rows = []
    for line in _code_lines(_section(_readme(), "Command reference")):
        cmd = line.split("#", 1)[0].split()
        if cmd:
            assert cmd[0] == "cell", f"command reference line does not start with 'cell': {line!r}"
            rows.append(tuple(cmd[1:]))
    return rows


def _shown_commands() -> list[list[str]]:
    """Every ``cell ...`` invocation in the README's code blocks (also as ``.venv/bin/cell`` or after sudo)."""
    shown = []
    for line in _code_lines(_readme()):
        for part in line.split("&&"):
            tokens = part.split("#", 1)[0].split()
            while tokens and tokens[0] == "sudo":
                tokens = tokens[1:]
            if tokens and tokens[0] in ("cell", ".venv/bin/cell"):
                shown.append(tokens[1:])
    return shown


def _help_exit_code(args: list[str], capsys) -> int:
    with pytest.raises(SystemExit) as exc:
        _parser().parse_args([*args, "--help"])
    out = capsys.readouterr().out
    assert out.startswith("usage: cell"), f"cell {' '.join(args)} --help printed no usage"
    return exc.value.code


# ------------------------------------------------------------------------------------ command reference


def test_every_reference_command_has_help_exiting_0(capsys):
    rows = _reference_commands()
    assert len(rows) >= 20
    for row in rows:
        assert _command_path(list(row)) == row, f"'cell {' '.join(row)}' is not a command of the CLI"
        assert _help_exit_code(list(row), capsys) == 0, f"cell {' '.join(row)} --help"


def test_every_level_above_the_reference_commands_has_help(capsys):
    levels = {row[:k] for row in _reference_commands() for k in range(len(row))}
    assert () in levels
    for level in sorted(levels):
        assert _help_exit_code(list(level), capsys) == 0, f"cell {' '.join(level)} --help"


def test_reference_lists_every_command_of_the_cli():
    missing = _all_leaf_commands() - set(_reference_commands())
    assert not missing, "README command reference lacks: " + ", ".join(
        "cell " + " ".join(m) for m in sorted(missing)
    )


def test_every_command_shown_in_the_readme_exists():
    shown = _shown_commands()
    assert len(shown) >= 30
    leaves = _all_leaf_commands()
    for tokens in shown:
        path = _command_path(tokens)
        assert path in leaves, (
            f"README shows 'cell {' '.join(tokens)}', which is no complete command of the CLI"
        )


# ------------------------------------------------------------------------------------ set-up commands


def test_setup_section_has_exactly_the_two_commands_and_ci_runs_the_second():
    lines = [
        ln.strip()
        for ln in _code_lines(_section(_readme(), "Set-up: two commands for a fresh Debian machine"))
    ]
    assert [ln for ln in lines if ln] == [SETUP_RUN, SETUP_TEST]
    ci = (REPO / ".ci" / "run").read_text(encoding="utf-8")
    assert SETUP_TEST in ci.splitlines()
    assert (REPO / "scripts" / "setup.sh").is_file()


# ------------------------------------------------------------------------------------ the lab config


def test_lab_example_validates_as_a_real_cell():
    cfg, path = load_config(LAB)
    assert isinstance(cfg, CellConfig) and path == LAB
    assert not cfg.all_simulated
    d = cfg.devices
    assert (d.feeder.kind, d.feeder.port) == ("anyfeed", "/dev/ttyUSB0")
    assert (d.robot.kind, d.robot.port) == ("vplus", 1234)
    assert d.feeder_camera.kind == d.inspection_camera.kind == "gige"
    assert d.feeder_camera.id != d.inspection_camera.id
    assert d.io.kind == "modbus"
    # relative paths resolve next to the config; a missing calibration file is fine at validation time
    assert resolve_path(path, cfg.calibration.file) == REPO / "cells" / "calib" / "feeder.yaml"
    assert resolve_path(path, cfg.model.file).parent == REPO / "cells" / "models"
    # a real cell must never take a served simulator twin for its pallet operator
    assert cfg.simulation.operator is False


def test_lab_example_io_map_and_poses_are_usable_by_the_adapters():
    from adapters.modbus_io import IOMap
    from cell.assemble import cell_poses

    cfg, _ = load_config(LAB)
    io_map = IOMap.from_dict({**cfg.devices.io.map, "device_id": cfg.devices.io.device_id}, where="io")
    assert io_map == IOMap.from_dict(io_map.to_dict())
    assert io_map.to_dict() == IOMap(device_id=cfg.devices.io.device_id).to_dict()  # README: the default map
    poses = cell_poses(cfg)
    for name in ("safe", "inspection", "pallet_origin", "reject_drop"):
        assert cfg.workspace.contains(getattr(poses, name)), name


def test_lab_example_mentions_the_papers_feeder_frame_and_how_to_calibrate():
    text = LAB.read_text(encoding="utf-8")
    assert "10.546, -695.157, 64.996, -73.294, 179.571, -73.027" in text
    assert "cell vision calibrate plane" in text and "cell vision calibrate intrinsics" in text
    assert "REPLACE" in text


# ------------------------------------------------------------------------------------ pictures


def test_readme_pictures_exist_are_small_pngs_and_made_by_the_script():
    pictures = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", _readme())
    hmi = {f"docs/hmi-{page}.png" for page in ("overview", "cameras", "pallet", "lot")}
    studio = {
        f"docs/studio-{step}.png"
        for step in ("list", "rule", "measured", "rendered", "label", "refused", "approved", "lot")
    }
    assert (
        set(pictures)
        == {
            "docs/feeder-identify.png",
            "docs/closeup-inspect.png",
            "docs/recipe-qualify.png",
            "docs/report-screenshot.png",
        }
        | hmi
        | studio
    )
    script = (REPO / "scripts" / "make_docs_images.py").read_text(encoding="utf-8")
    script += (REPO / "scripts" / "report-screenshot.sh").read_text(encoding="utf-8")  # the HTML report's
    assert {f"docs/hmi-{page}.png" for page in _docs_script().HMI_PAGES} == hmi  # made with --hmi
    assert {f"docs/studio-{step}.png" for step in _docs_script().STUDIO_STEPS} == studio  # made with --studio
    for rel in pictures:
        p = REPO / rel
        assert p.is_file(), f"{rel} missing: run scripts/make_docs_images.py (--hmi, --studio for the HMI's)"
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert p.stat().st_size <= 300 * 1024, f"{rel} is {p.stat().st_size} bytes"
        if rel in hmi | studio:  # the panel's size
            assert struct.unpack(">II", p.read_bytes()[16:24]) == (1024, 768), rel
        else:
            assert Path(rel).name in script


def _docs_script():
    spec = importlib.util.spec_from_file_location(
        "make_docs_images", REPO / "scripts" / "make_docs_images.py"
    )
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_docs_script_closeup_finds_the_rendered_defects():
    mod = _docs_script()
    from cell.recipe import load_recipe

    raw, picture, summary = mod.closeup_picture(load_recipe("ka-real"), 29.5, seed=7)
    assert raw.shape == mod.CLOSEUP_SIZE_RC and picture.shape == (*raw.shape, 3)
    assert summary["verdict"] == "defect"
    assert sorted(summary["defects"]) == sorted(summary["rendered_defects"])
    shown = mod.for_display(raw)
    assert shown.dtype == raw.dtype and not (shown % 4).any()
    # the committed picture is what the script makes: running it rewrites no tracked file
    import cv2
    import numpy as np

    assert np.array_equal(cv2.imread(str(REPO / "docs" / "closeup-inspect.png"), cv2.IMREAD_COLOR), picture)
