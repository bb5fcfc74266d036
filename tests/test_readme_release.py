"""The README's release walk, read from README.md itself and run as written (``out/`` in a temporary folder):
the measured recipe is created, qualifies on the lab washer's real images, shows as qualified, is approved."""

from __future__ import annotations

import shlex
import subprocess
import sys
from pathlib import Path

import pytest
from real_data import REAL

REPO = Path(__file__).resolve().parents[1]
CELL = Path(sys.executable).parent / "cell"


def readme_release_commands() -> list[list[str]]:
    """The ``cell ...`` lines (continuations joined) of the code block of the README's release section."""
    text = (REPO / "README.md").read_text(encoding="utf-8")
    section = text.split("\n### Releasing a recipe: versions, qualification and approval\n", 1)[1]
    block = section.split("```sh\n", 1)[1].split("```", 1)[0].replace("\\\n", " ")
    return [shlex.split(line, comments=True) for line in block.splitlines() if line.startswith("cell ")]


def test_the_walk_is_found():
    verbs = [argv[1:3] for argv in readme_release_commands()]
    assert verbs == [["vision", "inspect"], ["recipe", "new"], ["recipe", "qualify"], ["recipe", "status"],
                     ["recipe", "approve"]]  # fmt: skip


@pytest.mark.slow  # five commands, each a new process: ~10 s
@pytest.mark.skipif(not (REAL / "closeup").is_dir(), reason=f"needs the real images in {REAL}")
def test_the_readme_release_walk_runs_as_written(tmp_path):
    outputs = []
    for argv in readme_release_commands():
        argv = [str(CELL), *(a.replace("out/", f"{tmp_path}/") for a in argv[1:])]
        p = subprocess.run(argv, cwd=REPO, capture_output=True, text=True, timeout=120)
        assert p.returncode == 0, (argv, p.stdout[-1500:], p.stderr[-1500:])
        outputs.append(p.stdout)
    inspect, _new, qualify, status, approve = outputs
    assert "15 teeth, notches at 64.8, 184.8, 304.8 deg" in inspect and "tip r 294.8" in inspect
    assert "3 of 3 images pass" in qualify and "recorded in" in qualify and "ka-21 v1 qualified" in qualify
    assert "ka-21 v1" in status and " qualified " in status
    assert approve.startswith("approved ka-21 v1")
