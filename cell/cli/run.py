"""`cell run`: run a production lot on the simulated or a real cell, with live progress and a final report."""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
import time
from pathlib import Path

from adapters.errors import DeviceError
from cell.cli import GROUPS
from cell.cli import argtypes as num
from cell.errors import InputError
from cell.ports.console import CONSOLE_HELP, console_word


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "run",
        help=GROUPS["run"],
        description="Run a lot of washers: feed, flip, identify, pick, inspect, palletize, every part traced. "
        "The cell continues from the physical state in the trace DB (pallet map, reject bin, gripper). "
        "Exit codes: 0 the lot completed; 1 it ended otherwise (stopped, aborted, held unattended) or a device "
        "fault; 2 bad input; 3 a restart found an interrupted lot or a washer in flight and the operator's Reset "
        "is needed (attended: type reset; unattended: --reset); 130 / 143 stopped by SIGINT / SIGTERM (the "
        "washer in hand finished, the lot closed).",
    )
    add_run_options(p, resume=True)
    p.set_defaults(func=cmd_run)


def add_run_options(p: argparse.ArgumentParser, *, resume: bool) -> None:
    """The options of ``cell run`` (also taken by ``cell lot resume``, which names the lot itself)."""
    where = p.add_mutually_exclusive_group(required=True)
    where.add_argument("--sim", action="store_true", help="the in-process simulated cell (cells/sim.yaml)")
    where.add_argument("--config", metavar="FILE", help="a cell config (e.g. cells/sim-wire.yaml)")
    p.add_argument("--recipe", default="ka-real", help="recipe name or file (default: ka-real)")
    p.add_argument(
        "--parts", type=num.positive_int(), default=50, help="parts to palletize or reject (default: 50)"
    )
    p.add_argument(
        "--db",
        default=None,
        metavar="PATH|URL",
        help="trace DB: SQLite file or postgresql:// URL (default: the config's trace.url, else out/cell.db)",
    )
    if resume:
        p.add_argument("--lot", type=num.lot_id, help="lot id (default: LOT-<date>-<time>)")
        p.add_argument(
            "--resume",
            metavar="LOT",
            type=num.lot_id,
            help="continue LOT (interrupted or ended without completing) instead of a new lot",
        )
    p.add_argument(
        "--reset",
        action="store_true",
        help="the operator gives Reset now: after a restart that left a washer in flight, motion may begin",
    )
    p.add_argument(
        "--stop-timeout-s",
        type=num.timeout_s(),
        default=30.0,
        help="after SIGTERM/SIGINT, abort if the Stop path has not ended after this long (default 30)",
    )
    p.add_argument("--realtime", action="store_true", help="simulated devices move in real time")
    p.add_argument(
        "--time-scale", type=num.time_scale(), help="simulated device time scale (1 = real time, 0 = fastest)"
    )
    p.add_argument("--seed", type=num.seed(), help="seed of the simulated cell (default from the config)")
    p.add_argument(
        "--hopper", type=num.positive_int(), help="washers in the simulated hopper (default from the config)"
    )
    p.add_argument("--log", help="JSON-lines log file (default: out/logs/<cell>-<lot>.jsonl)")
    p.add_argument("--quiet", action="store_true", help="no live progress line")
    p.add_argument(
        "--hmi",
        metavar="[HOST:]PORT",
        help="serve the web HMI there (default: as the config's hmi section says; a bare port binds 127.0.0.1)",
    )
    p.add_argument("--opcua", metavar="[HOST:]PORT", help="serve PackTags over OPC UA there (config: opcua)")
    p.add_argument(
        "--packtags-modbus",
        metavar="[HOST:]PORT",
        help="serve PackTags over Modbus TCP there (config: packtags_modbus; map: cell packtags map)",
    )
    p.add_argument(
        "--mqtt",
        metavar="HOST:PORT",
        help="publish Sparkplug B telemetry to this MQTT broker (config: mqtt; cell packtags sparkplug)",
    )
    p.add_argument(
        "--faults",
        metavar="PLAN",
        help="a fault plan (YAML; cell faults kinds) applied to the in-process simulated devices (--sim)",
    )
    p.add_argument("--json", action="store_true", help="print the final report as one JSON object")


