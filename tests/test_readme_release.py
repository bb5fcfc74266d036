"""The README's release walk, read from README.md itself and run as written (``out/`` in a temporary folder):
the measured recipe is created, qualifies on the lab washer's real images, shows as qualified, is approved; and
the walk on sample images rendered from the geometry: render, train, qualify with the model, approve (pinning it)."""

from __future__ import annotations

import shlex
import subprocess
import sys
from pathlib import Path

import pytest
from real_data import REAL

from cell.cli import main
from cell.recipe_release import versions
from cell.trace import TraceDB

REPO = Path(__file__).resolve().parents[1]
CELL = Path(sys.executable).parent / "cell"


def readme_release_commands(block: int = 0) -> list[list[str]]:
    """The ``cell ...`` lines (continuations joined) of code block ``block`` of the README's release section:
    0 the walk on the lab washer's real images, 1 the walk on images rendered from the geometry."""
    text = (REPO / "README.md").read_text(encoding="utf-8")
    section = text.split("\n### Releasing a recipe: versions, qualification and approval\n", 1)[1]
    section = section.split("\n### ", 1)[0].split("\n## ", 1)[0]
    code = section.split("```sh\n")[1 + block].split("```", 1)[0].replace("\\\n", " ")
    return [shlex.split(line, comments=True) for line in code.splitlines() if line.startswith("cell ")]


def run_walk(commands: list[list[str]], tmp_path: Path, capsys=None) -> list[str]:
    """Each command run as written from the repository root, ``out/`` being ``tmp_path``; their stdouts. Each
    in a new process, or with ``capsys`` through the CLI's ``main`` in this one (the same argv, without a
    second of start-up per command)."""
    outputs = []
    for argv in commands:
        args = [a.replace("out/", f"{tmp_path}/") for a in argv[1:]]
        if capsys is None:
            p = subprocess.run([str(CELL), *args], cwd=REPO, capture_output=True, text=True, timeout=120)
            code, out, err = p.returncode, p.stdout, p.stderr
        else:
            code = main(args)
            out, err = capsys.readouterr()
        assert code == 0, (args, out[-1500:], err[-1500:])
        outputs.append(out)
    return outputs


def test_the_walk_is_found():
    verbs = [argv[1:3] for argv in readme_release_commands()]
    assert verbs == [["vision", "inspect"], ["recipe", "new"], ["recipe", "qualify"], ["recipe", "status"],
                     ["recipe", "approve"]]  # fmt: skip


@pytest.mark.slow  # five commands, each a new process: ~10 s
@pytest.mark.skipif(not (REAL / "closeup").is_dir(), reason=f"needs the real images in {REAL}")
def test_the_readme_release_walk_runs_as_written(tmp_path):
    inspect, _new, qualify, status, approve = run_walk(readme_release_commands(), tmp_path)
    assert "15 teeth, notches at 64.8, 184.8, 304.8 deg" in inspect and "tip r 294.8" in inspect
    assert "3 of 3 images pass" in qualify and "recorded in" in qualify and "ka-21 v1 qualified" in qualify
    assert "ka-21 v1" in status and " qualified " in status
    assert approve.startswith("approved ka-21 v1")


def test_the_rendered_walk_is_found():
    verbs = [argv[1:3] for argv in readme_release_commands(1)]
    assert verbs == [["recipe", "new"], ["vision", "render"], ["vision", "render"], ["vision", "train"],
                     ["recipe", "qualify"], ["recipe", "status"], ["recipe", "approve"]]  # fmt: skip


@pytest.mark.slow  # seven commands, a training among them: ~10 s
def test_the_readme_rendered_walk_runs_as_written(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(REPO)
    _new, render_train, render_samples, train, qualify, status, approve = run_walk(
        readme_release_commands(1), tmp_path, capsys
    )
    assert "feeder/ 4 scenes" in render_train and "2 good and 2 defective" in render_samples
    samples = tmp_path / "ka-21-samples"
    assert sorted(p.name for p in (samples / "feeder").iterdir()) == ["rendered-101.png", "rendered-102.png"]
    assert (samples / "closeup_labels.csv").read_text().splitlines()[1:] == [
        "closeup-1.png,21,3,ok,29.5",
        "closeup-2.png,20,3,defect,29.5",  # the missing tooth
        "closeup-3.png,21,3,ok,29.5",
        "closeup-4.png,21,3,defect,29.5",  # the bent one
    ]
    assert not [p for p in tmp_path.iterdir() if ".rendering-" in p.name]  # no temporary folder left
    assert "saved " in train and (tmp_path / "ka-21.model").is_file()
    assert "6 of 6 images pass" in qualify and "ka-21 v1 qualified" in qualify
    assert "ka-21 v1" in status and " qualified " in status
    assert approve.startswith("approved ka-21 v1")
    with TraceDB(str(tmp_path / "ka-21-sim.db"), cell_id="sim", readonly=True) as db:
        (v,) = versions(db, "ka-21")
    assert (
        v.stage.value == "approved"
        and Path(v.model_pin.file).resolve() == (tmp_path / "ka-21.model").resolve()
    )
