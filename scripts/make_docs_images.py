"""Make the annotated pictures of the README from synthetic, seeded images (never from camera images).

What it draws, with the same code the cell runs:

* ``docs/feeder-identify.png``: a rendered feeder scene as the simulated cell's feeder camera sees it
  (``cells/sim.yaml`` calibration, recipe ``ka-real``), annotated by ``vision.overlay.draw_identification``
  with the washers found by ``vision.identify`` and their orientation from a classifier trained on other
  rendered scenes (``cell.model_store.train_synthetic``, as the simulated cell does at start-up);
* ``docs/closeup-inspect.png``: a rendered close-up of one washer with three tooth defects, inspected by
  ``vision.teeth.inspect_closeup`` against the recipe and annotated by
  ``vision.overlay_inspection.draw_inspection``;
* with ``--qualify-screenshot``: ``docs/recipe-qualify.png``, headless Chromium's screenshot of the
  ``cell recipe qualify --html`` page of recipe ``ka-real`` on the real images in ``../shared/data/real``
  with the labels in ``tests/fixtures/real`` (the only picture made from camera images; needs both);
* with ``--hmi``: ``docs/hmi-{overview,pallet,cameras,lot}.png``, the web HMI at a touch panel's 1024x768 in
  headless Chromium (selenium), on a simulated lot whose pallet of 12 has filled and waits for the operator:
  the overview with the active PALLET_FULL alarm, the full pallet, the cameras, the lot report;
* with ``--studio``: ``docs/studio-{list,rule,measured,rendered,label,refused,approved,lot}.png``, the
  engineer's Recipes area at 1024x768 walking a new size ``ka-21`` from ``ka-20`` to production on images the
  simulator renders of the lab washer: the list, a broken rule at its field as typed, the geometry measured on
  an uploaded close-up, feeder images rendered from it, an uploaded one labelled by clicks, the approval
  refused after a failed qualification, the approved version, and the operator's lot of it.

Each mode writes only its own files, and a picture whose pixels did not change is not rewritten (the feeder
and close-up pictures are the same on every run: seeded renders, seeded training).

Usage (from the repository root)::

    .venv/bin/python scripts/make_docs_images.py [--out-dir docs] [--seed 7] [--train-images 8]
        [--raw-dir DIR]
    .venv/bin/python scripts/make_docs_images.py --hmi        # the HMI screenshots (about 40 s)
    .venv/bin/python scripts/make_docs_images.py --studio     # the Recipes area's screenshots (about 90 s)

``--raw-dir`` also writes the un-annotated rendered images there (for trying ``cell vision identify`` and
``cell vision inspect`` by hand). PNGs are written atomically (temp name + rename).

The vision runs on the rendered frames as they are. Only the *pictures* are smoothed (3x3 Gaussian) and
their grey levels rounded to steps of 4 before the annotations are drawn, because sensor noise does not
compress and each PNG should stay under ~300 KB. The close-up is rendered at the rig's scale
(``inspection_px_per_mm`` of the config) on a 900x760 frame instead of the camera's 1360x1024, for the same
reason. Takes about 10 s on one core (most of it training the classifier).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from cell import assemble
from cell.config import load_config
from cell.model_store import train_synthetic
from cell.plan import compile_plan, plan_for_cell
from cell.recipe import load_recipe
from sim_adapters.render import Lighting, ToothDefect, random_feeder_scene, render_closeup
from vision.identify import identify
from vision.overlay import draw_identification
from vision.overlay_inspection import draw_inspection
from vision.teeth import inspect_closeup

REPO = Path(__file__).resolve().parents[1]


def _parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description="Annotated README pictures from synthetic images.")
    p.add_argument("--out-dir", type=Path, default=REPO / "docs", help="where the PNGs go (default: docs/)")
    p.add_argument("--recipe", default="ka-real", help="recipe name or file (default: ka-real)")
    p.add_argument("--config", default="sim", help="cell config giving the feeder calibration (default: sim)")
    p.add_argument("--seed", type=int, default=7, help="seed of the rendered scenes (default: 7)")
    p.add_argument("--washers", type=int, default=40, help="washers on the feeder scene (default: 40)")
    p.add_argument("--train-images", type=int, default=8, help="rendered scenes to train on (default: 8)")
    p.add_argument("--raw-dir", type=Path, help="also write the un-annotated rendered images here")
    p.add_argument(
        "--qualify-screenshot",
        action="store_true",
        help="only make docs/recipe-qualify.png (real images and chromium needed)",
    )
    p.add_argument(
        "--hmi",
        action="store_true",
        help="only make the HMI screenshots docs/hmi-*.png (chromium and chromium-driver needed)",
    )
    p.add_argument(
        "--studio",
        action="store_true",
        help="only make the Recipes area's screenshots docs/studio-*.png (real images, chromium needed)",
    )
    args = p.parse_args(argv)
    if not 2 <= args.train_images <= 200:
        p.error(f"--train-images {args.train_images}: must be 2..200")
    if args.washers < 4:
        p.error(f"--washers {args.washers}: must be >= 4 (the scene has a touching pair and a cut one)")
    return args


CLOSEUP_SIZE_RC = (760, 900)


def write_png(path: Path, image: np.ndarray) -> Path:
    """Write ``image`` as a maximally compressed PNG, atomically (temp file in the same folder + rename);
    an existing picture with the same pixels is left as it is."""
    ok, buf = cv2.imencode(".png", image, [cv2.IMWRITE_PNG_COMPRESSION, 9])
    if not ok:
        raise RuntimeError(f"{path}: cannot encode the image as PNG")
    if path.is_file():
        old = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        new = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
        if old is not None and old.shape == new.shape and np.array_equal(old, new):
            print(f"unchanged {path}")
            return path
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".png", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(buf.tobytes())
        os.chmod(tmp, 0o644)  # mkstemp makes 0600; a picture is for everyone to read
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    print(f"wrote {path}  ({path.stat().st_size / 1024:.0f} KB)")
    return path


def for_display(image: np.ndarray) -> np.ndarray:
    """A copy of a Mono8 frame that compresses well as PNG: 3x3 Gaussian, grey levels in steps of 4."""
    smooth = cv2.GaussianBlur(image, (3, 3), 0)
    return (smooth // 4) * 4


def _orientation_vs_truth(ident, orient, truth) -> tuple[int, int]:
    """(right, classified): washers given a label other than unknown, and how many of those match the
    rendered truth (nearest rendered centre within one washer radius)."""
    centres = np.array([[t.pose.x_px, t.pose.y_px] for t in truth.washers])
    right = classified = 0
    for w, o in zip(ident.washers, orient, strict=True):
        if o.label not in ("correct", "incorrect"):
            continue
        d = np.hypot(*(centres - (w.x_px, w.y_px)).T)
        k = int(np.argmin(d))
        if d[k] > w.radius_px:
            continue  # a touching pair's blob: no single rendered washer under it
        classified += 1
        right += (o.label == "correct") == truth.washers[k].pose.correct
    return right, classified


def feeder_scene(plan, calibration, *, seed: int, n_washers: int):
    """(raw frame, truth) of the pictured feeder scene (``--raw-dir``'s ``feeder-scene.png``)."""
    geometry = assemble.washer_geometry(plan.geometry)
    w, h = calibration.image_size
    return random_feeder_scene(
        seed * 1000 + 999, n_washers, geometry, px_per_mm=calibration.px_per_mm, lighting=Lighting.backlit(),
        size_rc=(h, w), n_touching_pairs=1, n_border_cut=2, debris=4,
    )  # fmt: skip


def feeder_picture(plan, calibration, *, seed: int, n_washers: int, train_images: int):
    """(raw frame, annotated BGR picture, summary dict) of one rendered feeder scene."""
    # The training scenes use seeds seed*100003 + k (k < train_images); the pictured scene uses seed*1000 + 999,
    # so the classifier has never seen it.
    model = train_synthetic(plan, calibration, train_images, seed)
    image, truth = feeder_scene(plan, calibration, seed=seed, n_washers=n_washers)
    ident = identify(image, plan.feeder_identify())
    orient = model.predict(image, ident)
    labels = [o.label for o in orient]
    right, classified = _orientation_vs_truth(ident, orient, truth)
    summary = {
        "rendered": n_washers,
        "found": len(ident.washers),
        "pickable": sum(x.pickable for x in ident.washers),
        "correct": labels.count("correct"),
        "incorrect": labels.count("incorrect"),
        "unknown": labels.count("unknown"),
        "orientation_right": f"{right}/{classified}",
        "classifier": model.classifier,
    }
    return image, draw_identification(for_display(image), ident, orient), summary


def closeup_picture(recipe, px_per_mm: float, *, seed: int):
    """(raw close-up, annotated BGR picture, summary dict) of one rendered washer with three tooth defects."""
    plan = compile_plan(
        recipe, feeder_px_per_mm=None, principal_point_xy_px=None, inspection_px_per_mm=px_per_mm
    )
    geometry = assemble.washer_geometry(plan.geometry)
    notches = geometry.notch_positions_deg
    toothed = [a for a in geometry.positions_deg() if not any(abs(a - n) < 1e-6 for n in notches)]
    # default amounts of the renderer: clearly outside the recipe's tolerances
    defects = (
        ToothDefect(toothed[1], "missing"),
        ToothDefect(toothed[7], "bent"),
        ToothDefect(toothed[11], "short"),
    )
    image, _truth = render_closeup(
        geometry,
        defects=defects,
        px_per_mm=px_per_mm,
        rotation_deg=23.0,
        rng=np.random.default_rng(seed),
        size_rc=CLOSEUP_SIZE_RC,
    )
    result = inspect_closeup(image, plan.inspect, plan.nominal)
    summary = {
        "rendered_defects": [d.kind for d in defects],
        "teeth": result.tooth_count,
        "verdict": result.verdict,
        "defects": [d.kind for d in result.defects],
    }
    return image, draw_inspection(for_display(image), result), summary


REAL = REPO.parent / "shared" / "data" / "real"
CHROMIUM_FLAGS = (
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
    "--disable-component-update", "--disable-sync", "--no-first-run",
)  # fmt: skip


def qualify_screenshot(out: Path, window: tuple[int, int] = (1000, 820)) -> Path:
    """The qualification page of ka-real on the real images, as headless Chromium shows it."""
    import shutil
    import subprocess

    from cell.cli import main as cell_main

    chromium = shutil.which("chromium")
    if chromium is None or not REAL.is_dir():
        raise SystemExit(f"needs chromium on PATH and the real images in {REAL}")
    labels = REPO / "tests" / "fixtures" / "real"
    with tempfile.TemporaryDirectory() as tmp:
        page = Path(tmp) / "qualify.html"
        argv = [
            "recipe", "qualify", "ka-real", "--feeder", str(REAL / "feeder"),
            "--labels", str(labels / "feeder_labels.csv"), "--closeup", str(REAL / "closeup"),
            "--closeup-labels", str(labels / "closeup_labels.csv"), "--html", str(page),
        ]  # fmt: skip
        if cell_main(argv) != 0:
            raise SystemExit("the real images did not qualify: no screenshot")
        shot = Path(tmp) / "shot.png"
        subprocess.run(
            [chromium, *CHROMIUM_FLAGS, f"--user-data-dir={Path(tmp) / 'profile'}",
             f"--window-size={window[0]},{window[1]}", f"--screenshot={shot}", page.as_uri()],
            check=True, capture_output=True, timeout=120,
        )  # fmt: skip
        return write_png(out, cv2.imread(str(shot)))


HMI_PAGES = ("overview", "pallet", "cameras", "lot")


def hmi_screenshots(out_dir: Path) -> list[Path]:
    """The HMI's pages at 1024x768 on a simulated lot waiting for its first pallet exchange (PALLET_FULL)."""
    # the browser tests' helpers: the served simulated cell and the headless Chromium at the panel's size
    sys.path.insert(0, str(REPO / "tests"))
    from hmi_browser import available, chromium, login, wait
    from served_cell import served_cell

    from cell.logs import configure_logging
    from cell.recipe import derive_recipe
    from cell.servers import Listen

    if not available():
        raise SystemExit("needs chromium and chromium-driver (sh scripts/install-system-deps.sh)")
    configure_logging(level="warning")  # the lot's own log lines are not what this prints
    recipe = derive_recipe(load_recipe("ka-real"), ["pallet.rows=3", "pallet.cols=4"])
    nobody = {"simulation": {"operator": False}}  # the pallet waits for the operator at the HMI
    with (
        tempfile.TemporaryDirectory() as tmp,
        served_cell(
            Path(tmp), Listen(hmi="127.0.0.1:0"), time_scale=0.02, sections=nobody, recipe=recipe
        ) as cell,
    ):
        driver = chromium(Path(tmp) / "profile")
        try:
            base = cell.urls["hmi"]
            login(driver, base, "operator", "operator")
            cell.wait_for(lambda: cell.controller.active_alarm == "PALLET_FULL", 120, "the full pallet")
            shots = {}
            for page in HMI_PAGES:
                driver.get(base + ("" if page == "overview" else page))
                wait(driver, lambda: "PALLET_FULL" in driver.find_element("id", "alarm-badge").text)
                if page == "cameras":
                    wait(driver, lambda: driver.execute_script(
                        "return [...document.images].every(i => i.complete && i.naturalWidth > 0)"
                    ))  # fmt: skip
                time.sleep(0.5)  # the first live push has been drawn
                shots[page] = driver.get_screenshot_as_png()
        finally:
            driver.quit()
    return [
        write_png(out_dir / f"hmi-{page}.png", cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR))
        for page, png in shots.items()
    ]