def cmd_run(args: argparse.Namespace) -> int:
    from cell.cell_lock import CONTROLLER, hold_cell
    from cell.config import load_config
    from cell.logs import check_log_path, lot_log_path
    from cell.recipe import load_recipe
    from cell.trace import resolve

    if args.resume and args.lot and args.lot != args.resume:
        raise InputError("--lot", f"{args.lot}: --resume {args.resume} continues that lot")
    listen = server_overrides(args)
    faults = load_fault_plan(args.faults) if getattr(args, "faults", None) else None
    cfg, cfg_path = load_config(args.config or "sim")
    recipe = load_recipe(args.recipe)
    lot = args.resume or args.lot or time.strftime("LOT-%Y%m%d-%H%M%S")
    where = resolve(args.db, cell_id=cfg.name, trace_cfg=cfg.trace)
    log_path = Path(args.log) if args.log else lot_log_path(cfg.name, lot)
    check_log_path(log_path, "--log")
    # one controller per cell: refused here (exit 4, naming the holder) before the trace is touched
    hold = hold_cell(where, CONTROLLER)
    try:
        return _run_held(args, cfg, cfg_path, recipe, lot, where, log_path, listen, faults, hold)
    finally:
        hold.release()


def _run_held(args, cfg, cfg_path, recipe, lot, where, log_path, listen, faults, hold) -> int:
    """The rest of ``cell run`` once this process holds the cell (``hold``)."""
    from cell.logs import configure_logging
    from cell.report.production import format_report
    from cell.session import open_session
    from cell.trace.mark import refuse_lost

    refusal = refuse_lost(where.local_path, cell_id=cfg.name, db_arg=str(args.db or where.db))
    if refusal is not None:  # checked before the lot is looked up: a lost lot is a finding, not bad input
        print(f"restart: {refusal}", file=sys.stderr)
        return EXIT_NEEDS_RESET
    try:
        interrupted = check_restart(where, lot, resume=bool(args.resume))
    except Exception as exc:  # a storage fault while closing old lots: an alarm line, not a traceback
        from cell.trace.writer import storage_reason

        if storage_reason(exc) is None:
            raise
        print(f"alarm TRACE_WRITE_FAILED: {where.local_path}: {storage_reason(exc)}", file=sys.stderr)
        return 1
    stale = hold.take_lease()
    if stale is not None:  # its process is gone (the OS lock was free): the restart reconcile below runs
        print(
            f"restart: the lease of {stale.describe()} was left by a process that is gone: taken over",
            file=sys.stderr,
        )
    configure_logging(log_path)
    time_scale = 1.0 if args.realtime else args.time_scale
    progress = None if args.quiet else _Progress(args.parts)
    session = open_session(
        cfg,
        cfg_path,
        recipe,
        db_path=where.db,
        lot_id=lot,
        parts=args.parts,
        seed=args.seed,
        hopper_parts=args.hopper,
        time_scale=time_scale,
        on_progress=progress,
        resume=bool(args.resume),
        faults=faults,
    )
    attended = sys.stdin is not None and sys.stdin.isatty()
    controller = session.controller
    needs_reset = controller.restart_pending or interrupted
    if needs_reset:
        print(f"restart: {restart_summary(session, interrupted)}", file=sys.stderr)
        if not args.reset and not attended:
            session.close()
            print(
                "restart: no motion until the operator's Reset: run again with --reset (or attended, type reset)",
                file=sys.stderr,
            )
            return EXIT_NEEDS_RESET
    stopper = _SignalStop(controller, args.stop_timeout_s)
    autostart = args.reset or not needs_reset
    final = asyncio.run(_run(session, attended, stopper, autostart=autostart, listen=listen))
    if progress:
        progress.finish()
    if not controller.lot_started:
        # the unit never got to Start (a device failed in Resetting, e.g. a killed simulator): there is no lot
        # to report; the alarm names the device
        for code, message in controller.alarms:
            print(f"alarm {code}: {message}", file=sys.stderr)
        raise DeviceError(
            "cell",
            f"lot {lot} never started (end state {final.label})"
            + (f": {controller.alarms[-1][0]} {controller.alarms[-1][1]}" if controller.alarms else ""),
        )
    report = session.report()
    if args.json:
        print(json.dumps(report.to_dict() | {"end_state": final.label, "log": str(log_path)}))
    else:
        print(format_report(report))
        print(f"end state: {final.label}   log: {log_path}   db: {where.target}")
        status = session.trace.sync_status()
        if status is not None and status.pending:
            print(
                f"trace: {status.pending} changes wait in {where.spool} for the server ({status.last_error})"
            )
        for code, message in session.controller.alarms:
            print(f"alarm {code}: {message}")
    if stopper.signum is not None:
        return 128 + stopper.signum
    return 0 if final.label == "Complete" else 1


