"""Vision benchmark (``cell bench vision``): timings of the three hot paths on one core.

* ``model``: the orientation model the cell deploys (``cell.bench.model``: obtained as ``cell run`` obtains
  it, trained through ``cell.training`` for a simulated cell, or the ``--model`` file): its prediction of a
  120-washer frame per frame and per washer, against scikit-learn's own ``predict_proba``. Target <= 1 ms.
* ``identify_classify_ms``: ``vision.identify`` + that model's ``OrientationModel.predict`` on a rendered
  frame of the cell's feeder camera (120 of the recipe's washers, or 10 % fewer in turn until they fit). Target <= 6 ms median.
* ``inspect_ms``: ``vision.teeth.inspect_closeup`` on a 1360x1024 synthetic close-up. Target <= 5 ms.
  ``inspect_vs_floor``: its thread CPU against that of its bare OpenCV steps (:func:`inspect_floor`), the two
  run in turns in the same loop. Target <= 2x.
* ``polar_ms`` vs ``polar_reference_ms``: one ``vision.polar.unwrap`` (``cv2.remap``) against the per-ray
  Python loop the prototype used (0.91 s per washer there), same 720 x 128 grid. Target speed-up >= 100.

OpenCV runs with one thread (``cv2.setNumThreads(1)``, restored afterwards) and BLAS is limited to one thread
with threadpoolctl when it is installed. Numbers are medians and 95th percentiles in ms; on a shared machine
they are noisy, so they are printed, never asserted.
"""

from __future__ import annotations

import contextlib
import json
import os
import platform
import statistics
import time
from collections.abc import Callable
from typing import Any

import cv2
import numpy as np

from vision.stages import Stages

# The close-up camera of the lab cell: about 36 px/mm (the feeder frame is the cell's own: cell.bench.model).
CLOSEUP_PX_PER_MM = 36.0
#: Targets of issue 9 (one core): a 1024x768 frame with 120 washers, and one close-up.
TARGET_IDENTIFY_CLASSIFY_MS = 6.0
TARGET_INSPECT_MS = 5.0
#: inspect against its bare OpenCV steps (``inspect_floor``), thread CPU of the two run in turns
TARGET_INSPECT_VS_FLOOR = 2.0


def _timings_ms(fn: Callable[[], Any], repeats: int, warmup: int = 2) -> dict[str, float]:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1000.0)
    times.sort()
    p95 = times[min(len(times) - 1, int(round(0.95 * (len(times) - 1))))]
    return {"median": round(statistics.median(times), 3), "p95": round(p95, 3), "n": len(times)}


@contextlib.contextmanager
def _one_core():
    old = cv2.getNumThreads()
    cv2.setNumThreads(1)
    limiter: Any = contextlib.nullcontext()
    try:
        from threadpoolctl import threadpool_limits

        limiter = threadpool_limits(limits=1)
    except ImportError:
        pass
    try:
        with limiter:
            yield
    finally:
        cv2.setNumThreads(old)


def _cpu() -> str:
    name = platform.processor() or platform.machine()
    with contextlib.suppress(OSError), open("/proc/cpuinfo", encoding="utf-8") as fh:
        for line in fh:
            if line.startswith("model name"):
                name = line.split(":", 1)[1].strip()
                break
    return f"{name} ({os.cpu_count()} logical CPUs)"


def _versions() -> dict[str, str]:
    import sklearn

    return {
        "python": platform.python_version(),
        "numpy": np.__version__,
        "opencv": cv2.__version__,
        "scikit-learn": sklearn.__version__,
    }


