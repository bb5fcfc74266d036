"""`cell bench`: benchmarks that print numbers (vision, cell orchestration, device round trips)."""

from __future__ import annotations

import argparse
import json
import sys

from cell.cli import GROUPS
from cell.cli import argtypes as num


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "bench",
        help=GROUPS["bench"],
        description="Measure speed targets and print the numbers (one JSON object with --json).",
    )
    bsub = p.add_subparsers(dest="bench", metavar="WHAT", required=True)

    v = bsub.add_parser(
        "vision",
        help="the deployed model's frame time, identify+classify, inspect, polar unwrap vs the per-ray loop "
        "(one core)",
    )
    v.add_argument(
        "--repeats",
        type=num.positive_int(),
        default=50,
        help="timed repetitions per measurement (default 50)",
    )
    v.add_argument(
        "--config", default="sim", help="the cell whose deployed model is timed: name or file (default: sim)"
    )
    v.add_argument("--recipe", default="ka-real", help="recipe name or file (default: ka-real)")
    v.add_argument("--model", metavar="PATH", help="time this model file instead of the cell's")
    v.add_argument("--json", action="store_true", help="print one JSON object")
    v.set_defaults(func=_vision)

    c = bsub.add_parser(
        "cell", help="orchestration overhead per part and throughput vs the motion-bound limit"
    )
    c.add_argument("--parts", type=num.positive_int(), default=40, help="parts per measured lot (default 40)")
    c.add_argument(
        "--time-scale",
        type=num.time_scale(),
        default=0.2,
        help="simulated device time scale of the throughput run (default 0.2)",
    )
    c.add_argument(
        "--trace-only",
        action="store_true",
        help="only the trace's durability cost per part and the disk's commit floors (seconds, not minutes)",
    )
    c.add_argument("--json", action="store_true", help="print one JSON object")
    c.set_defaults(func=_cell)

    tp = bsub.add_parser(
        "throughput",
        help="one lot with the look-ahead at time scale 1 against the motion-bound limit; the robot's waits",
    )
    tp.add_argument("--parts", type=num.positive_int(), default=20, help="parts in the lot (default 20)")
    tp.add_argument(
        "--time-scale",
        type=num.time_scale(),
        default=1.0,
        help="simulated device time scale (default 1: the cell's own time, host work counted once)",
    )
    tp.add_argument("--json", action="store_true", help="print one JSON object")
    tp.set_defaults(func=_throughput)

    t = bsub.add_parser(
        "trace",
        help="fill a PostgreSQL trace with a plant's history; time the grouped report and the write rate",
    )
    t.add_argument(
        "--url", default=None, help="an empty PostgreSQL DB (default: a throwaway server is started)"
    )
    t.add_argument(
        "--parts", type=num.positive_int(), default=1_000_000, help="parts to fill (default 1000000)"
    )
    t.add_argument(
        "--cells",
        type=num.positive_int(),
        default=10,
        help="cells to spread them over and to write at once (default 10)",
    )
    t.add_argument(
        "--write-parts",
        type=num.positive_int(),
        default=200,
        help="parts each writing cell writes (default 200)",
    )
    t.add_argument("--json", action="store_true", help="print one JSON object")
    t.set_defaults(func=_trace)

    lot = bsub.add_parser(
        "lot", help="a long simulated lot: seconds per 100 parts, first vs last 500, total time"
    )
    lot.add_argument("--parts", type=num.positive_int(), default=5000, help="parts in the lot (default 5000)")
    lot.add_argument("--recipe", default="ka-real", help="recipe name or file (default: ka-real)")
    lot.add_argument(
        "--seed", type=num.seed(), help="seed of the simulated cell (default from cells/sim.yaml)"
    )
    lot.add_argument(
        "--render-process",
        action="store_true",
        help="render the simulated cameras' frames in processes of their own (default: in the cell's "
        "process, as cell run --sim does)",
    )
    lot.add_argument("--json", action="store_true", help="print one JSON object")
    lot.set_defaults(func=_lot)

    sv = bsub.add_parser(
        "serve", help="a soak of cell serve: orders of alternating recipes, lot and changeover times, RSS"
    )
    sv.add_argument("--orders", type=num.positive_int(), default=20, help="orders queued (default 20)")
    sv.add_argument("--parts", type=num.positive_int(), default=200, help="parts per order (default 200)")
    sv.add_argument("--recipes", default="ka-20,ka-26", help="recipes alternating (default ka-20,ka-26)")
    sv.add_argument("--json", action="store_true", help="print one JSON object")
    sv.set_defaults(func=_serve)

    a = bsub.add_parser(
        "adapters", help="feeder command, robot command, camera trigger-to-frame, I/O round trips"
    )
    a.add_argument("--json", action="store_true", help="print one JSON object")
    a.set_defaults(func=_adapters)

    sk = bsub.add_parser(
        "soak", help="a long lot with an HMI live stream and an OPC UA subscription: the cell's RSS curve"
    )
    sk.add_argument("--parts", type=num.positive_int(), default=2000, help="parts in the lot (default 2000)")
    sk.add_argument("--sample-s", type=float, default=5.0, help="seconds between RSS samples (default 5)")
    sk.add_argument(
        "--warmup-pct",
        type=float,
        default=10.0,
        help="the first %% of the parts that are warm-up (default 10)",
    )
    sk.add_argument(
        "--seed", type=num.seed(), help="seed of the simulated cell (default from cells/sim.yaml)"
    )
    sk.add_argument("--json", action="store_true", help="print one JSON object")
    sk.set_defaults(func=_soak)