EXIT_NEEDS_RESET = 3


def load_fault_plan(path: str):
    """The fault plan of ``--faults``; a bad one is bad input (one line naming the file and field, exit 2)."""
    from sim_adapters.fault_plan import FaultPlanError, load_plan

    try:
        return load_plan(path)
    except FaultPlanError as exc:
        raise InputError(exc.where, exc.message) from None


def server_overrides(args: argparse.Namespace):
    """The --hmi / --opcua / --packtags-modbus / --mqtt addresses, checked before anything starts."""
    from cell.config import parse_listen
    from cell.servers import Listen

    given = {}
    for opt in ("hmi", "opcua", "packtags_modbus", "mqtt"):
        value = getattr(args, opt, None)
        if value is not None:
            try:
                parse_listen(value)
            except ValueError as exc:
                raise InputError("--" + opt.replace("_", "-"), str(exc)) from None
            given[opt] = value
    return Listen(**given)


def check_restart(where, lot: str, *, resume: bool) -> bool:
    """Before anything connects: close the lots a previous run left open (other than a resumed ``lot``), each
    with an alarm naming why. Returns True when ``lot`` itself was interrupted (its run ended without closing
    it: a kill or a crash), which makes this run a restart. ``where``: the cell's :class:`CellTrace`."""
    db_path = where.target
    if not where.exists():
        if resume:
            raise InputError("--resume", f"{lot}: no trace DB at {db_path}")
        return False
    interrupted = False
    with where.open() as db:
        known = {x.lot_id: x for x in db.lots()}
        if resume:
            if lot not in known:
                raise InputError("--resume", f"{lot}: no such lot in {db_path}")
            if known[lot].end_state == "complete":
                raise InputError("--resume", f"{lot}: the lot is complete")
            interrupted = known[lot].end_state is None
            db.reopen_lot(lot)
        elif lot in known:
            raise InputError("--lot", f"{lot}: the lot already exists in {db_path} (use --resume {lot})")
        for open_lot in db.open_lots():
            if open_lot.lot_id == lot:
                continue
            reason = f"lot {open_lot.lot_id} was interrupted and not resumed: closed as aborted at restart"
            with db.transaction():
                db.raise_alarm(open_lot.lot_id, "LOT_CLOSED_AT_RESTART", "warning", reason)
                db.end_lot(open_lot.lot_id, "aborted")
            print(f"restart: {reason}", file=sys.stderr)
    return interrupted


def restart_summary(session, interrupted: bool) -> str:
    c = session.controller
    part = c.core.in_flight
    ps = session.trace.physical_state()
    bits = [f"lot {c.settings.lot_id} was interrupted"] if interrupted else []
    if part is not None:
        bits.append(
            f"part {part.part_id} in flight" + (f" ({part.intent.text} not confirmed)" if part.intent else "")
        )
    if ps.open_intent is not None and part is None:
        bits.append(f"open intent: {ps.open_intent.kind} {ps.open_intent.part_id}")
    return "; ".join(bits) + "; Reset reads the part-present sensor and reconciles before anything moves"


class _SignalStop:
    """SIGTERM / SIGINT take the Stop path: the washer in hand is finished, the lot closed, the trace flushed. A
    second signal, or the Stop path lasting longer than ``timeout_s``, aborts (the washer stays accounted for
    as in flight)."""

    def __init__(self, controller, timeout_s: float) -> None:
        self.controller = controller
        self.timeout_s = timeout_s
        self.signum: int | None = None
        self._timer: asyncio.TimerHandle | None = None

    def install(self, loop: asyncio.AbstractEventLoop) -> None:
        """Handle the signals on ``loop`` and look at every progress tick of the controller (:meth:`watch`)."""
        import signal

        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(sig, self._on_signal, sig, loop)
        previous = self.controller.on_progress

        def tick(c) -> None:
            if previous is not None:
                previous(c)
            self.watch()

        self.controller.on_progress = tick

    def _on_signal(self, sig: int, loop: asyncio.AbstractEventLoop) -> None:
        from cell.core.packml import Command

        c = self.controller
        if self.signum is None:
            self.signum = int(sig)
            c._log.warning("cell.signal", signal=int(sig), action="stop")
            c.send(Command.STOP).add_done_callback(lambda f: f.cancelled() or f.exception())
            self._timer = loop.call_later(self.timeout_s, self._abort, "stop timed out")
        else:
            self._abort("second signal")

    def _abort(self, why: str) -> None:
        from cell.core.packml import Command

        c = self.controller
        c._log.warning("cell.signal", action="abort", why=why)
        c.send(Command.ABORT).add_done_callback(lambda f: f.cancelled() or f.exception())

    def watch(self) -> None:
        """Called on every progress tick: once stopped after a signal, end the run."""
        from cell.core.packml import State

        if self.signum is not None and self.controller.state in (
            State.STOPPED,
            State.ABORTED,
            State.COMPLETE,
            State.IDLE,
        ):
            if self._timer is not None:
                self._timer.cancel()
            self.controller.shutdown()


