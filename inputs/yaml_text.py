"""Parsing the user's YAML (recipes, cell configs, I/O maps, fault plans, calibrations) within limits, with
one-line errors.

A file is refused before it is parsed when it is larger than its limit, and while it is parsed when it
nests deeper than :data:`MAX_YAML_DEPTH` (PyYAML composes recursively: 20,000 levels end in a
RecursionError) or when its aliases (``*name``) expand it beyond :data:`MAX_YAML_NODES` nodes or that depth
(a few nested aliases expand to billions of nodes for the validation that walks them) or refer to
themselves. Duplicate keys are refused too (PyYAML would keep the last one silently). Every refusal is the
caller's error type, ``error(where, message)``, naming the file and, where there is one, ``file:line:column``.

The limits are far above any real file (the shipped recipes and configs are 3-6 kB) and far below what
would take the cell seconds or hundreds of MB to load.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import yaml

from inputs.files import read_text_limited

#: The caller's error: ``error(where, message)`` (e.g. ``cell.errors.RecipeError``).
ErrorType = Callable[[str, str], Exception]

#: Largest recipe file read (bytes).
MAX_RECIPE_BYTES = 256 * 1024
#: Largest cell config or I/O map file read (bytes).
MAX_CONFIG_BYTES = 256 * 1024
#: Largest fault plan or calibration file read (bytes).
MAX_DATA_BYTES = 256 * 1024
#: Deepest nesting of mappings and lists in any YAML input (aliases expanded).
MAX_YAML_DEPTH = 32
#: Most nodes (values, lists, mappings) of a YAML input with its aliases expanded.
MAX_YAML_NODES = 100_000


class _LimitedLoader(yaml.SafeLoader):
    """SafeLoader with the limits above: depth, expanded size, unique keys."""

    def __init__(self, stream: str) -> None:
        super().__init__(stream)
        self._depth = 0

    def compose_node(self, parent, index):  # noqa: ANN001 - PyYAML's signature
        self._depth += 1
        try:
            if self._depth > MAX_YAML_DEPTH:
                raise yaml.composer.ComposerError(
                    None, None, f"nested deeper than {MAX_YAML_DEPTH} levels", self.peek_event().start_mark
                )
            return super().compose_node(parent, index)
        finally:
            self._depth -= 1

    def compose_document(self):  # noqa: ANN201 - PyYAML's signature
        node = super().compose_document()
        if node is not None:
            _check_expansion(node)
        return node


def _check_expansion(root: yaml.Node) -> None:
    """Refuse a document whose aliases expand it past MAX_YAML_NODES or MAX_YAML_DEPTH, or make a cycle.
    Each shared node is measured once (memoised), so the check costs the size of the file, not of the
    expansion."""
    memo: dict[int, tuple[int, int]] = {}  # id(node) -> (expanded nodes, expanded depth)
    open_: set[int] = set()
    # iterative post-order walk: a recursive one could itself hit Python's recursion limit
    stack: list[tuple[yaml.Node, bool]] = [(root, False)]
    while stack:
        node, done = stack.pop()
        key = id(node)
        if key in memo and not done:
            continue
        children = _children(node)
        if not done:
            if key in open_:
                raise yaml.composer.ComposerError(None, None, "an alias refers to itself", node.start_mark)
            open_.add(key)
            stack.append((node, True))
            for child in children:
                if id(child) in open_:
                    raise yaml.composer.ComposerError(
                        None, None, "an alias refers to a value that contains it", child.start_mark
                    )
                if id(child) not in memo:
                    stack.append((child, False))
            continue
        open_.discard(key)
        size = 1 + sum(memo[id(c)][0] for c in children)
        depth = 1 + max((memo[id(c)][1] for c in children), default=0)
        if size > MAX_YAML_NODES:
            raise yaml.composer.ComposerError(
                None, None, f"aliases expand it to more than {MAX_YAML_NODES} values", node.start_mark
            )
        if depth > MAX_YAML_DEPTH + 1:
            raise yaml.composer.ComposerError(
                None, None, f"aliases nest it deeper than {MAX_YAML_DEPTH} levels", node.start_mark
            )
        memo[key] = (size, depth)


def _children(node: yaml.Node) -> list[yaml.Node]:
    if isinstance(node, yaml.SequenceNode):
        return list(node.value)
    if isinstance(node, yaml.MappingNode):
        return [n for pair in node.value for n in pair]
    return []


def _construct_mapping(loader: _LimitedLoader, node: yaml.MappingNode, deep: bool = False) -> dict:
    seen: dict[Any, int] = {}
    for key_node, _ in node.value:
        key = loader.construct_object(key_node, deep=True)
        try:
            hash(key)
        except TypeError:
            raise yaml.constructor.ConstructorError(
                None, None, "a mapping key must be a plain value", key_node.start_mark
            ) from None
        if key in seen:
            raise yaml.constructor.ConstructorError(
                None, None, f"duplicate key {key!r} (first at line {seen[key] + 1})", key_node.start_mark
            )
        seen[key] = key_node.start_mark.line
    return loader.construct_mapping(node, deep=deep)


_LimitedLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _construct_mapping)


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


def load_yaml_text(text: str, where: str, error: ErrorType) -> Any:
    """Parse YAML ``text`` within the limits; ``error(where or file:line:col, message)`` when it cannot."""
    return _parse(yaml.load, text, where, error)


def compose_yaml_text(text: str, where: str, error: ErrorType) -> yaml.Node | None:
    """The node tree of YAML ``text`` (each key with its line and column), within the same limits and refused
    with the same errors as :func:`load_yaml_text`."""
    return _parse(yaml.compose, text, where, error)


def _parse(parse: Callable[..., Any], text: str, where: str, error: ErrorType) -> Any:
    try:
        return parse(text, Loader=_LimitedLoader)  # noqa: S506 - a SafeLoader subclass
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark or exc.context_mark
        loc = f"{where}:{mark.line + 1}:{mark.column + 1}" if mark else where
        problem = exc.problem or exc.context or "invalid YAML"
        raise error(loc, f"YAML syntax error: {_one_line(problem)}") from None
    except yaml.reader.ReaderError as exc:
        char = exc.character if isinstance(exc.character, int) else ord(exc.character)
        raise error(
            where, f"not a text file: character #x{char:04x} ({exc.reason}) at position {exc.position}"
        ) from None
    except yaml.YAMLError as exc:
        raise error(where, f"YAML error: {_one_line(exc)}") from None
    except RecursionError:  # cannot happen within MAX_YAML_DEPTH; kept so no input ever gives a traceback
        raise error(where, f"nested deeper than {MAX_YAML_DEPTH} levels") from None


def load_yaml_file(path: Path | str, error: ErrorType, what: str, max_bytes: int = MAX_DATA_BYTES) -> Any:
    """Read (:func:`inputs.files.read_text_limited`) and parse a user's YAML file: the one way in."""
    return load_yaml_text(read_text_limited(Path(path), max_bytes, error, what), str(path), error)
