"""A recipe as a form: its fields grouped as the YAML is, and the form's values back to a recipe, validated by the
recipe's own model (the rules of ``cell recipe validate``, not a second copy) with each broken rule at its field.

Every leaf of the recipe's canonical data is one input named by its dotted path (``geometry.od_mm``,
``feeder.strategy.3.when``); a list of numbers or a decision-table condition is one input in YAML flow style
(``[60, 180, 300]``, ``{total: ">40"}``). A value is read as YAML (as ``cell recipe new --set`` reads it), except
where the recipe holds text (``description``, ``then``, ``grip_with``), which is taken as typed. ``name`` and
``schema_version`` are not edited here: a recipe keeps its name, a new one is derived from it.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import Any

import yaml
from pydantic import ValidationError

from cell.errors import RecipeError
from cell.recipe import Recipe
from cell.schema_errors import describe, error_path, field_description
from inputs.yaml_text import load_yaml_text

FIXED = ("schema_version", "name")


@dataclass(frozen=True)
class Field:
    path: str
    key: str  # the last part of the path, the label
    text: str  # the value as the input shows it
    description: str | None
    multiline: bool = False


@dataclass(frozen=True)
class Group:
    """A section of the YAML: its own fields, then its subsections; ``rows`` for a list of mappings (the
    decision table), one list of fields per item."""

    path: str
    key: str
    fields: tuple[Field, ...] = ()
    groups: tuple[Group, ...] = ()
    rows: tuple[tuple[Field, ...], ...] = ()
    description: str | None = None


def as_text(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, str):
        return value
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | float):
        return repr(value)
    return yaml.safe_dump(value, default_flow_style=True, width=10_000, allow_unicode=True).strip()


def _field(path: tuple, value: Any) -> Field:
    dotted = ".".join(str(p) for p in path)
    return Field(
        dotted, str(path[-1]), as_text(value), field_description(Recipe, path), path == ("description",)
    )


def _group(path: tuple, data: dict[str, Any]) -> Group:
    fields, groups, rows = [], [], ()
    for key, value in data.items():
        here = (*path, key)
        if not path and key in FIXED:
            continue
        if isinstance(value, dict):
            groups.append(_group(here, value))
        elif isinstance(value, list) and value and all(isinstance(v, dict) for v in value):
            items = tuple(
                tuple(_field((*here, i, k), v) for k, v in item.items()) for i, item in enumerate(value)
            )
            groups.append(
                Group(".".join(map(str, here)), key, rows=items, description=field_description(Recipe, here))
            )
        else:
            fields.append(_field(here, value))
    dotted = ".".join(str(p) for p in path)
    return Group(dotted, str(path[-1]) if path else "", tuple(fields), tuple(groups), rows)


def form_of(recipe_data: dict[str, Any]) -> Group:
    """The form of a recipe's canonical data (``Recipe.canonical()``): one group per section, as in the YAML."""
    return _group((), recipe_data)


def input_paths(group: Group) -> list[str]:
    out = [f.path for f in group.fields]
    for row in group.rows:
        out += [f.path for f in row]
    for g in group.groups:
        out += input_paths(g)
    return out


def _get(data: Any, path: list[str]) -> Any:
    for key in path:
        data = data[int(key)] if isinstance(data, list) else data[key]
    return data


def _put(data: Any, path: list[str], value: Any) -> None:
    parent = _get(data, path[:-1])
    if isinstance(parent, list):
        parent[int(path[-1])] = value
    else:
        parent[path[-1]] = value


@dataclass(frozen=True)
class Checked:
    """The outcome of a form: the recipe when every rule holds, else the broken rules by input path (``""``: not
    at one input); ``data`` is what was checked, for showing the form again as typed."""

    recipe: Recipe | None
    errors: dict[str, str]
    data: dict[str, Any]


def _at_input(path: str, inputs: list[str]) -> str:
    """The input an error path belongs to: itself, or the nearest input above or below it."""
    if path in inputs:
        return path
    above = [p for p in inputs if path.startswith(p + ".")]
    if above:
        return max(above, key=len)
    below = [p for p in inputs if p.startswith(path + ".")] if path else []
    return below[0] if below else ""


def check_form(base: Recipe, form: dict[str, str]) -> Checked:
    """The form's values over ``base``'s data, validated as one recipe. Inputs the form does not know are
    ignored; inputs it lacks keep ``base``'s value."""
    data = copy.deepcopy(base.canonical())
    inputs = input_paths(form_of(data))
    errors: dict[str, str] = {}
    for path in inputs:
        if path not in form:
            continue
        keys = path.split(".")
        raw = form[path]
        if isinstance(_get(data, keys), str):
            value: Any = raw
        else:
            try:
                value = load_yaml_text(raw, path, RecipeError) if raw.strip() else None
            except RecipeError as exc:
                errors[path] = f"{path} = {raw!r}: {exc.message}"  # the others are checked still
                continue
        _put(data, keys, value)
    try:
        recipe = Recipe.model_validate(data)
    except ValidationError as exc:
        for err in exc.errors(include_url=False):
            errors.setdefault(_at_input(error_path(err, Recipe), inputs), describe(err, Recipe))
        return Checked(None, errors, data)
    # a value that is not YAML kept the base's value meanwhile: the recipe is not what was typed
    return Checked(None if errors else recipe, errors, data)