#: The steps of the engineer's path the Recipes area's screenshots show (``docs/studio-STEP.png``), and the
#: operator's lot of the new recipe.
STUDIO_STEPS = ("list", "rule", "measured", "rendered", "label", "refused", "approved", "lot")


def studio_screenshots(out_dir: Path) -> list[Path]:
    """The engineer's path through the Recipes area, one screenshot per step (the browser test walks it too):
    ka-21 from ka-20, measured from an uploaded close-up, feeder images rendered and one uploaded and labelled
    by clicks, a model trained, qualified, approved; then, on the same served cell, the operator's lot of ka-21
    ordered on the Lot page."""
    sys.path.insert(0, str(REPO / "tests"))
    from hmi_browser import (
        available,
        chromium,
        label_as_seen,
        login,
        new_part_images,
        studio_draft_dirs,
        type_into,
        wait,
        washers_on_page,
    )
    from served_service import served_service

    from cell.core.packml import State
    from cell.logs import configure_logging
    from cell.servers import Listen

    if not available():
        raise SystemExit("needs chromium and chromium-driver (sh scripts/install-system-deps.sh)")
    configure_logging(level="warning")
    shots: dict[str, bytes] = {}
    with tempfile.TemporaryDirectory() as tmp:
        hmi = studio_draft_dirs(Path(tmp))
        closeup_png, feeder_png, truth = new_part_images(Path(tmp))
        quick = {"model": {"train_synthetic_images": 6}, "orders": {"require_approved": True}}
        d = chromium(Path(tmp) / "profile")
        flash = lambda: d.find_element("id", "flash").text  # noqa: E731

        def click(el_id: str, then: str, timeout_s: float = 30.0) -> None:
            d.find_element("id", el_id).click()
            wait(d, lambda: then in flash(), timeout_s, then)

        def show(el_id: str) -> None:
            d.execute_script(f"document.getElementById('{el_id}').scrollIntoView()")

        try:
            with served_service(Path(tmp), Listen(hmi="127.0.0.1:0"), sections={"hmi": hmi} | quick) as (
                cell,
                service,
            ):
                base = cell.urls["hmi"]
                login(d, base, "engineer", "engineer")
                d.get(base + "recipes")
                type_into(d, "name", "ka-21")
                shots["list"] = d.get_screenshot_as_png()
                click("new-recipe", "created ka-21")
                type_into(d, "geometry.od_mm", "21.5")
                wait(
                    d,
                    lambda: (
                        d.find_element(
                            "css selector", '.field-error[data-for="geometry.tooth_length_mm"]'
                        ).text
                    ),
                )
                show("group-geometry")
                shots["rule"] = d.get_screenshot_as_png()
                d.get(base + "recipes/ka-21")
                d.find_element("id", "upload-closeup-file").send_keys(str(closeup_png))
                type_into(d, "px_per_mm", "29.5")
                click("upload-closeup", "uploaded part-closeup.png")
                type_into(d, "px_per_mm", "29.5")
                click("measure", "review it, then save")
                show("measure-section")
                shots["measured"] = d.get_screenshot_as_png()
                click("save", "saved ka-21 v2")
                type_into(d, "feeder_images", "4")
                click("render", "rendered rendered-1.png", 60)
                show("feeder-section")
                shots["rendered"] = d.get_screenshot_as_png()
                d.find_element("id", "upload-feeder-file").send_keys(str(feeder_png))
                click("upload-feeder", "click each washer to label it")
                label_as_seen(d, truth, upto=5)
                shots["label"] = d.get_screenshot_as_png()
                label_as_seen(d, truth)
                d.find_element("id", "back-to-recipe").click()
                wait(d, lambda: d.find_elements("id", "train-labelled"))
                click("train-labelled", "trained on the labelled images", 180)
                click("save", "saved ka-21 v3")
                d.get(base + "recipes/ka-21/feeder/rendered-1.png")
                k, (was, *_rest) = next((k, c) for k, c in enumerate(washers_on_page(d)) if c[3])
                d.find_element("id", "brush-not-a-washer").click()
                d.find_element("id", f"washer-{k}").click()
                wait(d, lambda: washers_on_page(d)[k][0] == "not-a-washer")
                d.get(base + "recipes/ka-21")
                click("qualify", "does NOT qualify", 60)
                click("approve", "refused")
                shots["refused"] = d.get_screenshot_as_png()
                d.get(base + "recipes/ka-21/feeder/rendered-1.png")
                d.find_element("id", f"brush-{was}").click()
                d.find_element("id", f"washer-{k}").click()
                wait(d, lambda: washers_on_page(d)[k][0] == was)
                d.get(base + "recipes/ka-21")
                click("qualify", "qualifies", 60)
                click("approve", "approved ka-21 v3")
                shots["approved"] = d.get_screenshot_as_png()
                d.find_element("id", "logout").click()
                # the same cell, not restarted: the operator orders a lot of ka-21 on the Lot page
                login(d, base, "operator", "operator")
                d.get(base + "lot")
                d.find_element("id", "order-lot").send_keys("LOT-KA21")
                d.find_element("id", "order-quantity").clear()
                d.find_element("id", "order-quantity").send_keys("3")
                click("order-start", "order 1 queued: lot LOT-KA21")
                d.get(base)
                wait(d, lambda: d.find_element("id", "cmd-reset").is_enabled(), what="reset")
                click("cmd-reset", "Reset: done")
                cell.wait_for(lambda: service.lots_done == ["LOT-KA21"], 120, "the lot of ka-21")
                cell.wait_state(State.IDLE)
                d.get(base + "lot")
                # the report drawn with its stylesheet (the header's background is the sheet's)
                styled = "return getComputedStyle(document.querySelector('header')).backgroundColor"
                wait(d, lambda: "LOT-KA21" in d.find_element("tag name", "body").text)
                wait(
                    d, lambda: d.execute_script(styled) not in ("", "rgba(0, 0, 0, 0)"), what="the stylesheet"
                )
                shots["lot"] = d.get_screenshot_as_png()
        finally:
            d.quit()
    return [
        write_png(
            out_dir / f"studio-{step}.png", cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
        )
        for step, png in shots.items()
    ]


