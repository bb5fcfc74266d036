"""The argparse type of every numeric command-line option: finite and within its range.

Python's ``float("nan")`` and ``float("-inf")`` parse, and a negative time scale or hopper count is a
number like any other, so ``type=float`` alone lets them through to code that then waits forever or runs
backwards. ``number(...)`` refuses them while the arguments are parsed, before any file is opened, any
device connected or anything written; argparse turns the refusal into one line and exit 2:

    cell run: error: argument --time-scale: -1: must be within 0..10

Ranges shared by several commands are the constants below (one place per fact). ``output_image`` does the
same for the name of an image file to write.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable
from pathlib import Path

from inputs.names import LOT_ID_PATTERN

#: Simulated device time scale: 0 = as fast as possible, 1 = real time, 10 = ten times slower.
TIME_SCALE_RANGE = (0.0, 10.0)
#: A TCP port.
PORT_RANGE = (1, 65535)
#: Longest time budget an option may give (a day): beyond that a typo, not a plan.
MAX_TIMEOUT_S = 86400.0
#: Seeds of the simulators and of numpy generators are non-negative 32-bit integers.
SEED_RANGE = (0, 2**32 - 1)


def _fmt(v: float) -> str:
    return f"{v:g}" if isinstance(v, float) else str(v)


def number(
    kind: type[int] | type[float] = float,
    *,
    min: float | None = None,  # noqa: A002 - reads as the range it is
    max: float | None = None,  # noqa: A002
    min_exclusive: bool = False,
) -> Callable[[str], int | float]:
    """An argparse ``type=`` that parses ``kind`` and refuses non-finite values and values out of range.

    ``min``/``max`` are inclusive unless ``min_exclusive`` (then "must be > min"); either may be None.
    """
    word = "an integer" if kind is int else "a number"

    def parse(text: str) -> int | float:
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r}: must be {word}") from None
        if not math.isfinite(value):
            raise argparse.ArgumentTypeError(f"{text}: must be a finite number")
        low_bad = min is not None and (value <= min if min_exclusive else value < min)
        high_bad = max is not None and value > max
        if low_bad or high_bad:
            if min is not None and max is not None and not min_exclusive:
                need = f"within {_fmt(min)}..{_fmt(max)}"
            elif min is not None and max is not None:
                need = f"> {_fmt(min)} and <= {_fmt(max)}"
            elif min is not None:
                need = f"{'>' if min_exclusive else '>='} {_fmt(min)}"
            else:
                need = f"<= {_fmt(max)}"
            raise argparse.ArgumentTypeError(f"{text}: must be {need}")
        return value

    parse.__name__ = kind.__name__  # argparse names the type in its own messages
    return parse


def positive_int(max: int | None = None) -> Callable[[str], int | float]:  # noqa: A002
    return number(int, min=1, max=max)


def timeout_s() -> Callable[[str], int | float]:
    return number(float, min=0.0, min_exclusive=True, max=MAX_TIMEOUT_S)


def time_scale() -> Callable[[str], int | float]:
    return number(float, min=TIME_SCALE_RANGE[0], max=TIME_SCALE_RANGE[1])


def seed() -> Callable[[str], int | float]:
    return number(int, min=SEED_RANGE[0], max=SEED_RANGE[1])


def port() -> Callable[[str], int | float]:
    return number(int, min=PORT_RANGE[0], max=PORT_RANGE[1])


def output_image(text: str) -> Path:
    """An argparse ``type=`` for an image file to write: its extension must be one images are written as,
    so a wrong name fails before any work is done rather than after it."""
    from vision.imageio import IMAGE_WRITE_SUFFIXES

    path = Path(text)
    if path.suffix.lower() not in IMAGE_WRITE_SUFFIXES:
        raise argparse.ArgumentTypeError(
            f"{text}: an image file name must end in one of {', '.join(IMAGE_WRITE_SUFFIXES)}"
        )
    return path


def lot_id(text: str) -> str:
    """An argparse ``type=`` for a lot id: LOT_ID_PATTERN (letters, digits, ``.``, ``_``, ``-``; 64 at most,
    starting with a letter or digit), so ``--lot ../../x`` cannot put a log outside ``out/``."""
    if not LOT_ID_PATTERN.fullmatch(text) or ".." in text:
        raise argparse.ArgumentTypeError(
            f"{text!r}: a lot id is 1-64 letters, digits, '.', '_' or '-', starting with a letter or digit"
        )
    return text
