"""Every bug in ``scripts/planted_bugs.py`` (small wrong changes that once survived the whole suite) is caught
by the tests named for it, in a scratch copy of the repository."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "planted_bugs.py"
_spec = importlib.util.spec_from_file_location("planted_bugs", SCRIPT)
planted_bugs = importlib.util.module_from_spec(_spec)
sys.modules["planted_bugs"] = planted_bugs  # its dataclasses look their module up
_spec.loader.exec_module(planted_bugs)


@pytest.mark.slow
@pytest.mark.parametrize("bug", planted_bugs.PLANTED, ids=[b.name for b in planted_bugs.PLANTED])
def test_planted_bug_is_caught(bug, tmp_path):
    caught, line = planted_bugs.check(bug, tmp_path)
    assert caught, line