def _bench_identify(repeats: int, deployed, cell_frame) -> dict[str, Any]:
    from vision.identify import identify

    # the deployed model on the cell's own frame: what the cell runs per feeder image
    model, frame = deployed.model, cell_frame.image
    ip = model.identify_params or deployed.plan.feeder_identify()
    ident = cell_frame.identification

    def run() -> None:
        found = identify(frame, ip)
        model.predict(frame, found)

    stages_i, stages_c = Stages(), Stages()
    for _ in range(repeats):
        model.predict(frame, identify(frame, ip, stages=stages_i), stages=stages_c)
    return {
        "timing": _timings_ms(run, repeats),
        "identify": _timings_ms(lambda: identify(frame, ip), repeats),
        "classify": _timings_ms(lambda: model.predict(frame, ident), repeats),
        "stages_ms": {**stages_i.mean_ms(), **stages_c.mean_ms()},
        "n_washers": len(ident.washers),
        "classifier": model.classifier,
    }


def _bench_inspect(repeats: int, seed: int) -> dict[str, Any]:
    from sim_adapters.render import render_closeup
    from sim_adapters.washer_model import WasherGeometry
    from vision.teeth import InspectParams, inspect_closeup

    geometry = WasherGeometry.kartridge(16.4)
    image, _ = render_closeup(
        geometry, px_per_mm=CLOSEUP_PX_PER_MM, rotation_deg=13.0, rng=np.random.default_rng(seed)
    )
    params = InspectParams(px_per_mm=CLOSEUP_PX_PER_MM)
    result = inspect_closeup(image, params)
    stages = Stages()
    for _ in range(repeats):
        inspect_closeup(image, params, stages=stages)
    floor = inspect_floor(image, params, result)
    # inspect and its floor in turns, each run's thread CPU: the ratio of two neighbours in time is what a
    # shared machine's load moves least
    cpu = _cpu_pairs_ms(lambda: inspect_closeup(image, params), floor, max(repeats, 50))
    return {
        "timing": _timings_ms(lambda: inspect_closeup(image, params), repeats),
        "cpu": cpu["a"],
        "floor_cpu": cpu["b"],
        "vs_floor": round(cpu["a"]["median"] / cpu["b"]["median"], 2),
        "stages_ms": stages.mean_ms(),
        "image": f"{image.shape[1]}x{image.shape[0]}",
        "tooth_count": result.tooth_count,
        "center_xy_px": result.center_xy_px,
        "radius_px": result.radius_px,
    }


