"""Recipes and cell configs fuzzed through the CLI: valid ones load, mutated ones exit 2 naming the field or line.

Starting from every shipped recipe (``recipes/*.yaml``) and cell config (``cells/*.yaml``):

* re-written in another YAML style (flow or block, other key order, indentation) they still load, to the
  same recipe digest / config;
* a value of the wrong type, a non-finite number or an unknown key at a random place is refused: exit 2,
  one line on stderr that names the dotted path of the field;
* a deleted key either still loads (the field is optional) or is refused naming its path;
* a line of the file replaced by text that breaks the YAML either still loads or is refused naming the file
  and, for a syntax error, its ``line:column``.

Recipes go through ``cell recipe validate FILE``, configs through ``cell packml table --config FILE`` (it
loads the config and prints a table, nothing else). Bounded runs (``max_examples``, ``derandomize``).
"""

from __future__ import annotations

import copy
import functools
import math
import re
from pathlib import Path
from typing import Any

import pytest
import yaml
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from cell.cli import main
from cell.config import load_config
from cell.recipe import load_recipe

REPO = Path(__file__).resolve().parents[1]
RECIPES = sorted((REPO / "recipes").glob("*.yaml"))
CONFIGS = sorted((REPO / "cells").glob("*.yaml"))
FUZZ = settings(max_examples=40, deadline=None, derandomize=True, suppress_health_check=list(HealthCheck))

Path_ = tuple[str | int, ...]


def _load(path: Path) -> Any:
    return yaml.safe_load(path.read_text(encoding="utf-8"))


def _nodes(data: Any, path: Path_ = ()) -> list[tuple[Path_, Any]]:
    """Every (path, value) in the tree, the root excluded."""
    out: list[tuple[Path_, Any]] = []
    items = data.items() if isinstance(data, dict) else enumerate(data) if isinstance(data, list) else ()
    for key, value in items:
        out.append(((*path, key), value))
        out.extend(_nodes(value, (*path, key)))
    return out


def _get(data: Any, path: Path_) -> Any:
    for key in path:
        data = data[key]
    return data


def _set(data: Any, path: Path_, value: Any) -> None:
    _get(data, path[:-1])[path[-1]] = value


def _dotted(path: Path_) -> str:
    return ".".join(str(p) for p in path)


def _cli(argv: list[str], capsys) -> tuple[int, list[str]]:
    capsys.readouterr()
    try:
        code = main(argv)
    except SystemExit as exc:
        code = exc.code
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    return code, err


def _argv(kind: str, path: Path) -> list[str]:
    return (
        ["recipe", "validate", str(path)] if kind == "recipe" else ["packml", "table", "--config", str(path)]
    )


SOURCES = [("recipe", p) for p in RECIPES] + [("config", p) for p in CONFIGS]


def _wrong_type(value: Any) -> Any:
    """A value no field of the same kind accepts: text for numbers and flags, a mapping for text and lists."""
    if isinstance(value, bool):
        return "maybe"
    if isinstance(value, int | float):
        return "not-a-number"
    if isinstance(value, str | list):
        return {"unexpected": 1}
    return ["unexpected"]


@functools.cache
def _tree(source: Path) -> tuple[Any, list[tuple[Path_, Any]]]:
    data = _load(source)
    return data, _nodes(data)


@st.composite
def _mutation(draw, kind_and_path: tuple[str, Path]):
    kind, source = kind_and_path
    pristine, nodes = _tree(source)
    data = copy.deepcopy(pristine)
    how = draw(st.sampled_from(["wrong_type", "non_finite", "unknown_key", "delete"]))
    if how == "non_finite":
        numeric = [(p, v) for p, v in nodes if isinstance(v, float | int) and not isinstance(v, bool)]
        path, _ = draw(st.sampled_from(numeric))
        _set(data, path, draw(st.sampled_from([math.nan, math.inf, -math.inf])))
    elif how == "unknown_key":
        mappings = [((), pristine)] + [(p, v) for p, v in nodes if isinstance(v, dict)]
        parent, _ = draw(st.sampled_from(mappings))
        path = (*parent, "zz_not_a_field")
        _get(data, parent)["zz_not_a_field"] = 1  # in the copy, never in the cached tree
    else:
        scalars = [(p, v) for p, v in nodes if not isinstance(p[-1], int)] if how == "delete" else nodes
        path, value = draw(st.sampled_from(scalars))
        if how == "delete":
            del _get(data, path[:-1])[path[-1]]
        else:
            _set(data, path, _wrong_type(value))
    return kind, source, how, path, data


