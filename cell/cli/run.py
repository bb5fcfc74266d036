"""`cell run`: run a production lot on the simulated or a real cell, with live progress and a final report."""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
import time
from pathlib import Path

from cell.errors import InputError


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "run",
        help="run a production lot",
        description="Run a lot of washers: feed, flip, identify, pick, inspect, palletize, every part traced. "
        "Exit 0 when the lot completes, 1 when it ends aborted or stopped.",
    )
    where = p.add_mutually_exclusive_group(required=True)
    where.add_argument("--sim", action="store_true", help="the in-process simulated cell (cells/sim.yaml)")
    where.add_argument("--config", metavar="FILE", help="a cell config (e.g. cells/sim-wire.yaml)")
    p.add_argument("--recipe", default="ka-real", help="recipe name or file (default: ka-real)")
    p.add_argument("--parts", type=int, default=50, help="parts to palletize or reject (default: 50)")
    p.add_argument("--db", default="out/cell.db", help="traceability database (default: out/cell.db)")
    p.add_argument("--lot", help="lot id (default: LOT-<date>-<time>)")
    p.add_argument("--realtime", action="store_true", help="simulated devices move in real time")
    p.add_argument(
        "--time-scale", type=float, help="simulated device time scale (1 = real time, 0 = fastest)"
    )
    p.add_argument("--seed", type=int, help="seed of the simulated cell (default from the config)")
    p.add_argument("--hopper", type=int, help="washers in the simulated hopper (default from the config)")
    p.add_argument("--log", help="JSON-lines log file (default: out/logs/<lot>.jsonl)")
    p.add_argument("--quiet", action="store_true", help="no live progress line")
    p.add_argument("--json", action="store_true", help="print the final report as one JSON object")
    p.set_defaults(func=cmd_run)


def cmd_run(args: argparse.Namespace) -> int:
    from cell.config import load_config
    from cell.logs import configure_logging
    from cell.recipe import load_recipe
    from cell.report import format_report
    from cell.session import open_session

    if args.parts < 1:
        raise InputError("--parts", f"{args.parts}: must be >= 1")
    cfg, cfg_path = load_config(args.config or "sim")
    recipe = load_recipe(args.recipe)
    lot = args.lot or time.strftime("LOT-%Y%m%d-%H%M%S")
    log_path = Path(args.log or f"out/logs/{lot}.jsonl")
    configure_logging(log_path)
    time_scale = 1.0 if args.realtime else args.time_scale
    progress = None if args.quiet else _Progress(args.parts)
    session = open_session(
        cfg,
        cfg_path,
        recipe,
        db_path=args.db,
        lot_id=lot,
        parts=args.parts,
        seed=args.seed,
        hopper_parts=args.hopper,
        time_scale=time_scale,
        on_progress=progress,
    )
    attended = sys.stdin is not None and sys.stdin.isatty()
    final = asyncio.run(_run(session, attended))
    if progress:
        progress.finish()
    report = session.report()
    if args.json:
        print(json.dumps(report.to_dict() | {"end_state": final.label, "log": str(log_path)}))
    else:
        print(format_report(report))
        print(f"end state: {final.label}   log: {log_path}   db: {args.db}")
        for code, message in session.controller.alarms:
            print(f"alarm {code}: {message}")
    return 0 if final.label == "Complete" else 1


async def _run(session, attended: bool):
    """Run the lot. Attended (a terminal on stdin): the operator types PackML commands (hold, unhold, stop, abort,
    clear, reset, start, suspend, unsuspend), ``pallet`` after exchanging a full pallet, ``quit`` to leave.
    Unattended: the run also ends when the cell needs an operator (Held, Aborted, Stopped, or Suspended with
    HOPPER_EMPTY when no simulated operator refills the hopper)."""
    from cell.packml import Command, State
    from cell.sim_operator import end_when_starved

    if not attended:
        if not session.hopper_refill:
            end_when_starved(session.controller)
        return await session.run(
            exit_states=frozenset({State.COMPLETE, State.ABORTED, State.STOPPED, State.HELD})
        )
    loop = asyncio.get_running_loop()
    controller = session.controller

    def perform(line: str) -> None:
        word = line.strip().lower()
        if not word:
            return
        if word == "quit":
            controller.shutdown()
        elif word == "pallet":
            controller.pallet_exchanged()
        else:
            try:
                fut = controller.send(Command.parse(word))
            except ValueError as exc:
                print(f"\n{exc}; also: pallet, quit", file=sys.stderr)
                return
            fut.add_done_callback(
                lambda f: f.cancelled() or (f.exception() and print(f"\n{f.exception()}", file=sys.stderr))
            )

    def console() -> None:
        for line in sys.stdin:
            loop.call_soon_threadsafe(perform, line)

    import threading

    threading.Thread(target=console, name="operator-console", daemon=True).start()
    print("operator: type hold, unhold, stop, abort, clear, reset, start, pallet or quit", file=sys.stderr)
    return await session.run()


class _Progress:
    """One live line on stderr: state, parts done, good/reject, parts/min."""

    def __init__(self, target: int) -> None:
        self.target = target
        self.t0 = time.perf_counter()
        self.tty = sys.stderr.isatty()
        self._last_print = 0.0

    def __call__(self, controller) -> None:
        s = controller.stats
        dt = time.perf_counter() - self.t0
        ppm = s.parts_done / dt * 60 if dt > 0 else 0.0
        line = (
            f"{controller.state.label:<12} parts {s.parts_done:>4}/{self.target}  good {s.good:>4}  "
            f"reject {s.reject:>3}  {ppm:7.1f} parts/min"
        )
        now = time.perf_counter()
        if self.tty:
            sys.stderr.write("\r" + line)
            sys.stderr.flush()
        elif now - self._last_print > 2.0 or s.parts_done == self.target:
            sys.stderr.write(line + "\n")
            self._last_print = now

    def finish(self) -> None:
        if self.tty:
            sys.stderr.write("\n")