def main(argv: list[str] | None = None) -> int:
    args = _parse_args(argv)
    t0 = time.perf_counter()
    if args.studio:
        studio_screenshots(args.out_dir)
        print(f"done in {time.perf_counter() - t0:.1f} s")
        return 0
    if args.qualify_screenshot:
        qualify_screenshot(args.out_dir / "recipe-qualify.png")
        return 0
    if args.hmi:
        hmi_screenshots(args.out_dir)
        print(f"done in {time.perf_counter() - t0:.1f} s")
        return 0
    recipe = load_recipe(args.recipe)
    cfg, cfg_path = load_config(args.config)
    calibration = assemble.load_calibration(cfg, cfg_path)
    plan = plan_for_cell(recipe, cfg, calibration)
    if plan.inspection_px_per_mm is None:
        raise SystemExit(f"{args.config}: calibration.inspection_px_per_mm is not set (the close-up's scale)")

    raw_feeder, feeder, feeder_summary = feeder_picture(
        plan, calibration, seed=args.seed, n_washers=args.washers, train_images=args.train_images
    )
    raw_closeup, closeup, closeup_summary = closeup_picture(recipe, plan.inspection_px_per_mm, seed=args.seed)

    print(f"feeder scene: {feeder_summary}")
    print(f"close-up: {closeup_summary}")
    write_png(args.out_dir / "feeder-identify.png", feeder)
    write_png(args.out_dir / "closeup-inspect.png", closeup)
    if args.raw_dir is not None:
        write_png(args.raw_dir / "feeder-scene.png", raw_feeder)
        write_png(args.raw_dir / "closeup.png", raw_closeup)
    print(f"done in {time.perf_counter() - t0:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