def _print(result: dict, as_json: bool) -> None:
    if as_json:
        print(json.dumps(result))
    else:
        for key, value in result.items():
            print(f"{key}: {value}")


def _vision(args: argparse.Namespace) -> int:
    from cell.bench.vision import run_vision_bench

    run_vision_bench(
        repeats=args.repeats,
        json_out=args.json,
        config=args.config,
        recipe=args.recipe,
        model_path=args.model,
    )
    return 0


def _cell(args: argparse.Namespace) -> int:
    from cell.bench.cell import run_cell_bench

    def progress(text: str) -> None:  # stderr: stdout carries the result (one JSON object with --json)
        print(f"bench cell: {text}", file=sys.stderr, flush=True)

    _print(
        run_cell_bench(
            parts=args.parts, time_scale=args.time_scale, progress=progress, trace_only=args.trace_only
        ),
        args.json,
    )
    return 0


def _serve(args: argparse.Namespace) -> int:
    from cell.bench.serve import run_serve_bench

    def progress(text: str) -> None:
        print(f"bench serve: {text}", file=sys.stderr, flush=True)

    recipes = tuple(r.strip() for r in args.recipes.split(",") if r.strip())
    _print(
        run_serve_bench(orders=args.orders, parts=args.parts, recipes=recipes, progress=progress), args.json
    )
    return 0


def _throughput(args: argparse.Namespace) -> int:
    from cell.bench.cell import run_throughput_bench

    _print(run_throughput_bench(parts=args.parts, time_scale=args.time_scale), args.json)
    return 0


def _trace(args: argparse.Namespace) -> int:
    from cell.bench.trace import run_trace_bench
    from cell.errors import InputError

    if args.parts < args.cells or args.cells < 1 or args.write_parts < 1:
        raise InputError("--parts/--cells/--write-parts", "need cells >= 1, parts >= cells, write-parts >= 1")
    _print(
        run_trace_bench(args.url, parts=args.parts, cells=args.cells, write_parts=args.write_parts), args.json
    )
    return 0


def _lot(args: argparse.Namespace) -> int:
    from cell.bench.lot import run_lot_bench
    from cell.errors import InputError

    if args.parts < 2:
        raise InputError("--parts", f"{args.parts}: must be >= 2")
    result = run_lot_bench(
        parts=args.parts, recipe_name=args.recipe, seed=args.seed, render_process=args.render_process
    )
    _print(result, args.json)
    return 0 if result["end_state"] == "Complete" and result["twin_equals_db"] else 1


def _adapters(args: argparse.Namespace) -> int:
    from cell.bench.adapters import run_adapter_bench

    _print(run_adapter_bench(json_out=False), args.json)
    return 0


def _soak(args: argparse.Namespace) -> int:
    from cell.bench.soak import run_soak_bench
    from cell.errors import InputError

    if not 0.05 <= args.sample_s <= 600:
        raise InputError("--sample-s", f"{args.sample_s}: must be within 0.05..600")
    if not 0 <= args.warmup_pct < 100:
        raise InputError("--warmup-pct", f"{args.warmup_pct}: must be within 0..<100")
    result = run_soak_bench(
        parts=args.parts,
        sample_s=args.sample_s,
        warmup_pct=args.warmup_pct,
        seed=args.seed,
        progress=lambda text: print(f"bench soak: {text}", file=sys.stderr, flush=True),
    )
    if args.json:
        print(json.dumps(result))
    else:
        print("t_s  parts  rss_mib")
        for t_s, done, rss in result["curve"]:
            print(f"{t_s:7.1f}  {done:5d}  {rss:7.1f}")
        for k, v in result.items():
            if k != "curve":
                print(f"{k}: {v}")
    ok = result["end_state"] == "Complete" and result["opcua"]["session_up_at_end"] is True
    return 0 if ok else 1
