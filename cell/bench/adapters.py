"""Adapter round-trip benchmarks: each real adapter against its wire-level simulator, at time scale 0, so the
numbers are the cost of the protocol, the transport and the driver, not of a modelled motion.

=============================  ==========================================================================
``feeder_command_ms``          one Anyfeed command (``x=5``: echo + four tokens) over a pty, simulator in its
                               own process (``sim_adapters.anyfeed_sim.bench_roundtrip``)
``robot_command_ms``           one V+ query (``get_pose``) over loopback TCP (``vplus_bench.bench_roundtrip``)
``robot_move_break_ms``        ``move_to`` + ``break`` (motion done) over loopback TCP, same run
``robot_vm_command_ms``        ``get_pose`` answered by cellserver.V2 in the V+ interpreter
                               (``vplus_bench.bench_roundtrip(interpreter=True)``)
``robot_vm_move_break_ms``     ``move_to`` + ``break`` through the interpreted program, same run
``camera_trigger_to_frame_ms`` software trigger to frame in Python, 1024x768 Mono8, fake GigE camera process
                               (``gige_sim.bench_roundtrip``)
``io_read_ms``                 ``ModbusCellIO.read_inputs`` against the Modbus TCP simulator
                               (``modbus_sim.bench_roundtrip``)
=============================  ==========================================================================

Each entry is ``{"median": ms, "p95": ms, "n": samples}`` (plus ``"skipped": reason`` when the benchmark
cannot run here, e.g. without Aravis). The fake camera listens on UDP 3956 of its IP, which any other fake
camera on the machine would share; as root the camera benchmark therefore runs in a private network
namespace of its own (``unshare -n``), elsewhere on 127.0.0.1.

Timings on a loaded machine are noisy: compare medians of repeated runs, never assert on them in tests.
"""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Callable
from typing import Any

KEYS = (
    "feeder_command_ms",
    "robot_command_ms",
    "robot_move_break_ms",
    "robot_vm_command_ms",
    "robot_vm_move_break_ms",
    "camera_trigger_to_frame_ms",
    "io_read_ms",
)


def _entry(median: float, p95: float, n: int, **extra: Any) -> dict[str, Any]:
    return {"median": round(float(median), 3), "p95": round(float(p95), 3), "n": int(n), **extra}


def bench_feeder(n: int = 200) -> dict[str, Any]:
    from sim_adapters.anyfeed_sim import bench_roundtrip

    r = bench_roundtrip(n)
    return _entry(r["median_ms"], r["p95_ms"], r["n"], transport=r["transport"], command=r["command"])


def bench_robot(n: int = 200, *, interpreter: bool = False) -> tuple[dict[str, Any], dict[str, Any]]:
    from sim_adapters.vplus_bench import bench_roundtrip

    r = bench_roundtrip(n, interpreter=interpreter)
    return (
        _entry(r["get_pose_median_ms"], r["get_pose_p95_ms"], r["n"], command="get_pose"),
        _entry(r["move_break_median_ms"], r["move_break_p95_ms"], r["n"], command="move_to + break"),
    )


def bench_camera(n: int = 100) -> dict[str, Any]:
    """The camera benchmark here, in this network namespace (127.0.0.1)."""
    from adapters.gige import AravisUnavailable, load_aravis

    try:
        load_aravis()
    except AravisUnavailable as exc:
        return {"median": None, "p95": None, "n": 0, "skipped": str(exc)}
    from sim_adapters.gige_sim import bench_roundtrip

    r = bench_roundtrip(n)
    return _entry(
        r["median_ms"],
        r["p95_ms"],
        r["n"],
        width=r["width"],
        height=r["height"],
        pixel_format=r["pixel_format"],
    )


