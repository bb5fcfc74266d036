"""In CI (``CI=true``) a skipped real-data, wire-level or GigE test fails the run; elsewhere it skips. Runs
pytest in a subprocess on a tiny test file that uses this suite's conftest."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

TESTS = Path(__file__).resolve().parent

TINY = """
import pytest

@pytest.mark.real_data
def test_marked_real_data():
    pytest.skip("the folder is elsewhere")

@pytest.mark.gige
def test_marked_gige():
    pytest.skip("no camera")

def test_real_data_by_reason():
    pytest.skip("real data not available: ../shared/data/real/x.png")

@pytest.fixture
def netns():
    pytest.skip("wire-level cell cannot run here: no user namespaces")

def test_wire_by_fixture(netns):
    pass

@pytest.mark.skipif(True, reason="Aravis/GI not importable: no module gi")
def test_gige_by_skipif():
    pass

def test_other_skip():
    pytest.skip("chosen by the developer")

@pytest.mark.xfail(reason="known", strict=False)
def test_xfail():
    raise AssertionError

def test_passes():
    assert True is not False
"""

REQUIRED = (
    "test_marked_real_data",
    "test_marked_gige",
    "test_real_data_by_reason",
    "test_wire_by_fixture",
    "test_gige_by_skipif",
)


def run_tiny(
    tmp_path: Path, ci: str | None, *, real_data_present: bool = True
) -> tuple[int, dict[str, str], str]:
    """Exit code, outcome per test (passed, failed, skipped, xfail) and the text pytest printed. The real-image
    folder the conftest looks for is a scratch one, there or not."""
    shutil.copy(TESTS / "conftest.py", tmp_path / "conftest.py")
    shutil.copy(TESTS / "real_data.py", tmp_path / "real_data.py")
    (tmp_path / "test_tiny.py").write_text(TINY)
    real = tmp_path / "real"
    if real_data_present:
        real.mkdir()
    env = {k: v for k, v in os.environ.items() if k != "CI"}
    env["CELL_REAL_DATA_DIR"] = str(real)
    if ci is not None:
        env["CI"] = ci
    junit = tmp_path / "junit.xml"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "pytest",
            "-rA",
            "-p",
            "no:cacheprovider",
            # the tiny file needs neither: their start-up (0.7 s CPU) is most of each run
            "-p",
            "no:hypothesispytest",
            "-p",
            "no:anyio",
            f"--junitxml={junit}",
            "test_tiny.py",
        ],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    got = {}
    for case in ET.parse(junit).getroot().iter("testcase"):
        kinds = {child.tag for child in case}
        skipped = case.find("skipped")
        if "failure" in kinds or "error" in kinds:
            got[case.get("name")] = "failed"
        elif skipped is not None:
            got[case.get("name")] = "xfail" if skipped.get("type") == "pytest.xfail" else "skipped"
        else:
            got[case.get("name")] = "passed"
    return proc.returncode, got, proc.stdout


@pytest.mark.parametrize("ci", ["true", "1"])
def test_in_ci_a_skipped_required_test_fails_the_run(tmp_path, ci):
    code, got, out = run_tiny(tmp_path, ci)
    assert code == 1, out
    assert {name: got.get(name) for name in REQUIRED} == dict.fromkeys(REQUIRED, "failed"), out
    assert (got["test_other_skip"], got["test_passes"], got["test_xfail"]) == ("skipped", "passed", "xfail")
    assert (
        "skipped in CI (CI=true), where this test must run (marked real_data): the folder is elsewhere" in out
    )
    assert "where this test must run (needs what CI provides): wire-level cell cannot run here" in out


@pytest.mark.parametrize("ci", [None, "false", ""])
def test_outside_ci_the_same_tests_skip_with_their_reason(tmp_path, ci):
    code, got, out = run_tiny(tmp_path, ci)
    assert code == 0, out
    assert {name: got.get(name) for name in REQUIRED} == dict.fromkeys(REQUIRED, "skipped"), out
    assert (got["test_other_skip"], got["test_passes"], got["test_xfail"]) == ("skipped", "passed", "xfail")
    assert "real data not available: ../shared/data/real/x.png" in out


def test_in_ci_without_the_real_image_folder_its_tests_skip_with_a_warning(tmp_path):
    # the images are not part of the repository: their absence is said, the other required skips still fail
    code, got, out = run_tiny(tmp_path, "true", real_data_present=False)
    assert code == 1, out
    real_image_tests = ("test_marked_real_data", "test_real_data_by_reason")
    assert {name: got[name] for name in real_image_tests} == dict.fromkeys(real_image_tests, "skipped"), out
    others = [name for name in REQUIRED if name not in real_image_tests]
    assert {name: got[name] for name in others} == dict.fromkeys(others, "failed"), out
    assert f"WARNING: 2 real-image tests did not run in CI: {tmp_path / 'real'} is absent" in out
