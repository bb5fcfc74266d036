"""Building many frozen result records quickly.

A frozen dataclass's generated ``__init__`` sets every field through ``object.__setattr__``, about 1.5 us
per record of a dozen fields: for the 120 washers of a feeder frame that was most of ``identify``'s result
stage. :func:`frozen_records` makes the same objects (equal, same repr, still frozen) by filling the
instance dictionary directly. It is only for dataclasses without ``__post_init__`` (nothing to validate or
convert), with every field given, so the records are exactly what the constructor would have made.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable
from functools import lru_cache
from typing import Any, TypeVar

T = TypeVar("T")


@lru_cache(maxsize=32)
def _field_names(cls: type) -> tuple[str, ...]:
    if not dataclasses.is_dataclass(cls) or hasattr(cls, "__post_init__") or hasattr(cls, "__slots__"):
        raise TypeError(f"{cls.__name__}: frozen_records needs a plain dataclass without __post_init__")
    return tuple(f.name for f in dataclasses.fields(cls))


def frozen_records(cls: type[T], names: tuple[str, ...], rows: Iterable[tuple[Any, ...]]) -> list[T]:
    """One ``cls`` per row of field values, in the order of ``names`` (which must name every field)."""
    if set(names) != set(_field_names(cls)) or len(names) != len(_field_names(cls)):
        raise TypeError(f"{cls.__name__}: frozen_records got fields {names}, needs {_field_names(cls)}")
    new = object.__new__
    out = []
    for row in rows:
        obj = new(cls)
        obj.__dict__.update(zip(names, row, strict=True))
        out.append(obj)
    return out
