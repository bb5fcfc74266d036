"""``cell device ... --config FILE``: the device's ports, hosts, I/O map and workspace from the cell file.

A flag given on the command line wins over the file; a value neither gives is refused with one line naming
both ways to give it. The config is loaded (schema-checked) but ``REPLACE`` placeholders elsewhere in it are
not refused: during bring-up one device is commissioned while the others are still placeholders.
"""

from __future__ import annotations

import argparse
from typing import Any

from cell.errors import InputError


def add_config_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--config",
        metavar="FILE",
        help="cell config to take this device's settings from (flags given here override it)",
    )


def device_section(args: argparse.Namespace, name: str, kind: str) -> tuple[Any, Any] | None:
    """``(device section, cell config)`` of ``devices.<name>`` from ``--config``, or None without it;
    refuses a device of another kind (a simulated one has no port to talk to)."""
    if not getattr(args, "config", None):
        return None
    from cell.config import load_config

    cfg, path = load_config(args.config)
    dev = getattr(cfg.devices, name)
    if dev.kind != kind:
        raise InputError(
            f"{path}: devices.{name}.kind", f"is {dev.kind!r}, not {kind!r}: nothing to commission on a wire"
        )
    return dev, cfg


def pick(flag: str, given: Any, from_config: Any, default: Any = None) -> Any:
    """The flag's value if given, else the config's, else ``default``; None of them: refused."""
    for value in (given, from_config, default):
        if value is not None:
            return value
    raise InputError(flag, "required: give it, or --config FILE to take it from the cell config")
