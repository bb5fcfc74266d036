"""One-line, human messages for pydantic validation errors: field path, bad value, what is allowed.

``geometry.od_mm = 300.0: must be <= 40 (outer diameter in mm)``: the path uses the YAML keys (aliases),
list items by index; the text in parentheses is the field's ``description``.

Cross-field checks raise :func:`cross_error` so their message names the offending field too, not just
the section that holds it.
"""

from __future__ import annotations

import types
import typing
from typing import Any

from pydantic import BaseModel, ValidationError
from pydantic_core import PydanticCustomError

CROSS_FIELD = "cross_field"


def cross_error(field: str, value: Any, message: str) -> PydanticCustomError:
    """Error of a check that spans fields; ``field`` is relative to the model doing the check."""
    return PydanticCustomError(CROSS_FIELD, "{message}", {"field": field, "value": value, "message": message})


def _model_in(annotation: Any) -> Any:
    """The annotation with Optional/Annotated stripped."""
    while True:
        origin = typing.get_origin(annotation)
        if origin is typing.Annotated:
            annotation = typing.get_args(annotation)[0]
        elif origin in (typing.Union, types.UnionType):
            args = [a for a in typing.get_args(annotation) if a is not type(None)]
            if len(args) != 1:
                return annotation
            annotation = args[0]
        else:
            return annotation


def _field_of(model: Any, key: str) -> tuple[Any, Any] | None:
    """(FieldInfo, annotation) of ``key`` (name or alias) in a pydantic model class."""
    if not (isinstance(model, type) and issubclass(model, BaseModel)):
        return None
    for name, info in model.model_fields.items():
        if key in (name, info.alias):
            return info, _model_in(info.annotation)
    return None


def _tag_member(annotation: Any, key: Any) -> Any:
    """The member of a tagged union whose ``kind`` literal is ``key`` (pydantic puts the tag in ``loc``)."""
    if typing.get_origin(annotation) not in (typing.Union, types.UnionType):
        return None
    for member in typing.get_args(annotation):
        found = _field_of(member, "kind")
        if (
            found is not None
            and typing.get_origin(found[1]) is typing.Literal
            and key in typing.get_args(found[1])
        ):
            return member
    return None


def _steps(model: type[BaseModel], loc: tuple[Any, ...]):
    """Walk ``loc`` through the model: per key ``(key, FieldInfo | None, is_tag, annotation there)``; the
    annotation is None once the path leaves the model. A tag is the union member pydantic inserts in
    ``loc`` (``devices.io.modbus.map``)."""
    current: Any = model
    for key in loc:
        member = _tag_member(current, key)
        if member is not None:
            current = member
            yield key, None, True, current
            continue
        origin = typing.get_origin(current)
        if origin in (list, tuple, dict):
            # the key (index or mapping key) selects an item: descend to the item type
            args = typing.get_args(current)
            current = _model_in(args[1] if origin is dict else args[0]) if args else None
            yield key, None, False, current
            continue
        found = _field_of(current, str(key))
        info, current = found if found is not None else (None, None)
        yield key, info, False, current


def _walk(model: type[BaseModel], loc: tuple[Any, ...]) -> tuple[str | None, Any]:
    """Description of the field at ``loc`` and the annotation found there."""
    description, current = None, model
    for _, info, _, current in _steps(model, loc):
        if info is not None:
            description = info.description
        if current is None:
            break
    return description, current


def _clean_loc(model: type[BaseModel], loc: tuple[Any, ...]) -> tuple[Any, ...]:
    """``loc`` without the union tags, so the path is the one written in the file."""
    return tuple(key for key, _, is_tag, _ in _steps(model, loc) if not is_tag)


def number_only(value: Any) -> Any:
    """Before-validator for numbers: YAML ``true``/``yes`` must not pass as 1, nor a quoted ``"5"`` as 5 (a
    quoted value in a file is text: someone meant something else, or a tool wrote it wrong)."""
    if isinstance(value, bool):
        raise PydanticCustomError("bool_not_number", "must be a number, not true/false")
    if isinstance(value, str):
        raise PydanticCustomError("str_not_number", "must be a number, not a quoted string")
    return value


def _value(v: Any) -> str:
    if isinstance(v, str):
        return repr(v)
    if isinstance(v, dict | list) and len(str(v)) > 60:
        return str(v)[:57] + "..."
    return str(v)


def _allowed_keys(model: type[BaseModel], loc: tuple[Any, ...]) -> str:
    _, annotation = _walk(model, loc)
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return ", ".join(info.alias or name for name, info in annotation.model_fields.items())
    return ""


