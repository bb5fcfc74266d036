"""Two controllers for one cell, run by tests/test_one_controller.py and by hand for the 20-trial count.

    python tests/two_controllers_scenario.py inproc|wire WORKDIR TRIALS [PARTS [complete|stop]]

Each trial, with a twin and a DB of its own, starts lot A<k> with ``cell run`` and, once A has placed a washer,
a second ``cell run`` for the same cell on the same DB (in turn: a new lot with --reset, --resume A<k> --reset, a
new lot) and an offline ``cell lot pallet``. Both must be refused (exit 4, one line naming A's pid) while A goes
on; A must complete (``stop``: A is stopped by SIGTERM once both were refused, a quick trial for the suite), its
lot must not be closed by anyone else, and the twin must equal the trace washer by washer
(``tests.test_restart.assert_twin_equals_db``). ``inproc``: in-process devices over a twin served by ``cell sim
twin``; ``wire``: cells/sim-wire.yaml, the real adapters against the device simulators (``cell.sim.wire_cell.WireSim``,
what ``cell sim serve`` runs) in a private network namespace (root). Prints one JSON object: the trials, how many
were refused and how many taken over.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from cell.logs import configure_logging, lot_log_path  # noqa: E402
from cell.trace import TraceDB  # noqa: E402
from tests.test_restart import assert_twin_equals_db, parts_done  # noqa: E402

CELL = [sys.executable, "-m", "cell"]
SECOND = (("--lot", "B{k}", "--reset"), ("--resume", "A{k}", "--reset"), ("--lot", "B{k}"))


def _config(mode: str, work: Path) -> Path:
    if mode == "inproc":
        data = yaml.safe_load((REPO / "cells" / "sim.yaml").read_text())
        data["name"] = "served"
        data["simulation"].update(served_twin=True, hopper_parts=2000)
    else:
        data = yaml.safe_load((REPO / "cells" / "sim-wire.yaml").read_text())
        data["simulation"].update(time_scale=0.0, hopper_parts=2000)
    data["simulation"]["twin_socket"] = str(work / "twin.sock")
    path = work / f"{mode}.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


#: How lot A ends once the second controller was refused: ``complete`` (it runs its parts) or ``stop`` (SIGTERM: the
#: Stop path finishes the washer in hand and closes the lot as stopped; a quick trial for the test suite).
ENDS = {"complete": ("complete", 0), "stop": ("stopped", 128 + signal.SIGTERM)}


def _trial(k: int, cfg: Path, db: Path, twin, parts: int, extra: tuple[str, ...], end: str) -> dict:
    lot = f"A{k}"
    log = lot_log_path(
        yaml.safe_load(cfg.read_text())["name"], lot, db.parent / "logs"
    )  # the run logs beside its DB, not in the checkout
    run = [*CELL, "run", "--config", str(cfg), "--db", str(db), "--quiet", "--log", str(log)]
    a = subprocess.Popen(
        [*run, "--lot", lot, "--parts", str(parts), *extra],
        cwd=REPO,
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    t0 = time.monotonic()
    before = parts_done(db)
    deadline = time.monotonic() + 120
    while parts_done(db) <= before and a.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    t_first_part = time.monotonic() - t0
    second = [s.format(k=k) for s in SECOND[k % len(SECOND)]]
    commands = {
        "run": [
            *CELL,
            "run",
            "--config",
            str(cfg),
            "--db",
            str(db),
            "--quiet",
            "--parts",
            "3",
            *second,
            *extra,
        ],
        "pallet": [*CELL, "lot", "pallet", "--config", str(cfg), "--db", str(db)],
    }
    started = {
        name: subprocess.Popen(
            argv,
            cwd=REPO,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for name, argv in commands.items()
    }  # both at once, while A runs
    runs = {}
    for name, proc in started.items():
        _, err = proc.communicate(timeout=120)
        lines = err.strip().splitlines()
        runs[name] = {
            "argv": commands[name][3:],
            "exit_code": proc.returncode,
            "stderr_lines": len(lines),
            "names_holder": bool(lines) and f"pid {a.pid} " in lines[0],
            "a_running": a.poll() is None,  # the second ended while A still ran
            "stderr": lines[:3],
        }
    t_refused = time.monotonic() - t0
    if end == "stop" and a.poll() is None:
        a.send_signal(signal.SIGTERM)
    out, err = a.communicate(timeout=300)
    t_a_done = time.monotonic() - t0
    with TraceDB(db, readonly=True) as trace:
        lots = {x.lot_id: x.end_state for x in trace.lots()}
        closed = [x.code for x in trace.alarms(lot) if x.code in ("LOT_CLOSED_AT_RESTART", "LOT_CLOSED")]
    twin_ok, why = True, ""
    try:
        assert_twin_equals_db(twin, db)
    except AssertionError as exc:
        twin_ok, why = False, str(exc)[:300]
    contest = all(r["a_running"] for r in runs.values())
    refused = all(
        r["exit_code"] == 4 and r["stderr_lines"] == 1 and r["names_holder"] and r["a_running"]
        for r in runs.values()
    )
    return {
        "trial": k,
        "a_pid": a.pid,
        "a_exit_code": a.returncode,
        "seconds": {
            "first_part": round(t_first_part, 1),
            "refused": round(t_refused, 1),
            "a_done": round(t_a_done, 1),
        },
        "a_end_state": lots.get(lot),
        "second_lot_in_db": f"B{k}" in lots,
        "a_closed_by_another": closed,
        "second": runs,
        "twin_equals_db": twin_ok,
        "twin_why": why,
        "refused": refused,
        "ended_as_it_should": (lots.get(lot), a.returncode) == ENDS[end],
        # A ended by itself (a device fault) before a second command reached the lock: no contest to judge
        "a_ended_first": not contest,
        "taken_over": contest
        and (not refused or f"B{k}" in lots or bool(closed) or (lots.get(lot), a.returncode) != ENDS[end]),
        "a_stderr": err.strip().splitlines()[-3:] if a.returncode else [],
    }


def _twin_inproc(cfg: Path, work: Path):
    from sim_adapters.twin_link import connect_twin

    proc = subprocess.Popen(
        [*CELL, "sim", "twin", "--config", str(cfg)],
        cwd=REPO,
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
    )
    ready = json.loads(proc.stdout.readline())
    assert ready["ready"], ready
    return proc, connect_twin(str(work / "twin.sock"))


def main(argv: list[str]) -> int:
    mode, work, trials = argv[0], Path(argv[1]).resolve(), int(argv[2])
    parts = int(argv[3]) if len(argv) > 3 else (25 if mode == "inproc" else 10)
    end = argv[4] if len(argv) > 4 else "complete"
    if mode == "wire":
        from cell.sim.wire_cell import in_private_netns, reexec_in_private_netns, setup_private_loopback

        if not in_private_netns():
            return reexec_in_private_netns([sys.executable, __file__, *argv])
        setup_private_loopback(["127.0.0.2"])
    work.mkdir(parents=True, exist_ok=True)
    configure_logging(work / "scenario.jsonl")  # stdout carries the one JSON object
    t0 = time.monotonic()
    results = []
    for k in range(1, trials + 1):  # a twin and a DB of its own: a trial cannot spoil the next
        tdir = work / f"trial-{k}"
        tdir.mkdir(parents=True, exist_ok=True)
        cfg, db = _config(mode, tdir), tdir / "cell.db"
        if mode == "inproc":
            proc, twin = _twin_inproc(cfg, tdir)
            try:
                results.append(_trial(k, cfg, db, twin, parts, ("--time-scale", "0.05"), end))
            finally:
                proc.stdin.write("quit\n")
                proc.stdin.flush()
                proc.wait(10)
        else:
            from cell.config import load_config
            from cell.recipe import load_recipe
            from cell.sim.wire_cell import WireSim

            wcfg, wpath = load_config(cfg)
            with WireSim(wcfg, wpath, load_recipe("ka-real"), log_dir=tdir / "logs") as sim:
                results.append(_trial(k, cfg, db, sim.twin, parts, (), end))
    print(
        json.dumps(
            {
                "mode": mode,
                "trials": len(results),
                "refused": sum(r["refused"] for r in results),
                "takeovers": sum(r["taken_over"] for r in results),
                "a_ended_first": sum(r["a_ended_first"] for r in results),
                "ended_as_they_should": sum(r["ended_as_it_should"] for r in results),
                "end": end,
                "twin_equals_db": sum(r["twin_equals_db"] for r in results),
                "seconds": round(time.monotonic() - t0, 1),
                "results": results,
            }
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
