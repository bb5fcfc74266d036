"""`cell lot`: the physical state the cell keeps in its trace DB, and the operator's actions on it while no run
is going (during a run the same actions are console words of `cell run`).

* ``cell lot status``: open lots, the pallet in place with its slot map, the reject bin, the gripper, the open
  intent and the questions only the operator can answer.
* ``cell lot resume LOT ...``: ``cell run --resume LOT ...``.
* ``cell lot close LOT``: close an interrupted lot as aborted, with the reason.
* ``cell lot pallet`` / ``bin`` / ``hopper``: a pallet was exchanged, the reject bin emptied, the hopper
  refilled (recorded with time and source ``cli``).
* ``cell lot confirm PART --there|--gone``: answer whether a washer whose placement (or drop) was not confirmed
  is in its slot (or the bin).
* ``cell lot recover``: after the trace lost commits (alarm TRACE_LOST), the operator's word on the pallet in
  place and the reject bin; the trace's mark then follows the DB.
* ``cell lot start`` / ``cancel LOT``: queue or cancel a production order of a running ``cell serve`` (its MES
  API, :mod:`cell.cli.lot_start`).

Every action that changes the trace holds the cell (:mod:`cell.cell_lock`) while it writes, so it is refused
while a controller runs the cell (that controller takes it at its console or HMI), never written behind it.
"""

from __future__ import annotations

import argparse
import contextlib
import json
from collections.abc import Iterator

from cell.cli import GROUPS
from cell.cli import argtypes as num
from cell.errors import InputError


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "lot",
        help=GROUPS["lot"],
        description="The physical state kept in the trace DB (pallet map, reject bin, gripper, open intent) and "
        "the operator's actions on it while no run is going.",
    )
    ss = p.add_subparsers(dest="lot_command", metavar="SUBCOMMAND", parser_class=type(p))
    ss.required = True

    def db_arg(q: argparse.ArgumentParser) -> None:
        q.add_argument(
            "--config",
            default=None,
            metavar="FILE",
            help="the cell config: its name is the cell, its trace section the DB (default: cells/sim.yaml)",
        )
        q.add_argument(
            "--db",
            default=None,
            metavar="PATH|URL",
            help="trace DB or postgresql:// URL (default: the config's trace.url, else out/cell.db)",
        )
        q.add_argument("--cell", default=None, metavar="NAME", help="the cell (default: the config's name)")
        q.add_argument("--spool", default=None, metavar="PATH", help="the cell's spool of a server's trace")

    st = ss.add_parser("status", help="open lots, pallet map, reject bin, gripper, open intent, questions")
    db_arg(st)
    st.add_argument("--json", action="store_true", help="one JSON object")
    st.set_defaults(func=cmd_status)

    rs = ss.add_parser(
        "resume",
        help="continue an interrupted lot (cell run --resume LOT)",
        description="The same as 'cell run --resume LOT' with the other options of cell run.",
    )
    rs.add_argument("lot", metavar="LOT", type=num.lot_id)
    from cell.cli.run import add_run_options

    add_run_options(rs, resume=False)
    rs.set_defaults(func=cmd_resume)

    from cell.cli.lot_start import register_cancel, register_start

    register_start(ss)
    register_cancel(ss)

    cl = ss.add_parser("close", help="close an interrupted lot as aborted, with the reason")
    cl.add_argument("lot", metavar="LOT", type=num.lot_id)
    cl.add_argument("--reason", required=True, help="why (recorded with the alarm LOT_CLOSED)")
    db_arg(cl)
    cl.set_defaults(func=cmd_close)

    from cell.core.operator_actions import TABLE

    for action in (a for a in TABLE if a.offline is not None and not a.carries):
        name, text = action.name, action.offline
        a = ss.add_parser(name, help=text, description=f"Record that {text}.")
        db_arg(a)
        a.set_defaults(func=cmd_action, action=name)

    cf = ss.add_parser(
        "confirm",
        help="answer whether an unconfirmed washer is in its slot (or the bin)",
        description="A placement or drop was intended but not confirmed and the gripper was empty: tell the "
        "cell whether the washer is there. Until then the pallet (or bin) receives nothing.",
    )
    cf.add_argument("part", metavar="PART")
    g = cf.add_mutually_exclusive_group(required=True)
    g.add_argument("--there", action="store_true", help="the washer is in its slot / the bin")
    g.add_argument("--gone", action="store_true", help="it is not: traced as lost")
    db_arg(cf)
    cf.set_defaults(func=cmd_confirm)

    rc = ss.add_parser(
        "recover",
        help="after the trace lost commits (TRACE_LOST): confirm the pallet and the reject bin",
        description="The trace is behind its mark (a lost WAL, a restored backup, a replaced file) or damaged: "
        "the cell moves nothing until the operator has looked and says what the pallet in place holds (an "
        "empty pallet put in place, or slot by slot) and how many washers the reject bin holds.",
    )
    pg = rc.add_mutually_exclusive_group(required=True)
    pg.add_argument("--pallet-exchanged", action="store_true", help="an empty pallet is in place now")
    pg.add_argument(
        "--occupied",
        nargs="*",
        metavar="R,C",
        type=_slot,
        help="exactly these slots hold a washer (none: empty)",
    )
    rc.add_argument(
        "--bin",
        required=True,
        type=num.number(int, min=0, max=1_000_000),
        metavar="N",
        help="washers in the reject bin",
    )
    db_arg(rc)
    rc.set_defaults(func=cmd_recover)


