"""The runner's parts (cell/runner/) each name what they use of the runner in a Protocol, the runner offers all of
it, and no part imports the runner module (the circle the parts had through it is gone)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

from cell.runner.acting import ActingRunner
from cell.runner.alarms import BookRunner
from cell.runner.commands import QueueRunner
from cell.runner.lookahead import LookRunner
from cell.runner.motions import MotionRunner
from cell.runner.operator import DeskRunner
from cell.runner.runner import CellController

RUNNER = Path(__file__).resolve().parents[1] / "cell" / "runner"
PARTS = ("acting", "alarms", "commands", "lookahead", "motions", "operator")


def _members(protocol) -> set[str]:
    names = set(getattr(protocol, "__annotations__", {}))
    names |= {n for n in vars(protocol) if not n.startswith("_")}
    return names


def _controller_members() -> set[str]:
    """What a CellController has: its class's methods and properties, and what its __init__ assigns."""
    names = {n for n in dir(CellController) if not n.startswith("__")}
    tree = ast.parse((RUNNER / "runner.py").read_text())
    cls = next(n for n in tree.body if isinstance(n, ast.ClassDef) and n.name == "CellController")
    init = next(f for f in cls.body if isinstance(f, ast.FunctionDef) and f.name == "__init__")
    for node in ast.walk(init):
        targets = node.targets if isinstance(node, ast.Assign) else [getattr(node, "target", None)]
        for t in targets:
            for e in t.elts if isinstance(t, ast.Tuple) else [t]:
                if isinstance(e, ast.Attribute) and isinstance(e.value, ast.Name) and e.value.id == "self":
                    names.add(e.attr)
    return names


@pytest.mark.parametrize(
    "protocol",
    [ActingRunner, BookRunner, QueueRunner, LookRunner, MotionRunner, DeskRunner],
    ids=lambda p: p.__name__,
)
def test_the_runner_offers_everything_a_part_says_it_uses(protocol):
    missing = _members(protocol) - _controller_members()
    assert _members(protocol) and not missing, f"{protocol.__name__}: CellController has no {sorted(missing)}"


@pytest.mark.parametrize("part", PARTS)
def test_no_part_imports_the_runner_module(part):
    tree = ast.parse((RUNNER / f"{part}.py").read_text())
    imported = {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)}
    imported |= {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    assert "cell.runner.runner" not in imported and "cell.runner" not in imported


@pytest.mark.parametrize("part", PARTS)
def test_a_part_uses_of_the_runner_only_what_its_protocol_lists(part):
    """Every ``self.runner.NAME`` in the part's module is a member of its Protocol."""
    protocol = {
        "acting": ActingRunner,
        "alarms": BookRunner,
        "commands": QueueRunner,
        "lookahead": LookRunner,
        "motions": MotionRunner,
        "operator": DeskRunner,
    }[part]
    tree = ast.parse((RUNNER / f"{part}.py").read_text())
    used = {
        n.attr
        for n in ast.walk(tree)
        if isinstance(n, ast.Attribute)
        and isinstance(n.value, ast.Attribute)
        and n.value.attr == "runner"
        and isinstance(n.value.value, ast.Name)
        and n.value.value.id == "self"
    }
    assert used and used <= _members(protocol), sorted(used - _members(protocol))
