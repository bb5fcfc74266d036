"""``cell`` command line.

Each command group lives in its own module with a ``register(subparsers)`` function; this module only
assembles them and maps failures to exit codes:

* 0 success;
* 1 a device fault or a run that did not complete (message names the device and the code);
* 2 bad input: a missing or unreadable file, a malformed recipe or config, a bad argument;
* 4 refused: another process holds the cell (its running controller); the message names it.

Every error is one line on stderr.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from adapters.errors import DeviceError
from cell.errors import CellBusy, InputError

# Each group and its line in ``cell --help``, in that order. A group's module (and what it imports: numpy,
# SQLAlchemy, OpenCV, scikit-learn ...) is loaded only when the group is chosen, so ``cell --help`` starts fast.
GROUPS: dict[str, str] = {
    "run": "run a production lot",
    "serve": "run the cell as a service: lots from production orders (HMI, MES API, cell lot start)",
    "lot": "the cell's physical state and lots: status, resume, close, operator actions",
    "report": "production report from the trace DB (per lot, recipe, cell, shift, day; HTML, CSV)",
    "db": "trace DB schema: version, upgrade",
    "recipe": "validate, show, list and derive washer recipes",
    "config": "check cell config files",
    "vision": "feeder vision: identify washers, train the orientation classifier",
    "device": "commission one device directly (feeder, robot, camera, io)",
    "sim": "wire-level simulated cell: device simulators over the digital twin",
    "faults": "fault plans: the kinds table and the fault matrix",
    "bench": "benchmarks: vision, cell orchestration, long lots, trace at plant scale, adapter round trips",
    "packml": "print the PackML state/command table",
    "packtags": "PackTags served to the line PLC (Modbus TCP map, alarm numbers) and the Sparkplug B metrics",
    "hmi": "web HMI helpers (logins)",
}
#: Exit status of a command refused because another process holds the cell.
EXIT_CELL_BUSY = 4


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # argparse prints usage + message and exits 2; keep it one line
        self.exit(2, f"{self.prog}: error: {message}\n")


def _chosen_group(argv: list[str]) -> str | None:
    """The group named on the command line (its first word that is not an option), if it is one."""
    for word in argv:
        if not word.startswith("-"):
            return word if word in GROUPS else None
    return None


def build_parser(argv: list[str] | None = None) -> argparse.ArgumentParser:
    """The ``cell`` parser. With ``argv``, only the chosen group's module is loaded; the other groups are
    listed with their help line (argv None: every group in full, for documentation and tests)."""
    parser = _Parser(
        prog="cell",
        description="Star-washer cell orchestrator: production runs, recipes, vision, device commissioning.",
    )
    sub = parser.add_subparsers(dest="group", metavar="COMMAND", parser_class=_Parser)
    sub.required = True
    chosen = _chosen_group(argv) if argv is not None else None
    for name, help_text in GROUPS.items():
        if argv is None or name == chosen:
            importlib.import_module(f"cell.cli.{name}").register(sub)
        else:
            sub.add_parser(name, help=help_text)
    return parser


def _vision_input_errors() -> tuple[type[BaseException], ...]:
    try:
        from vision.errors import VisionInputError
    except ImportError:  # pragma: no cover - vision always ships with the cell
        return ()
    return (VisionInputError,)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser(argv)
    args = parser.parse_args(argv)  # --help and usage errors end here, before logging is even loaded
    # stdout carries results (one JSON object with --json); the one-line error is the message on stderr, so
    # only errors are logged there unless a command logs to a file (cell run: out/logs/<cell>-<lot>.jsonl).
    # A command whose fast path loads nothing that logs (cell report) sets own_logging and configures it itself
    # before it loads such code: structlog (and rich behind it) take longer to load than a report's query.
    if not getattr(args, "own_logging", False):
        from cell.logs import configure_logging

        configure_logging(level="error")
    try:
        code = args.func(args)
    except (
        InputError,
        FileNotFoundError,
        IsADirectoryError,
        PermissionError,
        *_vision_input_errors(),
    ) as exc:
        print(f"cell: error: {exc}", file=sys.stderr)
        return 2
    except DeviceError as exc:
        print(f"cell: device fault: {exc}", file=sys.stderr)
        return 1
    except CellBusy as exc:
        print(f"cell: refused: {exc}", file=sys.stderr)
        return EXIT_CELL_BUSY
    except KeyboardInterrupt:
        print("cell: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # output piped into e.g. `head`, which has gone: not an error of the command
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    return int(code or 0)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
