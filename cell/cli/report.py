"""`cell report`: production reports from a trace DB (SQLite file or PostgreSQL URL): one row per lot by default,
or per recipe, cell, shift or day; the detail of a single lot; HTML with charts; CSV export."""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from datetime import datetime
from pathlib import Path

from cell.cli import GROUPS
from cell.cli import argtypes as num
from cell.errors import InputError
from cell.report.production import (
    DEFAULT_SHIFTS_H,
    GROUP_BY,
    Selection,
    cells_of,
    check_shifts,
    format_groups,
    format_report,
    group_report,
    load_detail,
    summarize,
)
from cell.report.reader import TraceReader


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "report",
        help=GROUPS["report"],
        description=__doc__ + " OEE definitions are in cell/report/production.py.",
    )
    p.add_argument(
        "--db", required=True, metavar="PATH|URL", help="trace DB: SQLite file or postgresql:// URL"
    )
    p.add_argument("--lot", default=None, metavar="ID", help="one lot (its detail is printed)")
    p.add_argument(
        "--cell",
        default=None,
        metavar="NAME|all",
        help="the cell (default: the --config's name; with --group-by cell: every cell); all: every cell",
    )
    p.add_argument(
        "--config",
        default=None,
        metavar="FILE",
        help="the cell config naming the cell (default: cells/sim.yaml)",
    )
    p.add_argument("--recipe", default=None, metavar="NAME", help="lots of one recipe")
    p.add_argument(
        "--since", default=None, metavar="TIME", help="records from TIME (YYYY-MM-DD[THH:MM], local)"
    )
    p.add_argument("--until", default=None, metavar="TIME", help="records before TIME")
    p.add_argument("--group-by", default="lot", choices=GROUP_BY, help="one row per ... (default: lot)")
    p.add_argument(
        "--shifts",
        default=",".join(map(str, DEFAULT_SHIFTS_H)),
        metavar="H,H,..",
        help="shift start hours for --group-by shift (default 6,14,22)",
    )
    p.add_argument(
        "--ideal-cycle-s",
        type=num.number(float, min=0.0, min_exclusive=True),
        default=None,
        metavar="S",
        help="ideal cycle time per part for OEE performance (default: each lot's stored value)",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--html", type=Path, metavar="OUT.html", help="also write an HTML report with charts")
    p.add_argument(
        "--csv", type=Path, metavar="DIR", help="also export parts, steps and alarms as CSV into DIR"
    )
    p.set_defaults(func=_report, own_logging=True)  # see _logging


def _logging() -> None:
    """Errors logged as JSON on stderr, as :func:`cell.cli.main` sets up for other commands: called before the
    report loads code that logs (the trace wing and the config, the charts, the CSV model); the grouped report itself
    reads through the bare driver and logs nothing."""
    from cell.logs import configure_logging

    configure_logging(level="error")


def parse_time(text: str | None, option: str) -> float | None:
    """A local date or date-time (ISO 8601) or epoch seconds."""
    if text is None:
        return None
    try:
        return float(text)
    except ValueError:
        pass
    try:
        return datetime.fromisoformat(text).timestamp()
    except ValueError:
        raise InputError(
            option, f"{text!r}: not a time (YYYY-MM-DD, YYYY-MM-DDTHH:MM or epoch seconds)"
        ) from None


def _cell(args: argparse.Namespace) -> str | None:
    """The cell reported on (None: every cell): ``--cell`` (``all``: every one), else the ``--config``'s name; a
    report grouped by cell without either compares every cell."""
    if args.cell == "all" or (args.cell is None and args.config is None and args.group_by == "cell"):
        return None
    if args.cell is not None:
        return args.cell  # named: no config to read for its name
    _logging()
    from cell.trace.where import cell_name  # the config's name; loads the trace wing and the config model

    return cell_name(args.config, args.cell)[0]


def _shifts(text: str) -> tuple[int, ...]:
    try:
        return tuple(int(h) for h in text.split(","))
    except ValueError:
        raise InputError("--shifts", f"{text!r}: comma-separated start hours, e.g. 6,14,22") from None


def _report(args: argparse.Namespace) -> int:
    sel = Selection(
        lot=args.lot,
        cell=_cell(args),
        recipe=args.recipe,
        since=parse_time(args.since, "--since"),
        until=parse_time(args.until, "--until"),
    )
    if sel.since is not None and sel.until is not None and sel.until <= sel.since:
        raise InputError("--until", f"{args.until}: must be after --since {args.since}")
    if args.html is not None and args.html.suffix.lower() not in (".html", ".htm"):
        raise InputError("--html", f"{args.html}: the output file must end in .html")
    if args.csv is not None and args.csv.exists() and not args.csv.is_dir():
        raise InputError("--csv", f"{args.csv}: exists and is not a directory")
    shifts_h = check_shifts(_shifts(args.shifts))  # a bad option is named before the DB is opened
    t0 = time.perf_counter()
    with TraceReader(args.db) as db:  # one connection for every read of the report
        groups = group_report(db, args.group_by, sel, ideal_cycle_s=args.ideal_cycle_s, shifts_h=shifts_h)
        query_s = time.perf_counter() - t0
        if not groups and sel.cell is not None:
            others = [c for c in cells_of(db) if c != sel.cell]
            if others:  # not an error: say where the rows are
                print(
                    f"cell: {args.db} holds no lots of cell {sel.cell}; its cells: {', '.join(others)} "
                    "(--cell NAME, --cell all)",
                    file=sys.stderr,
                )
        single_lot = args.lot is not None or (args.group_by == "lot" and len(groups) == 1)
        detail = load_detail(db, sel) if (single_lot or args.html or args.csv) else None
        lot_rows = (
            groups
            if args.html is None or args.group_by == "lot"
            else group_report(db, "lot", sel, ideal_cycle_s=args.ideal_cycle_s)
        )
    report = (
        summarize(detail, ideal_cycle_s=args.ideal_cycle_s) if detail is not None and single_lot else None
    )
    if args.html is not None or args.csv is not None:
        _logging()
    if args.html is not None:
        from cell.report.html_page import write_html

        write_html(
            args.html, detail, groups, lot_rows, args.group_by, sel, args.db, ideal_cycle_s=args.ideal_cycle_s
        )
    if args.csv is not None:
        from cell.report.csv_export import export_csv

        written = export_csv(detail, args.csv)
    if args.json:
        out = report.to_dict() if report is not None else {}
        out |= {
            "group_by": args.group_by,
            "groups": [_group_dict(g) for g in groups],
            "query_s": round(query_s, 3),
        }
        print(json.dumps(out))
    else:
        print(format_groups(groups, args.group_by))
        if report is not None:
            print()
            print(format_report(report))
        if args.html is not None:
            print(f"html: {args.html}")
        if args.csv is not None:
            print("csv: " + ", ".join(f"{path} ({n} rows)" for path, n in written))
    return 0


def _group_dict(g) -> dict:
    return dataclasses.asdict(g)
