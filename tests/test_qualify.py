"""`cell recipe qualify`: the real images with ka-real and their labels pass; a wrong label fails naming the
image; the HTML page opens in headless Chromium."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import pytest
from real_data import REAL

from cell.cli import main

HERE = Path(__file__).resolve().parent

LABELS = HERE / "fixtures" / "real"


def _real() -> Path:
    if not (REAL / "feeder").is_dir() or not (REAL / "closeup").is_dir():
        pytest.skip(f"real data not available: {REAL}")
    return REAL


def _argv(real: Path, feeder_labels: Path, *extra: str) -> list[str]:
    return [
        "recipe", "qualify", "ka-real",
        "--feeder", str(real / "feeder"), "--labels", str(feeder_labels),
        "--closeup", str(real / "closeup"), "--closeup-labels", str(LABELS / "closeup_labels.csv"),
        *extra,
    ]  # fmt: skip


@pytest.mark.real_data
def test_real_images_qualify(capsys, tmp_path):
    real = _real()
    page = tmp_path / "q.html"
    assert main(_argv(real, LABELS / "feeder_labels.csv", "--html", str(page), "--json")) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["passed"] and out["recipe"] == "ka-real"
    by_name = {r["image"]: r for r in out["images"]}
    counts = {n: {c["name"]: c["measured"] for c in r["checks"]} for n, r in by_name.items()}
    assert (
        counts["pyadept_test.png"]["washers"] == 7 and counts["VisionDemo_sw_on_feeder.png"]["washers"] == 4
    )
    closeup = by_name["VisionDemo_sw_closeup.png"]
    assert counts["VisionDemo_sw_closeup.png"] == {"teeth": 15, "notches": 3, "verdict": "ok"}
    margins = {m["name"]: m for m in closeup["margins"]}
    assert set(margins) == {"pitch", "lean", "width", "length"}
    assert all(
        m["margin"] >= 0 and m["margin"] == pytest.approx(m["tolerance"] - m["worst_deviation"], abs=1e-3)
        for m in margins.values()
    )
    text = page.read_text()
    assert text.count("data:image/png;base64,") == 3 and "PASS" in text


@pytest.mark.real_data
def test_wrong_label_fails_naming_the_image(capsys, tmp_path):
    real = _real()
    wrong = tmp_path / "feeder.csv"
    wrong.write_text(
        (LABELS / "feeder_labels.csv").read_text().replace("pyadept_test.png,7,", "pyadept_test.png,8,")
    )
    assert main(_argv(real, wrong)) == 1
    cap = capsys.readouterr()
    assert "pyadept_test.png fails: washers 7 (label 8)" in cap.err
    assert "VisionDemo_sw_on_feeder.png" not in cap.err  # the others still pass
    assert "2 of 3 images pass: FAILED" in cap.out


@pytest.mark.real_data
def test_labels_must_match_the_folder(capsys, tmp_path):
    real = _real()
    extra = tmp_path / "feeder.csv"
    extra.write_text((LABELS / "feeder_labels.csv").read_text() + "absent.png,3,,\n")
    assert main(_argv(real, extra)) == 2
    assert "absent.png" in capsys.readouterr().err
    missing_row = tmp_path / "one.csv"
    missing_row.write_text("image,washers\npyadept_test.png,7\n")
    assert main(_argv(real, missing_row, "--px-per-mm", "3.0")) == 1
    assert "VisionDemo_sw_on_feeder.png fails: no row in the labels file" in capsys.readouterr().err
    orient = tmp_path / "orient.csv"
    orient.write_text(
        "image,washers,correct,px_per_mm\npyadept_test.png,7,7,2.2\nVisionDemo_sw_on_feeder.png,4,,3.0\n"
    )
    assert main(_argv(real, orient)) == 1
    assert "pyadept_test.png fails: orientation labelled but no --model given" in capsys.readouterr().err


def test_bad_labels_file_is_refused(capsys, tmp_path):
    (tmp_path / "f").mkdir()
    (tmp_path / "f" / "a.png").write_bytes(b"")
    bad = tmp_path / "l.csv"
    bad.write_text("image,washers\na.png,seven\n")
    assert main(["recipe", "qualify", "ka-real", "--feeder", str(tmp_path / "f"), "--labels", str(bad)]) == 2
    err = capsys.readouterr().err
    assert f"{bad}:2" in err and "washers 'seven'" in err


@pytest.mark.slow  # a headless chromium started: about 2 s
@pytest.mark.real_data
def test_page_renders_in_headless_chromium(capsys, tmp_path):
    real = _real()
    chromium = shutil.which("chromium")
    if chromium is None:
        pytest.skip("chromium is not installed (scripts/install-system-deps.sh installs it)")
    page = tmp_path / "q.html"
    assert main(_argv(real, LABELS / "feeder_labels.csv", "--html", str(page))) == 0
    shot = tmp_path / "shot.png"
    proc = subprocess.run(
        [
            chromium, "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
            "--disable-component-update", "--disable-sync", "--no-first-run",
            f"--user-data-dir={tmp_path / 'profile'}", "--window-size=1280,1100", f"--screenshot={shot}",
            page.as_uri(),
        ],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-2000:]
    import cv2

    img = cv2.imread(str(shot))
    assert img is not None and img.shape[:2] == (1100, 1280)
    # the page drew something: the overlays and tables, not a blank white window
    assert (img < 128).mean() > 0.05
