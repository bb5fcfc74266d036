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


def studio_dirs(tmp_path: Path) -> dict:
    """A recipes folder (copies of ka-20 and ka-real) and the sample images of ka-21 (the lab washer's real
    images with their labels, linked, never copied): the HMI's ``recipes_dir`` and ``samples_dir``."""
    import shutil

    from real_data import REAL

    from cell.recipe import RECIPES_DIR

    recipes, samples = tmp_path / "recipes", tmp_path / "samples" / "ka-21"
    recipes.mkdir()
    samples.mkdir(parents=True)
    for name in ("ka-20", "ka-real"):
        shutil.copy(RECIPES_DIR / f"{name}.yaml", recipes)
    for kind in ("feeder", "closeup"):
        (samples / kind).symlink_to(REAL / kind)
        shutil.copy(Path(__file__).parent / "fixtures" / "real" / f"{kind}_labels.csv", samples)
    return {"recipes_dir": str(recipes), "samples_dir": str(samples.parent)}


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