def inspect_floor(image: np.ndarray, params, result) -> Callable[[], Any]:
    """The bare OpenCV steps of ``inspect_closeup`` on ``image``, as one call: what the close-up check costs
    with no Python around its image operations. Where inspect found the washer (``result``) fixes the
    sizes; the sampling maps are made before (geometry, not image work). The steps, in inspect's order:

    * segment: the subsampled copy, its Otsu threshold and its connected components with statistics;
    * centre: the coarse polar image the hole fit reads (240 rays, 2 px steps, 1.25 x the washer's half size);
    * polar: the fine polar image (``params.polar``);
    * threshold: Otsu of the polar image, the angular closing and opening of the ring cut, the histogram of
      the teeth band and, for each of its two cuts, the 3 x 5 closing, the flood fill from the outside and
      the angular closing and opening;
    * teeth: the connected components of each of the two cuts of the teeth band.
    """
    from vision.polar import PolarParams, sample_maps

    s = params.downscale
    half = result.radius_px  # the coarse rays reach past the tips, as inspect's do (1.25 x the half size)
    coarse = PolarParams(n_angles=240, n_pixels=int(np.ceil(half * 1.25 / 2.0)), l_ignored_frac=0.0)
    cmx, cmy = sample_maps(result.center_xy_px, half * 1.25, coarse)
    fmx, fmy = sample_maps(result.center_xy_px, result.radius_px, params.polar)
    line = cv2.getStructuringElement(cv2.MORPH_RECT, (1, 3))
    rect = cv2.getStructuringElement(cv2.MORPH_RECT, (5, 3))
    band_from = result.j_last + 1

    def steps() -> None:
        small = np.ascontiguousarray(image[s // 2 :: s, s // 2 :: s])
        _, binary = cv2.threshold(small, 0, 255, cv2.THRESH_BINARY_INV + cv2.THRESH_OTSU)
        cv2.connectedComponentsWithStats(binary, connectivity=8)
        cv2.remap(image, cmx, cmy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        pol = cv2.remap(image, fmx, fmy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        t, ring = cv2.threshold(pol, 0, 1, cv2.THRESH_BINARY_INV + cv2.THRESH_OTSU)
        cv2.morphologyEx(cv2.morphologyEx(ring, cv2.MORPH_CLOSE, line), cv2.MORPH_OPEN, line)
        band = np.ascontiguousarray(pol[:, band_from:])
        cv2.calcHist([band], [0], None, [256], [0, 256])
        for cut in (t, t + 8):
            _, b = cv2.threshold(band, cut, 1, cv2.THRESH_BINARY_INV)
            closed = cv2.morphologyEx(b, cv2.MORPH_CLOSE, rect)
            mask = np.zeros((closed.shape[0] + 2, closed.shape[1] + 2), np.uint8)
            cv2.floodFill(closed, mask, (closed.shape[1] - 1, 0), 2, flags=4)
            b = cv2.morphologyEx(cv2.morphologyEx(b, cv2.MORPH_CLOSE, line), cv2.MORPH_OPEN, line)
            cv2.connectedComponentsWithStats(b, connectivity=8)

    return steps


def _cpu_pairs_ms(a: Callable[[], Any], b: Callable[[], Any], repeats: int, warmup: int = 3) -> dict:
    """Thread CPU (ms) of ``a`` and ``b`` run in turns ``repeats`` times: median, 95th percentile, least."""
    for _ in range(warmup):
        a()
        b()
    ta, tb = [], []
    for _ in range(repeats):
        t0 = time.thread_time()
        a()
        t1 = time.thread_time()
        b()
        t2 = time.thread_time()
        ta.append((t1 - t0) * 1000.0)
        tb.append((t2 - t1) * 1000.0)

    def summary(times: list[float]) -> dict[str, float]:
        times = sorted(times)
        p95 = times[min(len(times) - 1, int(round(0.95 * (len(times) - 1))))]
        return {
            "median": round(statistics.median(times), 3),
            "p95": round(p95, 3),
            "min": round(times[0], 3),
            "n": len(times),
        }

    return {"a": summary(ta), "b": summary(tb)}


def _bench_polar(repeats: int, seed: int, center_xy: tuple[float, float], radius_px: float) -> dict[str, Any]:
    from sim_adapters.render import render_closeup
    from sim_adapters.washer_model import WasherGeometry
    from vision.polar import PolarParams, unwrap, unwrap_per_ray_reference

    image, _ = render_closeup(
        WasherGeometry.kartridge(16.4),
        px_per_mm=CLOSEUP_PX_PER_MM,
        rotation_deg=13.0,
        rng=np.random.default_rng(seed),
    )
    params = PolarParams(n_angles=720, n_pixels=128, l_ignored_frac=0.6)
    fast = _timings_ms(lambda: unwrap(image, center_xy, radius_px, params), max(repeats, 20))
    # The reference loop takes ~0.1 s a call here; a few runs give a stable median.
    slow = _timings_ms(lambda: unwrap_per_ray_reference(image, center_xy, radius_px, params), 3, warmup=0)
    return {"fast": fast, "reference": slow, "grid": f"{params.n_angles}x{params.n_pixels}"}


def run_vision_bench(
    repeats: int = 50,
    json_out: bool = False,
    seed: int = 0,
    *,
    config: str = "sim",
    recipe: str = "ka-real",
    model_path: str | None = None,
) -> dict:
    """Run the benchmarks on one core and print the result (one JSON object with ``json_out``): the model cell
    ``config`` deploys for ``recipe``, or the file ``model_path``."""
    from cell.bench.model import bench_model, cell_frame, deployed_model, format_model_bench

    deployed = deployed_model(config, recipe, model_path)  # trained (not timed) or loaded as the cell does
    frame = cell_frame(deployed, seed)
    with _one_core():
        model = bench_model(deployed, frame, repeats)
        ident = _bench_identify(repeats, deployed, frame)
        insp = _bench_inspect(repeats, seed)
        polar = _bench_polar(repeats, seed, insp["center_xy_px"], insp["radius_px"])
    speedup = polar["reference"]["median"] / max(polar["fast"]["median"], 1e-6)
    result = {
        "model": model,
        "identify_classify_ms": ident["timing"],
        "identify_ms": ident["identify"],
        "classify_ms": ident["classify"],
        "inspect_ms": insp["timing"],
        "inspect_cpu_ms": insp["cpu"],
        "inspect_floor_cpu_ms": insp["floor_cpu"],
        "inspect_vs_floor": insp["vs_floor"],
        "polar_ms": polar["fast"],
        "polar_reference_ms": polar["reference"],
        "polar_speedup": round(speedup, 1),
        "identify_classify_stages_ms": ident["stages_ms"],
        "inspect_stages_ms": insp["stages_ms"],
        "n_washers": ident["n_washers"],
        "classifier": ident["classifier"],
        "closeup": {"image": insp["image"], "tooth_count": insp["tooth_count"], "polar_grid": polar["grid"]},
        "targets": {
            "model_predict_ms": model["budget_ms"],
            "identify_classify_ms": TARGET_IDENTIFY_CLASSIFY_MS,
            "inspect_ms": TARGET_INSPECT_MS,
            "inspect_vs_floor": TARGET_INSPECT_VS_FLOOR,
            "polar_speedup": 100.0,
        },
        "cpu": _cpu(),
        "threads": {"opencv": 1, "blas": "1 (threadpoolctl)" if _has_threadpoolctl() else "not limited"},
        "versions": _versions(),
    }
    if json_out:
        print(json.dumps(result))
    else:
        print(f"vision bench on one core ({result['cpu']})")
        print("\n".join(format_model_bench(model)))
        for key, target in (
            ("identify_classify_ms", TARGET_IDENTIFY_CLASSIFY_MS),
            ("inspect_ms", TARGET_INSPECT_MS),
            ("polar_ms", None),
        ):
            t = result[key]
            tgt = f"  (target <= {target:g} ms)" if target else ""
            print(f"  {key:22s} median {t['median']:8.3f}  p95 {t['p95']:8.3f}{tgt}")
        ic, fc = result["inspect_cpu_ms"], result["inspect_floor_cpu_ms"]
        print(
            f"  {'inspect CPU vs floor':22s} median {ic['median']:8.3f}  against its bare OpenCV steps "
            f"{fc['median']:.3f} ms CPU (in turns, {ic['n']} each): {result['inspect_vs_floor']:.2f}x "
            f"(target <= {TARGET_INSPECT_VS_FLOOR:g}x)"
        )
        print(f"  {'  of which identify':22s} median {ident['identify']['median']:8.3f}")
        print(
            f"  {'  of which classify':22s} median {ident['classify']['median']:8.3f}  ({ident['classifier']})"
        )
        for title, key in (
            ("identify+classify", "identify_classify_stages_ms"),
            ("inspect", "inspect_stages_ms"),
        ):
            st = result[key]
            print(f"  stage profile, {title} (mean ms per frame, sum {sum(st.values()):.2f}):")
            print("    " + "  ".join(f"{k} {v:.2f}" for k, v in st.items()))
        print(f"  {'polar_reference_ms':22s} median {polar['reference']['median']:8.1f}")
        print(
            f"  polar speed-up {speedup:.0f}x (target >= 100), {ident['n_washers']} washers in the feeder frame"
        )
        if model["comparison"]:
            print("  the deployed model's classifier comparison (from its training):")
            print("\n".join("    " + line for line in model["comparison"].splitlines()))
    return result


def _has_threadpoolctl() -> bool:
    try:
        import threadpoolctl  # noqa: F401
    except ImportError:
        return False
    return True


if __name__ == "__main__":  # pragma: no cover
    run_vision_bench()
