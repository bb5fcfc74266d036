"""Recipes: shipped files validate, bad files are refused with the field path through the CLI, digests
are canonical, and `cell recipe new` derives and writes atomically."""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest
import yaml

from cell.cli import main
from cell.errors import RecipeError
from cell.recipe import RECIPES_DIR, derive_recipe, list_recipes, load_recipe

BASE = RECIPES_DIR / "ka-20.yaml"


def _text() -> str:
    return BASE.read_text(encoding="utf-8")


def _replace(old: str, new: str) -> Callable[[str], str]:
    def edit(text: str) -> str:
        assert old in text, old
        return text.replace(old, new, 1)

    return edit


def _run(capsys, *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out = capsys.readouterr()
    return code, out.out, out.err


# (id, edit of ka-20.yaml, substrings the one-line error must contain)
BAD = [
    ("yaml-syntax", _replace("  od_mm: 20.0", "  od_mm: [20.0"), [":8:", "YAML syntax error"]),
    ("tab-indent", _replace("  od_mm: 20.0", "\tod_mm: 20.0"), [":7:1", "YAML syntax error"]),
    ("duplicate-key", _replace("  od_mm: 20.0", "  od_mm: 20.0\n  od_mm: 21.0"), ["duplicate key 'od_mm'"]),
    ("empty-file", lambda t: "", ["empty file"]),
    ("comments-only", lambda t: "# nothing here\n", ["empty file"]),
    ("top-level-list", lambda t: "- ka-20\n", ["top level must be a mapping"]),
    (
        "unknown-key",
        _replace("  od_mm: 20.0", "  od_mm: 20.0\n  colour: red"),
        ["geometry.colour = 'red'", "unknown key", "allowed: od_mm"],
    ),
    ("unknown-section", lambda t: t + "camera: {}\n", ["camera = {}", "unknown key"]),
    (
        "wrong-type",
        _replace("od_mm: 20.0", "od_mm: twenty"),
        ["geometry.od_mm = 'twenty'", "must be a number"],
    ),
    ("bool-for-number", _replace("tooth_count: 21", "tooth_count: yes"), ["geometry.tooth_count = True"]),
    (
        "out-of-range",
        _replace("od_mm: 20.0", "od_mm: 300.0"),
        ["geometry.od_mm = 300.0", "must be <= 40", "outer diameter"],
    ),
    ("missing-field", _replace("  od_mm: 20.0\n", ""), ["geometry.od_mm", "required field is missing"]),
    ("missing-section", lambda t: t[: t.index("robot:")], ["robot", "required field is missing"]),
    (
        "schema-version",
        _replace("schema_version: 1", "schema_version: 2"),
        ["schema_version = 2", "must be 1"],
    ),
    ("bad-name", _replace("name: ka-20", "name: KA 20"), ["name = 'KA 20'", "must match"]),
    (
        "id-not-below-root",
        _replace("id_mm: 14.0", "id_mm: 18.0"),
        ["geometry.id_mm = 18.0", "< root_d_mm (17.4)"],
    ),
    ("root-not-below-od", _replace("root_d_mm: 17.4", "root_d_mm: 20.5"), ["geometry.root_d_mm = 20.5"]),
    (
        "tooth-length-vs-diameters",
        _replace("tooth_length_mm: 1.3", "tooth_length_mm: 2.5"),
        ["geometry.tooth_length_mm = 2.5", "(od_mm - root_d_mm) / 2 = 1.300"],
    ),
    (
        "notch-off-grid",
        _replace("[60, 180, 300]", "[60, 185, 300]"),
        ["geometry.notch_positions_deg.1 = 185.0", "pitch grid"],
    ),
    (
        "tooth-count-vs-pitch",
        _replace("tooth_count: 21", "tooth_count: 20"),
        ["geometry.tooth_count = 20", "360 / pitch_deg = 24"],
    ),
    ("pitch-not-dividing-360", _replace("pitch_deg: 15.0", "pitch_deg: 17.0"), ["geometry.pitch_deg = 17.0"]),
    (
        "tooth-too-wide-for-pitch",
        _replace("tooth_width_mm: 1.6", "tooth_width_mm: 2.2"),
        ["geometry.tooth_width_mm = 2.2", "pitch arc"],
    ),
    (
        "speed-out-of-range",
        _replace("flip: {reps: 2, speed: 6}", "flip: {reps: 2, speed: 11}"),
        ["feeder.flip.speed = 11", "must be <= 10"],
    ),
    (
        "purge-reps-out-of-range",
        _replace("purge: {reps: 64", "purge: {reps: 200"),
        ["feeder.purge.reps = 200", "must be <= 127"],
    ),
    (
        "bad-strategy-action",
        _replace("then: feed-backward", "then: shake"),
        ["feeder.strategy.7.then = 'shake'", "must be 'pick'"],
    ),
    (
        "bad-strategy-condition",
        _replace('{total: ">40"}', '{total: "about 40"}'),
        ["feeder.strategy.4.when.total = 'about 40'", "<op><count>"],
    ),
    (
        "strategy-without-default-row",
        _replace("    - {when: {}, then: flip}\n", ""),
        ["feeder.strategy.10.when", "last row must be the default"],
    ),
    (
        "pallet-pitch-below-od",
        _replace("pitch_x_mm: 25.0", "pitch_x_mm: 15.0"),
        ["pallet.pitch_x_mm = 15.0", "geometry.od_mm (20.0)"],
    ),
    (
        "grip-mode",
        _replace("grip_with: open", "grip_with: pinch"),
        ["robot.grip_with = 'pinch'", "'open' or 'close'"],
    ),
    (
        "fill-window",
        _replace("fill_min: 0.2", "fill_min: 0.95"),
        ["vision.feeder.fill_min = 0.95", "< fill_max"],
    ),
    (
        "min-confidence",
        _replace("min_confidence: 0.8", "min_confidence: 0.3"),
        ["vision.orientation.min_confidence = 0.3", ">= 0.5"],
    ),
]


@pytest.mark.parametrize(("edit", "expected"), [b[1:] for b in BAD], ids=[b[0] for b in BAD])
def test_bad_recipe_refused_by_cli(tmp_path: Path, capsys, edit, expected):
    bad = tmp_path / "bad.yaml"
    bad.write_text(edit(_text()), encoding="utf-8")
    before = sorted(tmp_path.iterdir())

    code, out, err = _run(capsys, "recipe", "validate", str(bad))
    assert code == 2
    assert out == ""
    line = err.strip()
    assert "\n" not in line
    assert line.startswith(f"cell: error: {bad}")
    for piece in expected:
        assert piece in line

    derived = tmp_path / "derived.yaml"
    code, out, err = _run(capsys, "recipe", "new", "--from", str(bad), "-o", str(derived))
    assert code == 2 and err.startswith("cell: error: ")
    assert sorted(tmp_path.iterdir()) == before  # nothing written, no temp file left


def test_bad_recipe_error_names_field_path_value_and_bound(tmp_path: Path):
    bad = tmp_path / "x.yaml"
    bad.write_text(_text().replace("od_mm: 20.0", "od_mm: 300.0"), encoding="utf-8")
    with pytest.raises(RecipeError) as exc:
        load_recipe(bad)
    assert exc.value.where == str(bad)
    assert exc.value.message.startswith("geometry.od_mm = 300.0: must be <= 40")


def test_several_errors_are_reported_on_one_line(tmp_path: Path):
    bad = tmp_path / "x.yaml"
    text = _text().replace("speed: 6}", "speed: 60}").replace("od_mm: 20.0", "od_mm: 300.0")
    bad.write_text(text, encoding="utf-8")
    with pytest.raises(RecipeError) as exc:
        load_recipe(bad)
    assert "geometry.od_mm = 300.0" in exc.value.message and "speed = 60" in exc.value.message
    assert "; " in exc.value.message and "(and " in exc.value.message


def test_validate_many_files_json(tmp_path: Path, capsys):
    bad = tmp_path / "bad.yaml"
    bad.write_text("", encoding="utf-8")
    code, out, err = _run(capsys, "recipe", "validate", str(BASE), str(bad), "--json")
    assert code == 2
    data = json.loads(out)
    assert [r["ok"] for r in data["results"]] == [True, False]
    assert data["results"][0]["digest"] == load_recipe(BASE).digest
    assert "empty file" in data["results"][1]["error"]


def test_unknown_recipe_name(capsys):
    code, _, err = _run(capsys, "recipe", "show", "ka-99")
    assert code == 2 and "no recipe named 'ka-99'" in err and "ka-20" in err


def test_missing_file(tmp_path: Path, capsys):
    code, _, err = _run(capsys, "recipe", "validate", str(tmp_path / "nope.yaml"))
    assert code == 2 and "file not found" in err


# --- shipped recipes ---------------------------------------------------------------------------------


def test_shipped_recipes_validate(capsys):
    names = list_recipes()
    assert {"ka-15", "ka-20", "ka-26", "ka-real"} <= set(names)
    files = [str(RECIPES_DIR / f"{n}.yaml") for n in names]
    code, out, _ = _run(capsys, "recipe", "validate", *files)
    assert code == 0 and out.count("ok ") == len(names)


def test_shipped_sizes_span_the_family():
    ods = sorted(load_recipe(n).geometry.od_mm for n in ("ka-15", "ka-20", "ka-26"))
    assert ods[0] == 15.0 and ods[-1] == 26.5
    widths = [load_recipe(n).geometry.tooth_width_mm for n in ("ka-15", "ka-26")]
    assert widths == [1.4, 2.11]


def test_real_washer_recipe_matches_the_closeup():
    g = load_recipe("ka-real").geometry
    assert (g.tooth_count, g.pitch_deg, g.notch_positions_deg) == (15, 20.0, (60.0, 180.0, 300.0))
    assert g.positions == 18
    # tooth-tip to ring radius measured on the close-up: ~296 / 255 px
    assert g.od_mm / g.root_d_mm == pytest.approx(296 / 255, rel=0.02)
    assert 15.0 <= g.od_mm <= 26.5


def test_size_windows():
    r = load_recipe("ka-real")
    lo, hi = r.vision.feeder.size_window_px(r.geometry.od_mm, px_per_mm=2.2)
    assert (lo, hi) == pytest.approx((44 * 0.8, 44 * 1.2))
    assert r.vision.inspection.size_window_px(r.geometry.od_mm, 29.5) == (500.0, 650.0)  # a fixed window
    r15 = load_recipe("ka-15")  # the window from the rig's scale
    assert r15.vision.inspection.size_window_px(15.0, 38.0) == pytest.approx((15 * 38 * 0.85, 15 * 38 * 1.15))


def test_list_and_show(capsys):
    code, out, _ = _run(capsys, "recipe", "list")
    assert code == 0 and "ka-real" in out and "15 teeth" in out
    code, out, _ = _run(capsys, "recipe", "list", "--json")
    rows = json.loads(out)["recipes"]
    assert all(r["ok"] for r in rows)
    code, out, _ = _run(capsys, "recipe", "show", "ka-26", "--json")
    data = json.loads(out)
    assert data["name"] == "ka-26" and data["recipe"]["geometry"]["od_mm"] == 26.5
    assert data["digest"] == load_recipe("ka-26").digest
    assert data["recipe"]["feeder"]["feed-forward"] == {"reps": 2, "speed": 5}
    code, out, _ = _run(capsys, "recipe", "show", "ka-26")
    assert out.startswith("# ka-26") and yaml.safe_load(out)["geometry"]["tooth_count"] == 21
    code, out, _ = _run(capsys, "recipe", "show", "ka-26", "--strategy")
    assert "pickable_correct >= 1 -> pick" in out


def test_help_at_every_level():
    for argv in (["recipe", "--help"], ["recipe", "new", "--help"], ["recipe", "validate", "--help"]):
        with pytest.raises(SystemExit) as exc:
            main(argv)
        assert exc.value.code == 0


# --- digest ------------------------------------------------------------------------------------------


def test_digest_is_canonical(tmp_path: Path):
    original = load_recipe(BASE)
    data = yaml.safe_load(_text())
    # reorder every mapping, drop comments, respell equal values
    reordered = {k: data[k] for k in reversed(list(data))}
    reordered["geometry"] = {k: reordered["geometry"][k] for k in sorted(reordered["geometry"])}
    reordered["geometry"]["od_mm"] = 20  # int spelling of 20.0
    reordered["feeder"]["strategy"][2]["when"]["total"] = "==0"  # was 0
    other = tmp_path / "reordered.yaml"
    other.write_text("# another comment\n" + yaml.safe_dump(reordered, sort_keys=False), encoding="utf-8")
    assert load_recipe(other).digest == original.digest
    assert len(original.digest) == 64
    changed = tmp_path / "changed.yaml"
    changed.write_text(_text().replace("settle_s: 0.2", "settle_s: 0.25"), encoding="utf-8")
    assert load_recipe(changed).digest != original.digest


def test_to_yaml_round_trips(tmp_path: Path):
    for name in list_recipes():
        r = load_recipe(name)
        p = tmp_path / f"{name}.yaml"
        p.write_text(r.to_yaml(), encoding="utf-8")
        assert load_recipe(p).digest == r.digest


# --- authoring ---------------------------------------------------------------------------------------


def test_new_with_set_round_trip(tmp_path: Path, capsys):
    out_path = tmp_path / "ka-21.yaml"
    code, out, err = _run(
        capsys,
        "recipe",
        "new",
        "--from",
        "ka-20",
        "--set",
        "name=ka-21",
        "--set",
        "geometry.od_mm=21",
        "--set",
        "geometry.root_d_mm=18.4",
        "--set",
        "feeder.strategy.0.then=flip",
        "--set",
        "vision.feeder.size_px=[40, 50]",
        "-o",
        str(out_path),
        "--json",
    )
    assert code == 0, err
    info = json.loads(out)
    r = load_recipe(out_path)
    assert info == {"path": str(out_path), "name": "ka-21", "digest": r.digest}
    assert (r.geometry.od_mm, r.geometry.root_d_mm, r.feeder.strategy[0].then.value) == (21.0, 18.4, "flip")
    assert r.vision.feeder.size_px == (40.0, 50.0)
    assert out_path.read_text(encoding="utf-8").startswith("# Derived from ka-20")
    base = load_recipe("ka-20")
    assert r.robot == base.robot and r.digest != base.digest
    # the same derivation through the API gives the same recipe
    again = derive_recipe(
        base,
        [
            "name=ka-21",
            "geometry.od_mm=21",
            "geometry.root_d_mm=18.4",
            "feeder.strategy.0.then=flip",
            "vision.feeder.size_px=[40, 50]",
        ],
    )
    assert again.digest == r.digest

    # refuses to overwrite, then overwrites with --force
    before = out_path.read_bytes()
    code, _, err = _run(capsys, "recipe", "new", "--from", "ka-20", "-o", str(out_path))
    assert code == 2 and "--force" in err and out_path.read_bytes() == before
    code, _, _ = _run(capsys, "recipe", "new", "--from", "ka-20", "-o", str(out_path), "--force")
    assert code == 0 and load_recipe(out_path).digest == base.digest


@pytest.mark.parametrize(
    ("sets", "message"),
    [
        (["geometry.od_mm=300"], "geometry.od_mm = 300"),
        (["geometry.colour=red"], "geometry.colour = 'red': unknown key"),
        (["camera.exposure_us=100"], "no section 'camera'"),
        (["geometry.od_mm.x=1"], "is a value, not a section"),
        (["feeder.strategy.42.then=flip"], "no item 'feeder.strategy.42'"),
        (["geometry.od_mm"], "expected key.path=value"),
        (["geometry..od_mm=1"], "empty part"),
        (["geometry.notch_positions_deg=[60, 180"], "not valid YAML"),
        (["geometry.tooth_count=20"], "geometry.tooth_count = 20"),
    ],
)
def test_new_with_bad_set_writes_nothing(tmp_path: Path, capsys, sets, message):
    out_path = tmp_path / "out.yaml"
    argv = ["recipe", "new", "--from", "ka-20", "-o", str(out_path)]
    for s in sets:
        argv += ["--set", s]
    code, out, err = _run(capsys, *argv)
    assert code == 2, out
    assert message in err and err.count("\n") == 1
    assert list(tmp_path.iterdir()) == []


def test_new_refuses_non_yaml_output(tmp_path: Path, capsys):
    code, _, err = _run(capsys, "recipe", "new", "--from", "ka-20", "-o", str(tmp_path / "x.txt"))
    assert code == 2 and ".yaml" in err and list(tmp_path.iterdir()) == []


def test_console_entry_point_exit_code(tmp_path: Path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("schema_version: 1\nname: x\n", encoding="utf-8")
    proc = subprocess.run(
        [sys.executable, "-m", "cell", "recipe", "validate", str(bad)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 2
    assert "required field is missing" in proc.stderr and proc.stdout == ""
