"""`cell sim`: the wire-level simulated cell (device simulator processes over the digital twin).

* ``cell sim serve --config cells/sim-wire.yaml``: serve the twin and start one simulator process per device;
  prints one JSON line with the endpoints, runs until SIGINT/SIGTERM (or ``quit`` on stdin), then stops every
  simulator and prints the final status (twin counts) as one more JSON line.
* ``cell sim lot --config cells/sim-wire.yaml --parts 100``: ``sim serve`` in the background plus
  ``cell run --config ...`` against it; exits with the run's code. When a camera address (127.0.0.2) is on no
  interface, it re-executes itself as root inside a private network namespace (``unshare -n``) and adds it
  there; the host's network configuration is never changed.
* ``cell sim endpoints --config FILE``: what ``serve`` would start, without starting it.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

from cell.cli import GROUPS
from cell.cli import argtypes as num
from cell.errors import InputError

DEVICES = ("feeder", "robot", "io", "feeder_camera", "inspection_camera")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "sim",
        help=GROUPS["sim"],
        description="Device simulator processes speaking the real protocols over a shared digital twin, so the "
        "real adapters can run a lot (cells/sim-wire.yaml).",
    )
    ss = p.add_subparsers(dest="sim_command", metavar="SUBCOMMAND", parser_class=type(p))
    ss.required = True

    serve = ss.add_parser(
        "serve",
        help="serve the twin and start the device simulators until SIGINT/SIGTERM",
        description="Create the twin from the config and recipe, serve it on simulation.twin_socket, start one "
        "simulator process per device and print one JSON line with the endpoints. Runs until SIGINT/SIGTERM or "
        "'quit' on stdin, then stops every simulator and prints the final status (twin counts) as a JSON line. "
        "Console lines on stdin, each answered with one JSON line: 'status', 'twin', 'quit', or 'DEVICE PAYLOAD' "
        '(feeder/robot: a JSON knob such as {"cmd": "servo_error", "motor": 2}; io/feeder_camera/'
        "inspection_camera: a text knob such as 'door open').",
    )
    _common(serve)
    serve.add_argument("--status-out", metavar="FILE", help="also write the final status JSON to FILE")
    serve.set_defaults(func=cmd_serve)

    lot = ss.add_parser(
        "lot",
        help="serve the simulated cell and run a lot against it (private network namespace as root)",
        description="Start 'cell sim serve' in the background, optionally inject simulator faults, run 'cell run "
        "--config FILE' against it and stop the simulators. Exit code: the run's (0 Complete, 1 not). Needs the "
        "camera IPs on an interface; otherwise, as root, re-executes itself inside 'unshare -n' and adds them to "
        "that namespace's lo.",
    )
    _common(lot)
    lot.add_argument(
        "--parts", type=num.positive_int(), default=100, help="parts to palletize or reject (default: 100)"
    )
    lot.add_argument(
        "--db", default="out/sim-wire.db", help="traceability database (default: out/sim-wire.db)"
    )
    lot.add_argument("--lot", type=num.lot_id, help="lot id (default: SIMWIRE-<date>-<time>)")
    lot.add_argument(
        "--lots",
        type=num.positive_int(),
        default=1,
        help="run this many lots in a row against the same simulators (ids LOT-1, LOT-2, ...; default 1): the "
        "cell continues on the pallet the previous lot left",
    )
    lot.add_argument(
        "--inject",
        action="append",
        default=[],
        metavar="DEVICE=PAYLOAD",
        help="a simulator knob sent before the run starts, e.g. "
        '\'feeder={"cmd": "servo_error", "motor": 2}\' or \'io=door open\' (repeatable)',
    )
    lot.add_argument(
        "--timeout-s", type=num.timeout_s(), default=900.0, help="stop the run after this long (default 900)"
    )
    lot.add_argument("--json", action="store_true", help="print the outcome as one JSON object")
    lot.add_argument(
        "--quiet", action="store_true", help="no progress on stderr (the run's progress line, lot by lot)"
    )
    lot.set_defaults(func=cmd_lot)

    tw = ss.add_parser(
        "twin",
        help="serve only the digital twin, for in-process devices (simulation.served_twin: true)",
        description="Create the twin from the config and recipe and serve it on simulation.twin_socket until "
        "SIGINT/SIGTERM or 'quit' on stdin, so that 'cell run --config FILE' with simulation.served_twin: true "
        "drives in-process simulated devices over a physical state that outlives the cell process (restarts, "
        "kill -9). Prints one JSON line when ready; 'twin' on stdin answers where every washer is.",
    )
    _common(tw)
    tw.set_defaults(func=cmd_twin)

    ep = ss.add_parser(
        "endpoints",
        help="show what 'serve' would start, without starting it",
        description="Validate the config as a wire-level simulated cell and print the simulator "
        "processes, ports and addresses 'cell sim serve' would use.",
    )
    ep.add_argument("--config", required=True, metavar="FILE", help="cell config (e.g. cells/sim-wire.yaml)")
    ep.add_argument("--json", action="store_true", help="print as one JSON object")
    ep.set_defaults(func=cmd_endpoints)


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", required=True, metavar="FILE", help="cell config (e.g. cells/sim-wire.yaml)")
    p.add_argument("--recipe", default="ka-real", help="recipe name or file (default: ka-real)")
    p.add_argument(
        "--faults",
        metavar="PLAN",
        help="a fault plan (YAML; cell faults kinds): each simulator fires its own rows (sim serve, sim lot)",
    )
    p.add_argument("--seed", type=num.seed(), help="twin seed (default from the config)")
    p.add_argument(
        "--hopper", type=num.positive_int(), help="washers in the hopper (default from the config)"
    )
    p.add_argument(
        "--time-scale",
        type=num.time_scale(),
        help="simulator time scale: 1 real time, 0 fastest (default: config)",
    )
    p.add_argument(
        "--log-dir", default="out/logs/sim-wire", help="one log per simulator (default: out/logs/sim-wire)"
    )


def _check_faults(args: argparse.Namespace) -> None:
    if args.faults:
        from sim_adapters.fault_plan import FaultPlanError
        from sim_adapters.wire_faults import load_wire_plan

        try:  # a bad plan is one line and exit 2 before any simulator starts
            load_wire_plan(args.faults)
        except FaultPlanError as exc:
            raise InputError(exc.where, exc.message) from None


# ------------------------------------------------------------------------------------------------- serve


def cmd_serve(args: argparse.Namespace) -> int:
    from adapters.errors import DeviceError
    from cell.config import load_config
    from cell.logs import configure_logging
    from cell.recipe import load_recipe
    from cell.sim.wire_cell import WireSim, WireSimError, serve_forever

    _check_faults(args)
    cfg, cfg_path = load_config(args.config)
    recipe = load_recipe(args.recipe)
    configure_logging()  # to stderr: stdout carries the JSON lines only
    sim = WireSim(
        cfg,
        cfg_path,
        recipe,
        seed=args.seed,
        hopper_parts=args.hopper,
        time_scale=args.time_scale,
        log_dir=args.log_dir,
        faults=args.faults,
    )
    try:
        serve_forever(sim, status_out=Path(args.status_out) if args.status_out else None)
    except WireSimError as exc:
        raise DeviceError("sim", str(exc)) from None
    return 0


# ------------------------------------------------------------------------------------------------- twin


def cmd_twin(args: argparse.Namespace) -> int:

    from cell import assemble
    from cell.config import load_config
    from cell.logs import configure_logging
    from cell.plan import plan_for_cell
    from cell.recipe import load_recipe
    from sim_adapters.twin import Twin, serve_twin
    from sim_adapters.twin_link import TwinLinkError, refuse_existing, stop_twin

    if args.faults:
        raise InputError(
            "--faults", "sim twin starts no device simulator: give the plan to sim serve or sim lot"
        )
    cfg, cfg_path = load_config(args.config)
    recipe = load_recipe(args.recipe)
    configure_logging()
    path = cfg.simulation.twin_socket
    try:
        refuse_existing(path)  # before the twin is built: nothing this run did not create is touched
    except TwinLinkError as exc:
        raise InputError("simulation.twin_socket", str(exc)) from None
    calibration = assemble.load_calibration(cfg, cfg_path)
    plan = plan_for_cell(recipe, cfg, calibration)
    twin = Twin(assemble.twin_config(cfg, plan, calibration, seed=args.seed, hopper_parts=args.hopper))
    try:
        server = serve_twin(twin, path)
    except TwinLinkError as exc:
        raise InputError("simulation.twin_socket", str(exc)) from None
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())

    def status() -> dict[str, Any]:
        return {
            **twin.conservation(),
            "pallet_number": twin.pallet_number,
            "pallet": {",".join(map(str, k)): v for k, v in twin.pallet_contents().items()},
        }

    def console() -> None:  # end of stdin is not 'quit': a twin served in the background keeps serving
        for line in sys.stdin:
            word = line.strip()
            if word == "quit":
                stop.set()
                return
            if word == "twin":
                print(json.dumps(status()), flush=True)

    print(json.dumps({"twin_socket": path, "ready": True}), flush=True)
    threading.Thread(target=console, name="twin-console", daemon=True).start()
    try:
        stop.wait()  # set by SIGTERM/SIGINT or 'quit' on the console
    finally:
        print(json.dumps({"stopped": True, **status()}), flush=True)
        stop_twin(server, path)
    return 0


# --------------------------------------------------------------------------------------------- endpoints


def cmd_endpoints(args: argparse.Namespace) -> int:
    from cell.config import load_config
    from cell.sim.wire_cell import check_wire_config, describe

    cfg, cfg_path = load_config(args.config)
    check_wire_config(cfg, cfg_path)
    d = describe(cfg, cfg_path)
    if args.json:
        print(json.dumps(d))
        return 0
    print(f"config {d['config']}   twin socket {d['twin_socket']}")
    for c in d["children"]:
        print(f"  {c['name']:<18} {c['module']:<26} knobs: {c['knobs']:<5} {' '.join(c['args'])}")
    if d["missing_addresses"]:
        print(
            f"  not on any interface here: {', '.join(d['missing_addresses'])} "
            "(cell sim lot as root makes a private network namespace)"
        )
    return 0


# --------------------------------------------------------------------------------------------------- lot


def _parse_injections(specs: list[str]) -> list[tuple[str, str]]:
    out = []
    for spec in specs:
        device, sep, payload = spec.partition("=")
        device = device.strip()
        if not sep or device not in DEVICES or not payload.strip():
            raise InputError(
                "--inject", f"{spec!r}: expected DEVICE=PAYLOAD with DEVICE one of {', '.join(DEVICES)}"
            )
        if device in ("feeder", "robot"):
            try:
                if not isinstance(json.loads(payload), dict):
                    raise ValueError("not an object")
            except ValueError as exc:
                raise InputError(
                    "--inject", f"{spec!r}: the {device} knob must be a JSON object ({exc})"
                ) from None
        out.append((device, payload.strip()))
    return out


def cmd_lot(args: argparse.Namespace) -> int:
    from cell.config import load_config
    from cell.recipe import load_recipe
    from cell.sim.wire_cell import check_wire_config, serve_cameras_here

    if not 1 <= args.lots <= 100:
        raise InputError("--lots", f"{args.lots}: must be within 1..100")
    if args.timeout_s <= 0:
        raise InputError("--timeout-s", f"{args.timeout_s}: must be > 0")
    injections = _parse_injections(args.inject)
    _check_faults(args)
    cfg, cfg_path = load_config(args.config)
    load_recipe(args.recipe)  # a bad recipe is reported here, not by a child process
    check_wire_config(cfg, cfg_path)
    code = serve_cameras_here(cfg, _lot_argv(args, cfg_path))
    if code is not None:
        return code
    return _run_lot(args, cfg_path, injections)


def _lot_argv(args: argparse.Namespace, cfg_path: Path) -> list[str]:
    """The same ``cell sim lot`` command, paths made absolute (it runs again inside the namespace)."""
    argv = [
        sys.executable,
        "-m",
        "cell",
        "sim",
        "lot",
        "--config",
        str(Path(cfg_path).resolve()),
        "--recipe",
        args.recipe,
        "--parts",
        str(args.parts),
        "--db",
        str(Path(args.db).resolve()),
        "--timeout-s",
        str(args.timeout_s),
        "--log-dir",
        str(Path(args.log_dir).resolve()),
    ]
    for flag, value in (
        ("--lot", args.lot),
        ("--lots", args.lots),
        ("--seed", args.seed),
        ("--hopper", args.hopper),
        ("--time-scale", args.time_scale),
        ("--faults", str(Path(args.faults).resolve()) if args.faults else None),
    ):
        if value is not None:
            argv += [flag, str(value)]
    for spec in args.inject:
        argv += ["--inject", spec]
    if args.json:
        argv.append("--json")
    return argv


class _ServeProcess:
    """``cell sim serve`` as a child: its JSON lines and its console."""

    def __init__(self, argv: list[str]) -> None:
        from cell.sim.wire_cell import PARENT_ENV

        self.proc = subprocess.Popen(
            argv,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
            bufsize=1,
            env={**os.environ, PARENT_ENV: str(os.getpid())},
        )
        self._lines: queue.Queue[dict | None] = queue.Queue()
        threading.Thread(target=self._read, name="serve-stdout", daemon=True).start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            with contextlib.suppress(json.JSONDecodeError):
                msg = json.loads(line)
                if isinstance(msg, dict):
                    self._lines.put(msg)
        self._lines.put(None)

    def next_line(self, timeout_s: float) -> dict | None:
        try:
            return self._lines.get(timeout=timeout_s)
        except queue.Empty:
            return None

    def ask(self, line: str, timeout_s: float = 10.0) -> dict | None:
        if self.proc.poll() is not None:
            return None
        assert self.proc.stdin is not None
        try:
            self.proc.stdin.write(line + "\n")
            self.proc.stdin.flush()
        except OSError:
            return None
        return self.next_line(timeout_s)

    def stop(self, timeout_s: float = 30.0) -> dict | None:
        """``quit`` on the console (SIGTERM, then SIGKILL, if it does not listen); the final status line."""
        final = None
        if self.proc.poll() is None:
            with contextlib.suppress(OSError):
                assert self.proc.stdin is not None
                self.proc.stdin.write("quit\n")
                self.proc.stdin.flush()
            deadline = time.monotonic() + timeout_s
            while final is None and time.monotonic() < deadline:
                msg = self.next_line(max(0.01, deadline - time.monotonic()))
                if msg is None and self.proc.poll() is not None:
                    break
                if msg and msg.get("stopped"):
                    final = msg
            try:
                self.proc.wait(max(1.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                self.proc.send_signal(signal.SIGTERM)
                try:
                    self.proc.wait(10)
                except subprocess.TimeoutExpired:
                    self.proc.kill()
                    self.proc.wait()
        while final is None:
            msg = self.next_line(1.0)
            if msg is None:
                break
            if msg.get("stopped"):
                final = msg
        with contextlib.suppress(OSError):
            if self.proc.stdin is not None:
                self.proc.stdin.close()
        return final


def _run_lot(args: argparse.Namespace, cfg_path: Path, injections: list[tuple[str, str]]) -> int:
    from adapters.errors import DeviceError

    log_dir = Path(args.log_dir)
    log_dir.mkdir(parents=True, exist_ok=True)
    lot = args.lot or time.strftime("SIMWIRE-%Y%m%d-%H%M%S")
    py = [sys.executable, "-m", "cell.sim.wire_cell", "exec", "cell"]
    serve_argv = [
        *py,
        "sim",
        "serve",
        "--config",
        str(cfg_path),
        "--recipe",
        args.recipe,
        "--log-dir",
        str(log_dir),
    ]
    for flag, value in (
        ("--seed", args.seed),
        ("--hopper", args.hopper),
        ("--time-scale", args.time_scale),
        ("--faults", args.faults),
    ):
        if value is not None:
            serve_argv += [flag, str(value)]
    serve = _ServeProcess(serve_argv)
    outcome: dict[str, Any] = {"lot": lot, "db": str(args.db), "logs": str(log_dir)}
    run_proc = None
    try:
        ready = serve.next_line(120.0)
        if not ready or not ready.get("ready"):
            code = serve.proc.poll()
            if code == 2:
                raise InputError(str(cfg_path), "cell sim serve refused the config (see the message above)")
            raise DeviceError("sim", f"cell sim serve did not become ready (exit code {code})")
        outcome["endpoints"] = ready
        for device, payload in injections:
            reply = serve.ask(f"{device} {payload}")
            if not reply or reply.get("ok") is False:
                raise InputError(
                    "--inject", f"{device}={payload}: {reply.get('error') if reply else 'no reply'}"
                )
            outcome.setdefault("injected", []).append({"device": device, "payload": payload})
        lots = [lot] if args.lots == 1 else [f"{lot}-{k}" for k in range(1, args.lots + 1)]
        outcome["runs"] = []
        for k, lot_id in enumerate(lots, start=1):
            if not getattr(args, "quiet", False):
                print(
                    f"sim lot: lot {lot_id} ({k}/{len(lots)}), {args.parts} parts",
                    file=sys.stderr,
                    flush=True,
                )
            run_proc, run = _run_one_lot(py, args, cfg_path, lot_id, log_dir)
            outcome["runs"].append(run)
            if run["exit_code"] != 0:
                break
        last = outcome["runs"][-1]
        outcome.update(
            exit_code=max(r["exit_code"] for r in outcome["runs"]),
            run_exit_code=last["run_exit_code"],
            run_pid=last["run_pid"],
            timed_out=any(r["timed_out"] for r in outcome["runs"]),
            run=last["run"],
        )
        twin = serve.ask("twin")
        outcome["twin_before_stop"] = twin
    finally:
        if run_proc is not None and run_proc.poll() is None:
            run_proc.kill()
            run_proc.wait()
        final = serve.stop()
        outcome["serve"] = {"pid": serve.proc.pid, "exit_code": serve.proc.returncode, "final": final}
    outcome["twin"] = (final or {}).get("twin") or outcome.get("twin_before_stop")
    if args.json:
        print(json.dumps(outcome))
    else:
        _print_outcome(outcome)
    return int(outcome["exit_code"])


def _run_one_lot(py: list[str], args, cfg_path: Path, lot: str, log_dir: Path):
    """``cell run`` of one lot against the served simulators; its process and outcome."""
    from cell.config import load_config
    from cell.logs import lot_log_path
    from cell.sim.wire_cell import PARENT_ENV

    run_argv = [
        *py,
        "run",
        "--config",
        str(cfg_path),
        "--recipe",
        args.recipe,
        "--parts",
        str(args.parts),
        "--db",
        str(args.db),
        "--lot",
        lot,
        *(["--quiet"] if getattr(args, "quiet", False) else []),  # else its progress line goes to our stderr
        "--json",
        "--log",
        str(lot_log_path(load_config(cfg_path)[0].name, lot, log_dir)),
    ]
    run_proc = subprocess.Popen(
        run_argv, stdout=subprocess.PIPE, text=True, env={**os.environ, PARENT_ENV: str(os.getpid())}
    )
    timed_out = False
    try:
        out, _ = run_proc.communicate(timeout=args.timeout_s)
    except subprocess.TimeoutExpired:
        timed_out = True
        run_proc.send_signal(signal.SIGINT)
        try:
            out, _ = run_proc.communicate(timeout=15)
        except subprocess.TimeoutExpired:
            run_proc.kill()
            out, _ = run_proc.communicate()
    rc = 1 if timed_out else run_proc.returncode
    return run_proc, {
        "lot": lot,
        "exit_code": rc,
        "run_exit_code": run_proc.returncode,
        "run_pid": run_proc.pid,
        "timed_out": timed_out,
        "run": _last_json(out),
    }


def _last_json(text: str | None) -> dict | None:
    for line in reversed((text or "").strip().splitlines()):
        with contextlib.suppress(json.JSONDecodeError):
            msg = json.loads(line)
            if isinstance(msg, dict):
                return msg
    return None


def _print_outcome(o: dict[str, Any]) -> None:
    run, twin = o.get("run") or {}, o.get("twin") or {}
    print(
        f"lot {o['lot']}: exit {o['exit_code']}{' (timed out)' if o.get('timed_out') else ''}, "
        f"end state {run.get('end_state', '?')}"
    )
    print(
        f"  traced: parts {run.get('parts', '?')}  good {run.get('good', '?')}  reject {run.get('reject', '?')}  "
        f"lost {run.get('lost', '?')}   db {o['db']}"
    )
    if twin:
        places = "  ".join(
            f"{k} {twin.get(k, 0)}"
            for k in ("hopper", "surface", "gripper", "pallet", "reject_bin", "purged", "floor")
        )
        print(
            f"  twin: {places}   conservation {'ok' if twin.get('ok') else 'VIOLATED'}   "
            f"pallets exchanged {twin.get('pallets_done', 0)}"
        )
    for code in run.get("alarm_codes") or []:
        print(f"  alarm {code.get('code')}: {code.get('count')}x")
    print(f"  logs {o['logs']}")
