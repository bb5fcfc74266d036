"""`cell serve`: the cell as an always-on service taking its lots from production orders (``cell.service``)."""

from __future__ import annotations

import argparse
import asyncio
import sys
from pathlib import Path

from cell.cli import GROUPS
from cell.cli import argtypes as num
from cell.cli.run import _SignalStop


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "serve",
        help=GROUPS["serve"],
        description="One long-running controller for one cell: the PackML unit, the interlock monitor and the "
        "servers stay up across lots; lots come from production orders (the HMI's Lot page, the MES API at "
        "/api/orders, `cell lot start`). Starts in Stopped: nothing moves before the operator's Reset. The "
        "restart checks are those of `cell run` (open lots closed, a washer in flight reconciled at Reset, the "
        "order a stopped service was running resumed). SIGTERM/SIGINT take the Stop path (exit 143 / 130). "
        "Exit codes: 2 bad input; 3 the trace lost commits (cell lot recover); 4 the cell is held elsewhere.",
    )
    p.add_argument(
        "--config", metavar="FILE", default="sim", help="a cell config (default: the simulated cell)"
    )
    p.add_argument(
        "--recipe", default="ka-real", help="the recipe the standby lot is loaded with (default ka-real)"
    )
    p.add_argument(
        "--db", default=None, metavar="PATH|URL", help="trace DB (default: the config's, else out/cell.db)"
    )
    p.add_argument("--stop-timeout-s", type=num.timeout_s(), default=30.0, help="abort if Stop lasts longer")
    p.add_argument("--time-scale", type=num.time_scale(), help="simulated device time scale (0 = fastest)")
    p.add_argument("--seed", type=num.seed(), help="seed of the simulated cell")
    p.add_argument("--hopper", type=num.positive_int(), help="washers in the simulated hopper")
    p.add_argument("--log", help="JSON-lines log file (default: out/logs/<cell>-serve.jsonl)")
    for opt in ("hmi", "opcua", "packtags-modbus", "mqtt"):
        p.add_argument(f"--{opt}", metavar="[HOST:]PORT", help=f"serve {opt} there (as `cell run --{opt}`)")
    p.set_defaults(func=cmd_serve)


def cmd_serve(args: argparse.Namespace) -> int:
    from cell.cell_lock import hold_cell
    from cell.cli.run import EXIT_NEEDS_RESET, check_restart, server_overrides
    from cell.config import load_config
    from cell.logs import check_log_path, configure_logging, lot_log_path
    from cell.orders import running_lot
    from cell.service import open_service, serve
    from cell.trace import resolve
    from cell.trace.mark import refuse_lost

    listen = server_overrides(args)
    cfg, cfg_path = load_config(args.config)
    where = resolve(args.db, cell_id=cfg.name, trace_cfg=cfg.trace)
    log_path = lot_log_path(cfg.name, "serve") if args.log is None else Path(args.log)
    check_log_path(log_path, "--log")
    hold = hold_cell(where, SERVE)
    try:
        refusal = refuse_lost(where.local_path, cell_id=cfg.name, db_arg=str(args.db or where.db))
        if refusal is not None:
            print(f"restart: {refusal}", file=sys.stderr)
            return EXIT_NEEDS_RESET
        resumed = running_lot(where.local_path, cfg.name)
        if resumed is not None:
            print(
                f"restart: order {resumed.order_id} (lot {resumed.lot_id}) was running: it resumes after Reset",
                file=sys.stderr,
            )
        # the restart checks of `cell run`: lots left open by a kill are closed (the resumed one reopened)
        lots = _lots(where)
        check_restart(
            where, resumed.lot_id if resumed else "", resume=resumed is not None and resumed.lot_id in lots
        )
        stale = hold.take_lease()
        if stale is not None:
            print(
                f"restart: the lease of {stale.describe()} was left by a process that is gone: taken over",
                file=sys.stderr,
            )
        configure_logging(log_path)
        session, service = open_service(
            cfg,
            cfg_path,
            where,
            recipe_name=args.recipe,
            time_scale=args.time_scale,
            seed=args.seed,
            hopper_parts=args.hopper,
        )
        stopper = ServiceStop(session.controller, args.stop_timeout_s)
        print(f"serving cell {cfg.name}: Stopped; nothing moves before the operator's Reset", file=sys.stderr)
        final = asyncio.run(serve(session, service, stopper, listen, console=sys.stdin is not None))
        service.book.close()
        print(
            f"end state: {final.label}; lots completed: {', '.join(service.lots_done) or 'none'}",
            file=sys.stderr,
        )
        return 128 + stopper.signum if stopper.signum is not None else 0
    finally:
        hold.release()


def _lots(where) -> set[str]:
    if not where.exists():
        return set()
    with where.open() as db:
        return {x.lot_id for x in db.lots()}


SERVE = "cell serve"


class ServiceStop(_SignalStop):
    """The Stop path of ``cell run`` on a signal; a unit already at rest ends at once."""

    def _on_signal(self, sig, loop) -> None:
        super()._on_signal(sig, loop)
        loop.call_later(0.5, self.watch)  # a Stop refused at rest (Stopped) changes no state: look again
