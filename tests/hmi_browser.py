"""Headless Chromium driven by selenium (Debian's chromium and chromium-driver) for the web HMI: start it at a
touch panel's 1024x768, log in, wait for what the page shows, type into a field; the folders of the Recipes area.
Used by the browser test and by ``scripts/make_docs_images.py --hmi`` / ``--studio`` (the README's screenshots)."""

from __future__ import annotations

import shutil
import time
from pathlib import Path

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
DRIVER = shutil.which("chromedriver") or "/usr/bin/chromedriver"
#: the flags that run headless here without touching the network or a shared profile
FLAGS = (
    "--headless=new",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--disable-dev-shm-usage",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
)
#: the operator panel the screens are made for
PANEL_PX = (1024, 768)


def available() -> bool:
    return Path(CHROMIUM).exists() and Path(DRIVER).exists()


def chromium(profile_dir: Path, size_px: tuple[int, int] = PANEL_PX):
    """A headless Chromium whose viewport is exactly ``size_px`` (CSS px, device scale 1)."""
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for arg in (*FLAGS, f"--window-size={size_px[0]},{size_px[1]}", f"--user-data-dir={profile_dir}"):
        opts.add_argument(arg)
    driver = webdriver.Chrome(service=Service(executable_path=DRIVER), options=opts)
    driver.set_page_load_timeout(30)
    # the window's size is not the viewport's in every Chromium: set the viewport itself
    driver.execute_cdp_cmd(
        "Emulation.setDeviceMetricsOverride",
        {"width": size_px[0], "height": size_px[1], "deviceScaleFactor": 1, "mobile": False},
    )
    return driver


def wait(driver, predicate, timeout_s: float = 20.0, what: str = "condition"):
    """Poll ``predicate()`` until it is true; its value. An element replaced by a live update meanwhile only
    means: try again."""
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        try:
            value = predicate()
            if value:
                return value
        except Exception:  # noqa: BLE001 - the element is being replaced by a live update
            pass
        time.sleep(0.05)
    raise AssertionError(f"{what} not seen on the page in {timeout_s} s")


def login(driver, base: str, user: str, password: str) -> None:
    from selenium.webdriver.common.by import By

    driver.get(base + "login")
    driver.find_element(By.NAME, "user").send_keys(user)
    driver.find_element(By.NAME, "password").send_keys(password)
    driver.find_element(By.ID, "login").click()
    wait(driver, lambda: driver.find_elements(By.ID, "state"), what="the overview after login")


def state_on_page(driver) -> str:
    from selenium.webdriver.common.by import By

    return driver.find_element(By.ID, "state").text


def type_into(driver, name: str, text: str) -> None:
    """Replace the text of the input named ``name``, as typed (each key an input event)."""
    el = driver.find_element("name", name)
    el.clear()
    el.send_keys(text)


def studio_draft_dirs(tmp_path: Path) -> dict:
    """A recipes folder (copies of ka-20 and ka-real) and an empty sample folder, where the Recipes area keeps
    what is uploaded, rendered and labelled: the HMI's ``recipes_dir`` and ``samples_dir``."""
    import shutil

    from cell.recipe import RECIPES_DIR

    recipes, samples = tmp_path / "recipes", tmp_path / "samples"
    recipes.mkdir()
    samples.mkdir()
    for name in ("ka-20", "ka-real"):
        shutil.copy(RECIPES_DIR / f"{name}.yaml", recipes)
    return {"recipes_dir": str(recipes), "samples_dir": str(samples)}


def new_part_images(tmp_path: Path) -> tuple[Path, Path, object]:
    """What the engineer brings to the HMI for a new washer (the lab washer's geometry, rendered by the
    simulator as the cell's cameras would take it): a close-up at the inspection camera's 29.5 px/mm, and a
    feeder image of 8 washers at the feeder camera's 3.2 px/mm, with its truth."""
    import numpy as np

    from cell.assemble import washer_geometry
    from cell.recipe import load_recipe
    from sim_adapters.render import Lighting, random_feeder_scene, render_closeup
    from vision.imageio import write_image_atomic

    geometry = washer_geometry(load_recipe("ka-real").geometry)
    closeup, _ = render_closeup(geometry, px_per_mm=29.5, rng=np.random.default_rng(3), size_rc=(700, 900))
    feeder, truth = random_feeder_scene(
        7, 8, geometry, px_per_mm=3.2, lighting=Lighting.backlit(), size_rc=(768, 1024)
    )
    return (
        write_image_atomic(tmp_path / "upload" / "part-closeup.png", closeup),
        write_image_atomic(tmp_path / "upload" / "feeder-8.png", feeder),
        truth,
    )


def washers_on_page(driver) -> list[tuple[str, float, float, bool]]:
    """(label, x, y, pickable) of each washer drawn on a feeder image's page."""
    return [
        (next(k for k in classes if k.startswith("label-")).removeprefix("label-"), float(c.get_attribute("cx")),
         float(c.get_attribute("cy")), "unpickable" not in classes)
        for c in driver.find_elements("css selector", "circle.washer")
        for classes in [c.get_attribute("class").split()]
    ]  # fmt: skip


def label_as_seen(driver, truth, upto: int | None = None) -> None:
    """On a feeder image's page: each washer (the first ``upto``) labelled by a click with the brush of the
    rendered washer nearest it (what the engineer sees on the part)."""
    for k, (_label, x, y, _pickable) in enumerate(washers_on_page(driver)[:upto]):
        w = min(truth.washers, key=lambda w: (w.pose.x_px - x) ** 2 + (w.pose.y_px - y) ** 2)  # noqa: B023
        brush = "correct" if w.pose.correct else "incorrect"
        driver.find_element("id", f"brush-{brush}").click()
        driver.find_element("id", f"washer-{k}").click()
        wait(driver, lambda: washers_on_page(driver)[k][0] == brush, what=f"washer {k} labelled {brush}")  # noqa: B023
