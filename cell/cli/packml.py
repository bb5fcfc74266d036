"""`cell packml`: print the PackML state model the cell runs (the same table the machine is built from) and the
interlock reaction table (the same rows the interlock monitor and the controller use)."""

from __future__ import annotations

import argparse

from cell.cli import GROUPS
from cell.core.packml import UnitMode, format_table, to_mermaid
from cell.runner import STEPS


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "packml",
        help=GROUPS["packml"],
        description="Print the PackML (ISA-TR88.00.02) transition table the cell is built from and the "
        "interlock table (input, reaction, alarm, refused commands) from the cell config.",
    )
    psub = p.add_subparsers(dest="packml", metavar="WHAT", required=True)
    t = psub.add_parser("table", help="the transition table (text or a mermaid state diagram)")
    t.add_argument(
        "--mode",
        choices=[m.name.lower() for m in UnitMode],
        help="add a column saying whether the unit mode allows each transition",
    )
    t.add_argument("--mermaid", action="store_true", help="a mermaid stateDiagram-v2 instead of text")
    t.add_argument(
        "--config",
        metavar="FILE",
        help="cell config whose interlocks section is printed (default: the built-in interlock table)",
    )
    t.set_defaults(func=_table)


def _table(args: argparse.Namespace) -> int:
    from cell.config import InterlocksSection, load_config
    from cell.core.interlocks import format_table as format_interlocks

    # load first: a bad config is reported before anything is printed
    interlocks = load_config(args.config)[0].interlocks if args.config else InterlocksSection()
    if args.mermaid:
        print(to_mermaid(STEPS), end="")
        return 0
    print(format_table(UnitMode[args.mode.upper()] if args.mode else None))
    print()
    print(format_interlocks(interlocks.settings()))
    return 0