def bench_camera_isolated(n: int = 100) -> dict[str, Any]:
    """The camera benchmark in a private network namespace when that is possible (root), else here."""
    from cell.sim.wire_cell import NETNS_ENV, netns_inode, private_netns_problem

    if private_netns_problem() is not None:
        return {**bench_camera(n), "netns": "host"}
    import os

    env = {**os.environ, NETNS_ENV: str(netns_inode())}
    cmd = ["unshare", "--net", "--", sys.executable, "-m", "cell.bench.adapters", "camera", str(n)]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300, check=False)
    lines = proc.stdout.strip().splitlines()
    if proc.returncode != 0 or not lines:
        return {
            "median": None,
            "p95": None,
            "n": 0,
            "skipped": f"camera benchmark failed: {proc.stderr.strip()[-300:] or proc.returncode}",
        }
    return {**json.loads(lines[-1]), "netns": "private"}


def bench_io(n: int = 500) -> dict[str, Any]:
    from sim_adapters.modbus_sim import bench_roundtrip

    r = bench_roundtrip(n)
    return _entry(r["median_ms"], r["p95_ms"], r["n"])


def _guarded(fn: Callable[[], Any], keys: int = 1) -> Any:
    # one broken benchmark must not hide the others' numbers
    try:
        return fn()
    except Exception as exc:  # noqa: BLE001 - reported in the result
        bad = {"median": None, "p95": None, "n": 0, "skipped": f"{type(exc).__name__}: {exc}"}
        return bad if keys == 1 else tuple(dict(bad) for _ in range(keys))


def run_adapter_bench(json_out: bool = False, *, n: int = 200, out=None) -> dict[str, dict[str, Any]]:
    """Run every adapter round-trip benchmark; returns ``{key: {"median", "p95", "n", ...}}`` (ms) for the
    keys in :data:`KEYS`. ``json_out`` prints the dict as one JSON object on ``out`` (default stdout);
    otherwise a table goes to ``out`` (default stderr, so a caller that prints the returned dict itself keeps
    stdout to one object). Logs go to stderr."""
    from sim_adapters.anyfeed_sim import quiet_logs_if_unconfigured

    quiet_logs_if_unconfigured()
    out = out or (sys.stdout if json_out else sys.stderr)
    result: dict[str, dict[str, Any]] = {}
    result["feeder_command_ms"] = _guarded(lambda: bench_feeder(n))
    result["robot_command_ms"], result["robot_move_break_ms"] = _guarded(lambda: bench_robot(n), keys=2)
    result["robot_vm_command_ms"], result["robot_vm_move_break_ms"] = _guarded(
        lambda: bench_robot(n, interpreter=True), keys=2
    )
    result["camera_trigger_to_frame_ms"] = _guarded(lambda: bench_camera_isolated(max(20, n // 2)))
    result["io_read_ms"] = _guarded(lambda: bench_io(max(n, 200)))
    if json_out:
        out.write(json.dumps(result) + "\n")
    else:
        out.write(format_table(result) + "\n")
    out.flush()
    return result


def format_table(result: dict[str, dict[str, Any]]) -> str:
    rows = [f"{'round trip':<28} {'median ms':>10} {'p95 ms':>10} {'n':>6}"]
    for key in KEYS:
        e = result.get(key) or {}
        if e.get("median") is None:
            rows.append(f"{key:<28} {'-':>10} {'-':>10} {0:>6}   skipped: {e.get('skipped', '?')}")
        else:
            rows.append(f"{key:<28} {e['median']:>10.3f} {e['p95']:>10.3f} {e['n']:>6}")
    return "\n".join(rows)


def _main(argv: list[str]) -> int:
    # ``python -m cell.bench.adapters camera N``: the camera benchmark inside the private namespace
    # bench_camera_isolated made (lo is down in a new namespace: bring it up there, never on the host).
    if len(argv) == 2 and argv[0] == "camera":
        from cell.sim.wire_cell import setup_private_loopback

        setup_private_loopback([])
        print(json.dumps(bench_camera(int(argv[1]))))
        return 0
    run_adapter_bench(json_out="--json" in argv)
    return 0


if __name__ == "__main__":
    sys.exit(_main(sys.argv[1:]))