async def _run(session, attended: bool, stopper: _SignalStop, *, autostart: bool = True, listen=None):
    from cell.servers import Listen, operator_servers

    async with operator_servers(session, listen or Listen()) as served:
        for name, url in served.urls.items():
            print(f"serving {name}: {url}", file=sys.stderr)
        for name, url in served.publishing.items():
            print(f"publishing {name}: {url}", file=sys.stderr)
        # an operator at the HMI or a line PLC can clear what stops the unit: the run then waits for them
        return await _run_lot(session, attended or served.remote_commands, stopper, autostart=autostart)


async def _run_lot(session, attended: bool, stopper: _SignalStop, *, autostart: bool = True):
    """Run the lot. Attended (a terminal on stdin): the operator types PackML commands (hold, unhold, stop, abort,
    clear, reset, start, suspend, unsuspend) and the physical actions (``pallet`` after exchanging a full pallet,
    ``bin`` after emptying the reject bin, ``hopper`` after a refill, ``slot occupied|empty`` or ``part ID
    there|gone`` to answer a question), ``quit`` to leave. Unattended: the run also ends when the cell needs an
    operator (Held, Aborted, Stopped, or Suspended with HOPPER_EMPTY when no simulated operator refills)."""

    loop = asyncio.get_running_loop()
    stopper.install(loop)
    controller = session.controller
    if not attended:
        return await session.run_unattended(autostart=autostart)

    def perform(line: str) -> None:
        reply = console_word(controller, line)
        if reply:
            print(f"\n{reply}", file=sys.stderr)

    def console() -> None:
        for line in sys.stdin:
            loop.call_soon_threadsafe(perform, line)

    import threading

    threading.Thread(target=console, name="operator-console", daemon=True).start()
    print(f"operator: {CONSOLE_HELP}", file=sys.stderr)
    return await session.run(autostart=autostart)


class _Progress:
    """One live line on stderr: state, parts done, good/reject, parts/min, and the first active alarm with what
    the operator does about it, in the terminal's words (``PALLET_FULL: exchange pallet 1, then type `pallet```)."""

    def __init__(self, target: int) -> None:
        self.target = target
        self.t0 = time.perf_counter()
        self.tty = sys.stderr.isatty()
        self._last_print = 0.0
        self._news: tuple | None = None

    def __call__(self, controller) -> None:
        from cell.ports.snapshot import active_alarms

        s = controller.stats
        dt = time.perf_counter() - self.t0
        ppm = s.parts_done / dt * 60 if dt > 0 else 0.0
        line = (
            f"{controller.state.label:<12} parts {s.parts_done:>4}/{self.target}  good {s.good:>4}  "
            f"reject {s.reject:>3}  {ppm:7.1f} parts/min"
        )
        alarms = active_alarms(controller)
        if alarms:  # what the cell waits for, and what the operator does about it
            line += f"  {alarms[0].code}: {alarms[0].console_action}"
        now = time.perf_counter()
        news = (controller.state, alarms[0].code if alarms else None)  # printed at once, even when not a tty
        if self.tty:
            sys.stderr.write("\r" + line + "\x1b[K")  # clear what a longer previous line left
            sys.stderr.flush()
        elif now - self._last_print > 2.0 or s.parts_done == self.target or news != self._news:
            sys.stderr.write(line + "\n")
            self._last_print = now
        self._news = news

    def finish(self) -> None:
        if self.tty:
            sys.stderr.write("\n")