@FUZZ
@given(
    source=st.sampled_from(SOURCES),
    flow=st.booleans(),
    sort_keys=st.booleans(),
    indent=st.integers(2, 6),
)
def test_valid_files_in_any_yaml_style_load_the_same(source, flow, sort_keys, indent, tmp_path_factory):
    kind, path = source
    text = yaml.safe_dump(_load(path), default_flow_style=flow, sort_keys=sort_keys, indent=indent, width=80)
    out = tmp_path_factory.mktemp("style") / path.name
    out.write_text(text, encoding="utf-8")
    if kind == "recipe":
        assert load_recipe(out).digest == load_recipe(path).digest
    else:
        assert load_config(out)[0] == load_config(path)[0]


@FUZZ
@given(mutation=st.sampled_from(SOURCES).flatmap(_mutation))
def test_mutated_files_exit_2_naming_the_field(mutation, tmp_path_factory, capsys):
    kind, source, how, path, data = mutation
    out = tmp_path_factory.mktemp("mut") / source.name
    out.write_text(yaml.safe_dump(data, sort_keys=False), encoding="utf-8")
    code, err = _cli(_argv(kind, out), capsys)
    event(f"{kind} {how}: exit {code}")
    if how == "delete" and code == 0:
        return  # an optional field: its default applies
    assert code == 2, (how, _dotted(path), err)
    assert len(err) == 1, err
    assert str(out) in err[0]
    # the dotted path of the field at fault, or for a deleted or cross-checked field one of its sections
    dotted = _dotted(path)
    parent = _dotted(path[:-1])
    item = isinstance(path[-1], int)  # an item of a pair or pose: the message may name the whole list
    named = dotted in err[0] or ((how == "delete" or item) and parent and f"{parent} " in err[0])
    assert named, (how, dotted, err[0])


_BREAKERS = ["key: [unclosed", "\t- tab", "a: b: c", '"unterminated', "{", "- - -: :", "%%", "@at"]


@FUZZ
@given(source=st.sampled_from(SOURCES), line_pick=st.integers(0, 10_000), breaker=st.sampled_from(_BREAKERS))
def test_a_broken_line_exits_2_naming_the_file_and_line(source, line_pick, breaker, tmp_path_factory, capsys):
    kind, path = source
    lines = path.read_text(encoding="utf-8").splitlines()
    n = line_pick % len(lines)
    lines[n] = breaker
    out = tmp_path_factory.mktemp("line") / path.name
    out.write_text("\n".join(lines) + "\n", encoding="utf-8")
    code, err = _cli(_argv(kind, out), capsys)
    event(f"{kind}: exit {code}")
    if code == 0:
        return  # the replaced line was a comment or the breaker happened to be valid there
    assert code == 2 and len(err) == 1, err
    assert str(out) in err[0]
    if "YAML syntax error" in err[0]:
        m = re.search(re.escape(str(out)) + r":(\d+):(\d+):", err[0])
        assert m, err[0]
        assert 1 <= int(m.group(1)) <= len(lines) + 1


@pytest.mark.parametrize(("kind", "path"), SOURCES, ids=[p.name for _, p in SOURCES])
def test_every_shipped_file_loads_through_the_cli(kind, path, capsys):
    code, err = _cli(_argv(kind, path), capsys)
    assert code == 0 and err == []
