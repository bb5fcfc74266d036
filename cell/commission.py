"""Commissioning checks of a cell config: every problem found, one line each, before anything is run.

:func:`config_problems` reads the file once and lists, in file order where it can: YAML and schema errors
(every one, not only the first), ``REPLACE`` placeholders left from ``cells/lab-example.yaml`` (in a value or
in the comment that marks a value to replace), and calibration or model files the config names that do not
exist. Decisions only: the CLI prints them (``cell config validate``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml
from pydantic import ValidationError

from cell.config import CellConfig, config_path, resolve_path
from cell.errors import ConfigError
from cell.schema_errors import describe
from inputs.yaml_text import compose_yaml_text

PLACEHOLDER = "REPLACE"


@dataclass(frozen=True)
class Problem:
    where: str  # "FILE" or "FILE:LINE"
    field: str  # dotted field path, "" when the whole file is meant
    message: str

    def line(self) -> str:
        return f"{self.where}: {self.field + ': ' if self.field else ''}{self.message}"


def _key_lines(text: str, where: str) -> dict[int, str]:
    """0-based line -> dotted path of the mapping key on that line (scalars and sections alike)."""
    out: dict[int, str] = {}

    def walk(node: yaml.Node, path: str) -> None:
        if isinstance(node, yaml.MappingNode):
            for k, v in node.value:
                p = f"{path}.{k.value}" if path else str(k.value)
                out.setdefault(k.start_mark.line, p)
                walk(v, p)
        elif isinstance(node, yaml.SequenceNode):
            for i, v in enumerate(node.value):
                walk(v, f"{path}[{i}]")

    root = compose_yaml_text(text, where, ConfigError)
    if root is not None:
        walk(root, "")
    return out


def _indent(line: str) -> int:
    return len(line) - len(line.lstrip(" "))


def _placeholders(text: str, where: str) -> list[Problem]:
    """Lines still marked ``REPLACE``: a value holding it, a comment on a key's line, or an indented comment
    block right above a key of the same indentation (a top-level comment is the file's header, not a mark;
    a mark with no such key, e.g. above a commented-out key, names its section)."""
    keys = _key_lines(text, where)
    lines = text.splitlines()
    found: dict[int, Problem] = {}
    for i, raw in enumerate(lines):
        code, _, comment = raw.partition("#")
        if PLACEHOLDER not in raw:
            continue
        if code.strip():
            what = "value" if PLACEHOLDER in code else "marked in a comment"
            target, field = i, keys.get(i, "")
        else:
            n = _indent(raw)
            if n == 0:
                continue
            j = i + 1
            while j < len(lines) and lines[j].lstrip().startswith("#"):
                j += 1
            if j in keys and _indent(lines[j]) == n:
                target, field = j, keys[j]
            else:
                parents = [k for k in sorted(keys) if k < i and _indent(lines[k]) < n]
                target, field = i, keys[parents[-1]] if parents else ""
            what = "marked in a comment"
        if target not in found or what == "value":
            message = f"{PLACEHOLDER} placeholder ({what}): set the real value"
            found[target] = Problem(f"{where}:{target + 1}", field, message)
    return [found[k] for k in sorted(found)]


def _files(data: dict[str, Any], cfg_path: Path, where: str) -> list[Problem]:
    out = []
    for section in ("calibration", "model"):
        sec = data.get(section)
        rel = sec.get("file") if isinstance(sec, dict) else None
        if not isinstance(rel, str) or PLACEHOLDER in rel:
            continue
        path = resolve_path(cfg_path, rel)
        if not path.is_file():
            out.append(Problem(where, f"{section}.file", f"{rel!r}: no such file ({path})"))
    return out


def config_problems(path: str | Path) -> list[Problem]:
    """Every problem of the cell config at ``path`` (empty: it is ready to run)."""
    p = config_path(path)
    where = str(p)
    try:
        raw = p.read_bytes()
    except FileNotFoundError:
        return [Problem(where, "", "file not found")]
    except IsADirectoryError:
        return [Problem(where, "", "is a directory, not a cell config file")]
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        return [Problem(where, "", f"not UTF-8 text (byte {exc.start})")]
    from cell.recipe import parse_yaml

    try:
        data = parse_yaml(text, where)
    except Exception as exc:  # noqa: BLE001 - parse_yaml raises the recipe's own error type
        return [Problem(getattr(exc, "where", where), "", getattr(exc, "message", str(exc)))]
    if not isinstance(data, dict):
        return [Problem(where, "", "must hold a mapping (a cell config)")]
    problems: list[Problem] = []
    try:
        CellConfig.model_validate(data)
    except ValidationError as exc:
        problems += [Problem(where, "", describe(e, CellConfig)) for e in exc.errors(include_url=False)]
    problems += _placeholders(text, where)
    problems += _files(data, p, where)
    return problems
