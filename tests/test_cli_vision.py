"""`cell vision identify` / `cell vision train`: JSON contract, exit codes, model files, overlays."""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np
import pytest
from real_data import REAL

from cell.cli import main
from vision.identify import IdentifyParams, identify
from vision.imageio import read_gray, write_image_atomic
from vision.overlay import COLOURS_BGR, draw_identification


def _run(capsys, *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def _real(name: str) -> Path:
    p = REAL / name
    if not p.exists():
        pytest.skip(f"real data not available: {p}")
    return p


@pytest.mark.real_data
def test_identify_json_contract_on_real_image(capsys, tmp_path):
    img = _real("feeder/pyadept_test.png")
    overlay = tmp_path / "ov.png"
    code, out, err = _run(
        capsys, "vision", "identify", str(img), "--size-px", "35", "55", "--json", "--overlay", str(overlay)
    )
    assert code == 0, err
    assert len(out.strip().splitlines()) == 1
    data = json.loads(out)
    assert {"washers", "threshold", "n_components"} <= set(data)
    assert len(data["washers"]) == 7
    for w in data["washers"]:
        assert {"x", "y", "bbox", "area", "pickable", "orientation", "score"} <= set(w)
        assert len(w["bbox"]) == 4
        assert w["orientation"] == "unknown" and w["score"] is None
    import cv2

    ov = cv2.imread(str(overlay), cv2.IMREAD_COLOR)
    assert ov is not None and ov.shape == (1024, 768, 3)
    assert not np.array_equal(ov[:, :, 0], read_gray(img))  # boxes drawn


@pytest.mark.real_data
def test_identify_with_recipe(capsys):
    img = _real("feeder/pyadept_test.png")
    code, out, err = _run(
        capsys, "vision", "identify", str(img), "--recipe", "ka-real", "--size-px", "35", "55", "--json"
    )
    assert code == 0, err
    assert len(json.loads(out)["washers"]) == 7
    code, _, err = _run(capsys, "vision", "identify", str(img), "--recipe", "no-such-recipe")
    assert code == 2 and "no-such-recipe" in err


@pytest.mark.real_data
def test_identify_text_table(capsys):
    img = _real("feeder/VisionDemo_sw_on_feeder.png")
    code, out, _ = _run(capsys, "vision", "identify", str(img), "--size-px", "50", "70")
    assert code == 0
    assert "4 washers" in out.splitlines()[0]
    assert len(out.strip().splitlines()) == 2 + 4


def test_identify_missing_image_and_bad_arguments(capsys, tmp_path):
    code, out, err = _run(capsys, "vision", "identify", str(tmp_path / "absent.png"), "--json")
    assert code == 2 and out == ""
    assert len(err.strip().splitlines()) == 1 and "absent.png" in err
    not_image = tmp_path / "notes.png"
    not_image.write_text("hello")
    code, _, err = _run(capsys, "vision", "identify", str(not_image))
    assert code == 2 and "notes.png" in err
    img = tmp_path / "plate.png"
    write_image_atomic(img, np.full((64, 64), 200, np.uint8))
    code, _, err = _run(capsys, "vision", "identify", str(img), "--size-px", "60", "40")
    assert code == 2 and "--size-px" in err
    with pytest.raises(SystemExit) as exc:
        main(["vision", "identify", str(img), "--size-px", "abc", "40"])
    assert exc.value.code == 2
    capsys.readouterr()
    code, _, err = _run(capsys, "vision", "identify", str(img), "--model", str(tmp_path / "nomodel.model"))
    assert code == 2 and "nomodel.model" in err


def test_help_at_every_level(capsys):
    for argv in (["vision", "--help"], ["vision", "identify", "--help"], ["vision", "train", "--help"]):
        with pytest.raises(SystemExit) as exc:
            main(argv)
        assert exc.value.code == 0
        assert "usage" in capsys.readouterr().out


from sim_adapters import render  # noqa: E402


def _independent_images(tmp_path, specs):
    """Write independent-renderer frames: specs = (name, seed, orientation True/False/None)."""
    from independent_scenes import render_scene

    paths = {}
    for name, seed, orient in specs:
        img, truth = render_scene(seed, 45, orient)
        paths[name] = tmp_path / f"{name}.png"
        write_image_atomic(paths[name], img)
    return paths


def _train_argv(paths, correct, incorrect, out, *extra):
    return [
        "vision", "train",
        "--correct", *[str(paths[n]) for n in correct],
        "--incorrect", *[str(paths[n]) for n in incorrect],
        "--size-px", "40", "60", "--out", str(out), "--json", *extra,
    ]  # fmt: skip


@pytest.mark.slow  # three trainings of the seven classifiers through the CLI: about 7 s
def test_train_from_one_class_images_guards_and_gate(capsys, tmp_path):
    """The paper's way (all-correct and all-incorrect images) on frames of an independent renderer: one
    image per class is refused without --force; 2 + 2 images qualify with --force; images whose labels
    the pixels cannot support fail the gate, exit 1, nothing written."""
    paths = _independent_images(
        tmp_path, [("c1", 0, True), ("i1", 1, False), ("c2", 2, True), ("i2", 3, False), ("c3", 4, True)]
    )
    model = tmp_path / "m.model"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        code, out, err = _run(capsys, *_train_argv(paths, ["c1"], ["i1"], model))
        assert code == 2 and "fewer than 3" in err and "--force" in err and not model.exists()
        # The renderer's camera has its principal point off the image centre: the features align to it.
        code, out, err = _run(
            capsys,
            *_train_argv(
                paths, ["c1", "c2"], ["i1", "i2"], model, "--force", "--principal-point", "612", "301"
            ),
        )
        assert code == 0, err
        data = json.loads(out)
        assert "align optical_centre, principal point (612.0, 301.0) px" in data["table"]["features"]
        assert data["table"]["test_images"] == 4 and data["table"]["cv_folds"] == 2
        assert data["table"]["gate"]["failures"] == [] and len(data["table"]["rows"]) == 7
        assert model.is_file()
        # Correct washers labelled "incorrect": nothing in the pixels separates the two labels.
        bad = tmp_path / "bad.model"
        code, out, err = _run(capsys, *_train_argv(paths, ["c1", "c2"], ["c3", "i2"], bad, "--force"))
    assert code == 1 and "no classifier qualifies, not saved" in err, err
    # The refusal says what to do: the mislabelled image is named, and the missing principal point.
    steps = [line for line in err.splitlines() if line.startswith("cell: next: ")]
    assert any("check the labels of" in s and "c3.png" in s for s in steps), err
    assert any("--principal-point" in s for s in steps), err
    data = json.loads(out)
    assert data["model"] is None and data["table"]["chosen"] is None and not bad.exists()
    assert data["next_steps"] == [s.removeprefix("cell: next: ") for s in steps]


def test_train_principal_point_only_for_labelled_images(capsys, tmp_path):
    code, _, err = _run(
        capsys,
        "vision",
        "train",
        "--synthetic",
        "4",
        "--principal-point",
        "1",
        "2",
        "--out",
        str(tmp_path / "m"),
    )
    assert code == 2 and "--principal-point" in err and "image centre" in err
    code, _, err = _run(
        capsys, "vision", "train", "--synthetic", "4", "--config", str(tmp_path / "none.yaml"), "--out", "m"
    )
    assert code == 2 and "none.yaml" in err


def test_train_missing_image_writes_nothing(capsys, tmp_path):
    paths = _independent_images(tmp_path, [("i1", 1, False)])
    model2 = tmp_path / "never.model"
    code, _, err = _run(
        capsys,
        "vision",
        "train",
        "--correct",
        str(tmp_path / "gone.png"),
        "--incorrect",
        str(paths["i1"]),
        "--size-px",
        "38",
        "57",
        "--out",
        str(model2),
    )
    assert code == 2 and "gone.png" in err and not model2.exists()


def test_overlay_draws_where_the_washers_are():
    from sim_adapters.washer_model import WasherGeometry

    img, _ = render.random_feeder_scene(
        405, 12, WasherGeometry.kartridge(16.4), lighting=render.Lighting.backlit()
    )
    ident = identify(img, IdentifyParams.from_mm(16.4, 2.9, 0.2))
    ov = draw_identification(img, ident)
    assert ov.shape == (*img.shape, 3) and ov.dtype == np.uint8
    changed = np.any(ov != img[:, :, None], axis=2)
    # Every washer's box outline is drawn, and nothing is drawn far from all washers.
    for w in ident.washers:
        assert changed[w.top, w.left : w.left + w.width].mean() > 0.8
    far = np.ones(img.shape, bool)
    for w in ident.washers:
        far[max(0, w.top - 20) : w.top + w.height + 20, max(0, w.left - 5) : w.left + w.width + 60] = False
    assert not changed[far].any()
    pick = next(w for w in ident.washers if w.pickable)
    assert tuple(ov[pick.top, pick.left + pick.width // 2]) == COLOURS_BGR["unknown"]
