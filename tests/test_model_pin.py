"""A cell loads only the model file its config pins, and the model checks only the recipe sections the
vision reads: a robot speed change needs no retraining, a geometry change does."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest
import yaml

from cell.config import CELLS_DIR, load_config
from cell.errors import ConfigError
from cell.model_store import obtain_model
from cell.recipe import derive_recipe, load_recipe
from vision.calibration import Calibration
from vision.errors import ModelMismatchError
from vision.features import FeatureParams
from vision.orientation import OrientationModel, make_classifier


def _model(recipe) -> OrientationModel:
    """A small fitted pipeline: the pin and digest checks do not depend on how good it is."""
    rng = np.random.default_rng(0)
    X = rng.random((40, 8))
    y = (X[:, 0] > 0.5).astype(int)
    return OrientationModel(
        make_classifier("LogisticRegression").fit(X, y),
        "LogisticRegression",
        FeatureParams(),
        recipe_digest=recipe.vision_digest,
    )


def _config(tmp_path, model_section: dict):
    data = yaml.safe_load((CELLS_DIR / "sim.yaml").read_text())
    data["model"] = model_section
    path = tmp_path / "cell.yaml"
    path.write_text(yaml.safe_dump(data))
    return load_config(path)


def test_vision_digest_covers_only_what_the_vision_reads():
    base = load_recipe("ka-real")
    assert derive_recipe(base, ["robot.speed_pct=80"]).vision_digest == base.vision_digest
    assert derive_recipe(base, ["feeder.flip.reps=3"]).vision_digest == base.vision_digest
    assert derive_recipe(base, ["vision.orientation.model=m.model"]).vision_digest == base.vision_digest
    assert (
        derive_recipe(base, ["robot.speed_pct=80"]).digest != base.digest
    )  # the trace still tells them apart
    for change in (
        "geometry.od_mm=20.5",
        "vision.orientation.min_confidence=0.9",
        "vision.feeder.fill_min=0.25",
    ):
        assert derive_recipe(base, [change]).vision_digest != base.vision_digest, change


@pytest.mark.slow  # two models trained and a session opened with each: about 2.5 s
def test_cell_loads_only_the_pinned_model(tmp_path):
    recipe = load_recipe("ka-real")
    path = _model(recipe).save(tmp_path / "ka-real.model")
    sha = hashlib.sha256(path.read_bytes()).hexdigest()
    cal = Calibration.synthetic(image_size=(1024, 768), px_per_mm=3.2, feeder_frame_pose=(0, 0, 0, 0, 0, 0))

    cfg, cfg_path = _config(tmp_path, {"file": path.name})
    with pytest.raises(ConfigError, match=r"model\.sha256.*not set"):
        obtain_model(cfg, cfg_path, recipe, cal)

    cfg, cfg_path = _config(tmp_path, {"file": path.name, "sha256": sha})
    model, version = obtain_model(cfg, cfg_path, recipe, cal)
    assert model.classifier == "LogisticRegression" and version.startswith("ka-real:")
    # A faster robot: same vision, same model.
    assert obtain_model(cfg, cfg_path, derive_recipe(recipe, ["robot.speed_pct=90"]), cal)[0].classifier
    with pytest.raises(ModelMismatchError, match="recipe_digest"):
        obtain_model(cfg, cfg_path, derive_recipe(recipe, ["geometry.od_mm=20.5"]), cal)

    _model(derive_recipe(recipe, ["geometry.od_mm=20.5"])).save(path)  # another model in its place
    with pytest.raises(ModelMismatchError, match="pinned"):
        obtain_model(cfg, cfg_path, recipe, cal)


def test_pin_is_validated(tmp_path):
    with pytest.raises(ConfigError, match=r"model\.sha256"):
        _config(tmp_path, {"file": "m.model", "sha256": "not-hex"})
    with pytest.raises(ConfigError, match="give 'file' too"):
        _config(tmp_path, {"train_synthetic_images": 4, "sha256": "0" * 64})


def test_a_cache_entry_is_trained_by_one_process_at_a_time(tmp_path):
    """Two cells that need the same simulated model train it once: the second waits for the first's lock (an
    OS lock on the entry, which separate opens contend for even within one process)."""
    import threading
    import time

    from cell.model_store import _training_lock

    entry = tmp_path / "ka-20-x.model"
    held = threading.Event()
    spans: dict[str, tuple[float, float]] = {}

    def first():
        with _training_lock(entry):
            held.set()
            t0 = time.monotonic()
            time.sleep(0.3)
            spans["first"] = (t0, time.monotonic())

    def second():
        held.wait(5)
        with _training_lock(entry):
            spans["second"] = (time.monotonic(), time.monotonic())

    threads = [threading.Thread(target=first), threading.Thread(target=second)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(10)
    assert spans["second"][0] >= spans["first"][1]  # in only after the first let go
    assert (tmp_path / "ka-20-x.model.lock").is_file()
