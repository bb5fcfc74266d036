"""The operator's console: one typed line performed on the runner (a PackML command, an operator action, quit),
the same for ``cell run`` and ``cell serve``."""

from __future__ import annotations

import sys

from cell.core.operator_actions import parse_console
from cell.core.packml import Command

CONSOLE_HELP = (
    "type hold, unhold, stop, abort, clear, reset, start, suspend, unsuspend, complete; pallet (exchanged), "
    "bin (emptied), hopper (refilled), slot occupied|empty, part ID there|gone; quit"
)


def console_word(controller, line: str) -> str | None:
    """Perform one console line on ``controller``; returns a message for the operator or None."""
    words = line.strip().lower().split()
    if not words:
        return None
    word = words[0]
    action = parse_console(line)
    if word == "quit":
        controller.shutdown()
    elif action is not None:
        try:
            controller.actions.action(action[0].name, *action[1], source="console")
        except ValueError as exc:
            return str(exc)
    else:
        try:
            fut = controller.send(Command.parse(word))
        except ValueError as exc:
            return f"{exc}; {CONSOLE_HELP}"
        fut.add_done_callback(
            lambda f: f.cancelled() or (f.exception() and print(f"\n{f.exception()}", file=sys.stderr))
        )
    return None
