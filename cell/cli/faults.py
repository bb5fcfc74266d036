"""`cell faults`: the fault kinds a plan can name, and the device x kind x step matrix."""

from __future__ import annotations

import argparse
import json
import sys
import time

from cell.cli import GROUPS
from cell.cli import argtypes as num


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "faults",
        help=GROUPS["faults"],
        description="Fault injection on the simulated cell: 'kinds' prints what a fault plan can name (device, "
        "kind, the steps it can hit, the alarm the cell raises); 'matrix' runs every meaningful device x kind x "
        "step x attempt on a small lot and judges each row (exit 1 if any row fails).",
    )
    ss = p.add_subparsers(dest="faults_command", metavar="SUBCOMMAND", parser_class=type(p))
    ss.required = True
    k = ss.add_parser("kinds", help="print the fault kinds table")
    k.add_argument("--json", action="store_true", help="one JSON object")
    k.set_defaults(func=cmd_kinds)
    m = ss.add_parser(
        "matrix",
        help="run the fault matrix on the in-process simulated cell",
        description="One small lot per row with the row's fault plan; the operator gives Clear, Reset, Start "
        "(Unhold after a hold) once the fault's cause is gone. Each row: end state, alarm, where every washer "
        "is per twin and per DB, recovery, pass/fail. Exit 1 if any row fails.",
    )
    m.add_argument(
        "--filter",
        action="append",
        default=[],
        metavar="GLOB",
        help="rows whose device/kind/step/attempt match (repeatable)",
    )
    m.add_argument("--sample", type=num.positive_int(), help="only N rows spread over the kinds")
    m.add_argument("--json", action="store_true", help="one JSON object with every row")
    m.add_argument(
        "--wire",
        action="store_true",
        help="the rows the wire simulators can produce, over the real adapters (cells/sim-wire.yaml; fresh "
        "simulator processes per row; as root, in a private network namespace); give --sample N for a subset",
    )
    m.add_argument(
        "--workers",
        type=int,
        help="in-process rows in this many processes at once (default: cores, at most 2)",
    )
    m.set_defaults(func=cmd_matrix)


def cmd_kinds(args: argparse.Namespace) -> int:
    from dataclasses import asdict

    from sim_adapters.fault_plan import KINDS, kinds_table

    print(json.dumps({"kinds": [asdict(k) for k in KINDS]}) if args.json else kinds_table())
    return 0


def cmd_matrix(args: argparse.Namespace) -> int:
    from cell.errors import InputError
    from cell.faults.matrix import judge, places_text, rows, sample, wire_rows

    if args.sample is not None and args.sample < 1:
        raise InputError("--sample", f"{args.sample}: must be >= 1")
    if args.workers is not None and not 1 <= args.workers <= 16:
        raise InputError("--workers", f"{args.workers}: must be within 1..16")
    todo, not_applicable = rows(args.filter)
    if args.wire:
        todo = wire_rows(todo)
    if args.sample:
        todo = sample(todo, args.sample)
    if not todo:
        raise InputError("--filter", f"{' '.join(args.filter)}: matches no row")
    if args.wire:
        from cell.config import load_config
        from cell.faults.wire import WIRE_CONFIG
        from cell.sim.wire_cell import check_wire_config, serve_cameras_here

        cfg, cfg_path = load_config(WIRE_CONFIG)
        check_wire_config(cfg, cfg_path)
        again = [
            sys.executable,
            "-m",
            "cell",
            "faults",
            "matrix",
            "--wire",
            *(["--json"] if args.json else []),
        ]
        again += [a for f in args.filter for a in ("--filter", f)] + (
            ["--sample", str(args.sample)] if args.sample else []
        )
        code = serve_cameras_here(cfg, again)
        if code is not None:
            return code
    t0 = time.perf_counter()
    out = []
    for row, o in _outcomes(todo, args):
        v = judge(row, o)
        rec = {
            "row": row.key,
            "pass": v.passed,
            "fault_state": o.fault_state,
            "end_state": o.end_state,
            "alarms": [c for c, _ in o.alarms],
            "twin": dict(o.twin),
            "db": dict(o.db),
            "recovery": list(o.recovery),
            "wall_s": round(o.wall_s, 3),
            "reasons": list(v.reasons),
        }
        out.append(rec)
        if not args.json:
            print(
                f"{'pass' if v.passed else 'FAIL'}  {row.key:<48} {o.fault_state:<9} -> {o.end_state:<9} "
                f"alarms {','.join(dict.fromkeys(rec['alarms'])) or '-'}  twin[{places_text(o.twin)}] "
                f"db[{places_text(o.db)}]  recovery {' '.join(o.recovery) or '-'}"
                + (f"  ({'; '.join(v.reasons)})" if v.reasons else ""),
                flush=True,
            )
    wall = time.perf_counter() - t0
    passed = sum(r["pass"] for r in out)
    summary = {
        "wire": bool(args.wire),
        "rows": len(out),
        "passed": passed,
        "pass_pct": round(100 * passed / len(out), 1),
        "wall_s": round(wall, 1),
    }
    if args.json:
        na = [
            {"device": n.device, "kind": n.kind, "step": n.step, "reason": n.reason} for n in not_applicable
        ]
        print(json.dumps({**summary, "results": out, "not_applicable": na}))
    else:
        print(
            f"not applicable: {len(not_applicable)} device x kind x step combinations (--json lists them with the reason)"
        )
        print(f"{passed}/{len(out)} rows pass ({summary['pass_pct']} %), {wall:.1f} s", file=sys.stderr)
    return 0 if passed == len(out) else 1


def _outcomes(todo, args):
    if args.wire:
        from cell.faults.wire import run_row_wire, wire_files

        files = wire_files()
        for row in todo:
            yield row, run_row_wire(row, files)
        return
    from cell.faults.inproc import default_workers, run_rows_inproc

    yield from run_rows_inproc(todo, workers=args.workers or default_workers())