def _slot(text: str) -> tuple[int, int]:
    try:
        r, c = (int(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: a slot is ROW,COL (from 0)") from None
    if r < 0 or c < 0:
        raise argparse.ArgumentTypeError(f"{text!r}: a slot is ROW,COL (from 0)")
    return (r, c)


def _where(args: argparse.Namespace):
    from cell.trace import for_command

    return for_command(config=args.config, db=args.db, cell=args.cell, spool=args.spool)


@contextlib.contextmanager
def _db(args: argparse.Namespace, action: str | None = None) -> Iterator:
    """The cell's trace; for an ``action`` (a change of the physical state) held against a running controller,
    which refuses it (exit 4): the controller takes the action at its console or HMI instead."""
    from cell.cell_lock import offline_action

    where = _where(args)
    with contextlib.ExitStack() as stack:
        if action is not None:
            stack.enter_context(offline_action(where, f"cell lot {action}"))
        if not where.exists():
            raise InputError("--db", f"{where.target}: no such trace DB")
        yield stack.enter_context(where.open())


def status(db) -> dict:
    ps = db.physical_state()
    slots = {f"{r},{c}": {"part": pid, "state": st} for (r, c), (pid, st) in sorted(ps.slots.items())}
    questions = [
        {"part": pid, "where": "slot", "slot": key}
        for key, v in slots.items()
        if v["state"] == "uncertain"
        for pid in [v["part"]]
    ]
    if ps.reject_bin_uncertain:
        questions.append({"part": ps.reject_bin_uncertain, "where": "bin"})
    it = ps.open_intent
    return {
        "open_lots": [lot.lot_id for lot in db.open_lots()],
        "pallet": {"id": ps.pallet_id, "rows": ps.pallet_rows, "cols": ps.pallet_cols, "slots": slots},
        "reject_bin": ps.reject_bin_count,
        "gripper": ps.gripper_part,
        "open_intent": None if it is None else {"kind": it.kind, "part": it.part_id, "slot": it.slot},
        "questions": questions,
    }


def cmd_status(args: argparse.Namespace) -> int:
    from cell.cell_lock import HEARTBEAT_S, STALE_PERIODS, controller_lease

    with _db(args) as db:
        s = status(db)
    lease = controller_lease(_where(args))
    s["controller"] = (
        None
        if lease is None
        else {
            "holder": lease[0].describe(),
            "pid": lease[0].pid,
            "heartbeat_age_s": round(lease[1], 1),
            "renewed": lease[1] <= STALE_PERIODS * HEARTBEAT_S,
        }
    )
    if args.json:
        print(json.dumps(s))
        return 0
    p = s["pallet"]
    print(f"open lots   {', '.join(s['open_lots']) or '-'}")
    c = s["controller"]
    held = "-" if c is None else f"{c['holder']}, heartbeat {c['heartbeat_age_s']:.1f} s ago"
    if c is not None and not c["renewed"]:
        held += (
            " (not renewed: its process is gone or stalled; the next cell run takes the cell over if gone)"
        )
    print(f"controller  {held}")
    if p["id"] is None:
        print("pallet      none recorded yet")
    else:
        print(f"pallet      {p['id']} ({p['rows']} x {p['cols']}), {len(p['slots'])} slots taken")
        for r in range(p["rows"]):
            row = "".join(
                {"occupied": "#", "uncertain": "?"}.get(p["slots"].get(f"{r},{c}", {}).get("state"), ".")
                for c in range(p["cols"])
            )
            print(f"            {row}")
    print(f"reject bin  {s['reject_bin']}")
    print(f"gripper     {s['gripper'] or 'empty'}")
    it = s["open_intent"]
    intent = "-" if it is None else f"{it['kind']} {it['part']} (not confirmed)"
    print(f"intent      {intent}")
    for q in s["questions"]:
        where = f"slot {q['slot']}" if q["where"] == "slot" else "the reject bin"
        print(f"question    is {q['part']} in {where}?  cell lot confirm {q['part']} --there|--gone")
    return 0


def cmd_resume(args: argparse.Namespace) -> int:
    from cell.cli.run import cmd_run

    args.resume = args.lot
    args.lot = None
    return cmd_run(args)


def cmd_close(args: argparse.Namespace) -> int:
    with _db(args, "close") as db:
        if args.lot not in [lot.lot_id for lot in db.open_lots()]:
            raise InputError(args.lot, "no open lot of that name")
        with db.transaction():
            db.raise_alarm(args.lot, "LOT_CLOSED", "warning", f"closed by the operator: {args.reason}")
            db.end_lot(args.lot, "aborted")
    print(f"lot {args.lot} closed as aborted")
    return 0


@contextlib.contextmanager
def _port(args: argparse.Namespace, verb: str) -> Iterator:
    """The cell's trace port as the runner writes it (its writer, :class:`cell.trace.TracePort`), held against a
    running controller, which refuses the action (exit 4): it takes it at its console or HMI instead."""
    from cell.cell_lock import offline_action

    where = _where(args)
    with offline_action(where, f"cell lot {verb}"):
        if not where.exists():
            raise InputError("--db", f"{where.target}: no such trace DB")
        writer = where.writer()
        try:
            yield writer
        finally:
            writer.close()


def _offline(args: argparse.Namespace, verb: str, action: str, what: str, *carries) -> int:
    """An operator action of :mod:`cell.core.operator_actions` taken offline (``cell lot VERB``): checked
    against the table and performed by the runner's own dispatch (:func:`cell.runner.operator.perform_offline`)
    on the trace port; a refusal is an error naming ``what``."""
    from cell.runner.operator import perform_offline
    from cell.trace import TraceError

    with _port(args, verb) as port:
        try:
            print(perform_offline(action, carries, port))
        except (TraceError, ValueError) as exc:
            raise InputError(what, str(exc)) from None
    return 0


def cmd_action(args: argparse.Namespace) -> int:
    """``cell lot pallet|bin|hopper``."""
    return _offline(args, args.action, args.action, args.action)


def cmd_confirm(args: argparse.Namespace) -> int:
    """``cell lot confirm PART --there|--gone``: the operator's answer."""
    return _offline(args, "confirm", "answer", args.part, args.part, args.there)


def cmd_recover(args: argparse.Namespace) -> int:
    from cell.cell_lock import offline_action
    from cell.trace import TraceDB, TraceError
    from cell.trace.mark import TraceLost, confirm, damaged, mark_path, read_mark, set_aside

    where = _where(args)
    with offline_action(where, "cell lot recover"):  # refused while a controller runs the cell
        why = damaged(where.local_path, cell_id=where.cell_id) if where.local_path.exists() else "missing"
        if why is not None:  # nothing in it can be built on: kept aside, a new trace starts from the answer
            if args.cell is None and args.config is None:
                raise InputError(
                    "--cell", f"the trace is {why}: name the cell a new one is for (its config's name)"
                )
            if why != "missing":
                print(
                    f"trace {where.local_path} is damaged ({why}): kept as {set_aside(where.local_path, why)}"
                )
            TraceDB(where.local_path, cell_id=where.cell_id).close()
        try:
            mark = read_mark(mark_path(where.local_path))
        except TraceLost:
            mark = None  # damaged: the operator's answer replaces it
        size = (mark.rows, mark.cols) if mark is not None and mark.rows else None
        with _db(args) as db:
            try:
                pallet = db.confirm_physical_state(
                    occupied=None if args.pallet_exchanged else args.occupied,
                    bin_count=args.bin,
                    source="cli",
                    size=size,
                )
            except TraceError as exc:
                raise InputError("--occupied", str(exc)) from None
            confirm(db, mark_path(where.local_path))
            n = len(db.pallet_map(pallet))
    print(f"pallet {pallet} in place with {n} washers, reject bin {args.bin}: the trace builds on this")
    return 0
