"""``cell vision render``: a recipe's sample images rendered into a new folder with the label files qualify and
train read, whole or not at all; bad input is one line, exit 2, nothing written."""

from __future__ import annotations

import pytest

from cell import sample_render
from cell.cli import main
from cell.feeder_labels import read_points
from cell.qualify import CLOSEUP_COLUMNS, FEEDER_COLUMNS, read_labels


def _error(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0, err
    return err


def test_bad_input_is_one_line_exit_2_and_nothing_written(tmp_path, capsys):
    full = tmp_path / "full"
    full.mkdir()
    (full / "keep.txt").write_text("mine")
    assert main(["vision", "render", "ka-20", "--closeup", "1", "--out", str(full)]) == 2
    err = _error(capsys)
    assert err.startswith("cell: error: --out: ") and "not empty" in err
    assert [p.name for p in full.iterdir()] == ["keep.txt"]

    cases = {
        "no recipe named 'nope'": ["nope", "--closeup", "1"],
        "nothing to render": ["ka-20"],
        "no such folder": ["ka-20", "--closeup", "1", "--out", str(tmp_path / "a" / "b")],
    }
    for says, argv in cases.items():
        out = ["--out", str(tmp_path / "new")] if "--out" not in argv else []
        assert main(["vision", "render", *argv, *out]) == 2, argv
        assert says in _error(capsys), argv
    with pytest.raises(SystemExit) as exc:  # argparse: the range at the flag
        main(["vision", "render", "ka-20", "--feeder", "65", "--out", str(tmp_path / "new")])
    assert exc.value.code == 2 and "--feeder: 65: must be within 0..64" in _error(capsys)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["full"]  # no folder, no temporary one


def test_a_failure_midway_leaves_no_folder(tmp_path, monkeypatch, capsys):
    def broken(*_args, **_kw):
        raise OSError("disk full")

    monkeypatch.setattr(sample_render, "render_closeups", broken)
    with pytest.raises(OSError, match="disk full"):
        main(["vision", "render", "ka-20", "--feeder", "1", "--closeup", "1", "--out", str(tmp_path / "s")])
    assert list(tmp_path.iterdir()) == []


def test_renders_labelled_samples_into_an_empty_folder(tmp_path, capsys):
    out = tmp_path / "samples"
    out.mkdir()  # empty: taken
    assert (
        main(
            ["vision", "render", "ka-20", "--feeder", "1", "--closeup", "2", "--seed", "6", "--out", str(out)]
        )
        == 0
    )
    said = capsys.readouterr().out
    assert f"rendered ka-20 on sim into {out}:" in said and "1 good and 1 defective" in said
    assert sorted(p.name for p in (out / "feeder").iterdir()) == ["rendered-7.png"]
    points = read_points(out / "feeder_washers.csv")[out / "feeder" / "rendered-7.png"]
    counts = read_labels(out / "feeder_labels.csv", FEEDER_COLUMNS, "washers")["rendered-7.png"]
    # every washer has the side its truth gives; a touching pair is one washer of the identification's
    assert (
        0 < counts["washers"] <= len(points) and counts["correct"] + counts["incorrect"] == counts["pickable"]
    )
    closeups = read_labels(out / "closeup_labels.csv", CLOSEUP_COLUMNS, "teeth")
    assert closeups == {
        "closeup-1.png": {"teeth": 21, "notches": 3, "verdict": "ok", "px_per_mm": 29.5},
        "closeup-2.png": {"teeth": 20, "notches": 3, "verdict": "defect", "px_per_mm": 29.5},
    }
    assert sorted(p.name for p in (out / "closeup").iterdir()) == list(closeups)