def _text(err: dict[str, Any], model: type[BaseModel], loc: tuple[Any, ...]) -> str:
    kind, ctx = err["type"], err.get("ctx") or {}
    if kind == "missing":
        return "required field is missing"
    if kind == "extra_forbidden":
        allowed = _allowed_keys(model, loc[:-1])
        return "unknown key" + (f" (allowed: {allowed})" if allowed else "")
    limits = {"less_than_equal": "<=", "less_than": "<", "greater_than_equal": ">=", "greater_than": ">"}
    if kind in limits:
        limit = next(iter(ctx.values()))
        return f"must be {limits[kind]} {limit}"
    simple = {
        "int_type": "must be an integer",
        "int_parsing": "must be an integer",
        "int_from_float": "must be a whole number",
        "float_type": "must be a number",
        "float_parsing": "must be a number",
        "bool_type": "must be true or false",
        "bool_parsing": "must be true or false",
        "string_type": "must be a string",
        "list_type": "must be a list",
        "tuple_type": "must be a list",
        "dict_type": "must be a mapping",
        "model_type": "must be a mapping",
        "model_attributes_type": "must be a mapping",
        "finite_number": "must be a finite number",
    }
    if kind in simple:
        return simple[kind]
    if kind in ("literal_error", "enum"):
        return f"must be {ctx.get('expected', '')}".rstrip()
    if kind == "union_tag_invalid":
        return f"must be one of {ctx.get('expected_tags', '')}"
    if kind == "union_tag_not_found":
        return "required field is missing"
    if kind == "too_short":
        return f"must have at least {ctx.get('min_length')} items"
    if kind == "too_long":
        return f"must have at most {ctx.get('max_length')} items"
    if kind == "string_pattern_mismatch":
        return f"must match {ctx.get('pattern')}"
    msg = str(err.get("msg", ""))
    return msg.removeprefix("Value error, ").removeprefix("Assertion failed, ")


def _located(err: dict[str, Any], model: type[BaseModel]) -> tuple[tuple[Any, ...], Any, bool]:
    """(loc of the field at fault, its value, whether the value is known) of one pydantic error."""
    loc = tuple(err.get("loc", ()))  # as pydantic has it, union tags included: what the model walks take
    ctx = err.get("ctx") or {}
    value_known = err["type"] != "missing"
    value = err.get("input")
    if err["type"] == CROSS_FIELD:
        loc = loc + tuple(int(p) if p.isdigit() else p for p in str(ctx["field"]).split("."))
        value = ctx.get("value")
    elif err["type"] in ("union_tag_invalid", "union_tag_not_found"):
        # the error sits on the section; the field at fault is its discriminator (``kind``)
        key = str(ctx.get("discriminator", "")).strip("'\"")
        inp = err.get("input")
        loc = (*loc, key)
        value = inp.get(key) if isinstance(inp, dict) else None
        value_known = err["type"] == "union_tag_invalid"
    return loc, value, value_known


def error_path(err: dict[str, Any], model: type[BaseModel]) -> str:
    """The dotted path of the field one pydantic error is about, as :func:`describe` names it (a form puts the
    message at that field); ``""`` for the top level."""
    return ".".join(str(p) for p in _clean_loc(model, _located(err, model)[0]))


def describe(err: dict[str, Any], model: type[BaseModel]) -> str:
    """One pydantic error dict -> ``path = value: message (description)``."""
    loc, value, value_known = _located(err, model)
    path = ".".join(str(p) for p in _clean_loc(model, loc)) or "(top level)"
    description, _ = _walk(model, loc)
    head = f"{path} = {_value(value)}" if value_known else path
    # cross-field messages already say what is allowed in terms of the other fields
    tail = f" ({description})" if description and err["type"] != CROSS_FIELD else ""
    return f"{head}: {_text(err, model, loc)}{tail}"


def field_description(model: type[BaseModel], path: tuple[Any, ...]) -> str | None:
    """The ``description`` of the field at ``path`` (YAML keys, list items by index), for a form's help text."""
    description, _ = _walk(model, path)
    return description


def format_validation_error(exc: ValidationError, model: type[BaseModel], max_errors: int = 3) -> str:
    """All errors of ``exc`` on one line, the first ``max_errors`` spelled out."""
    errors = exc.errors(include_url=False)
    parts = [describe(e, model) for e in errors[:max_errors]]
    more = len(errors) - max_errors
    return "; ".join(parts) + (f" (and {more} more)" if more > 0 else "")
