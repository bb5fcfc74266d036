"""The deployed-model bench (cell.bench.model) on a model file: the frame it times holds 120 washers of the
cell's camera, the deployed path is the one the cell takes and gives scikit-learn's bits. Numbers are
printed, never asserted (they are timings)."""

from __future__ import annotations

import numpy as np
import pytest

from cell.bench.model import bench_model, cell_frame, deployed_model, format_model_bench
from sim_adapters.render import random_feeder_scene
from sim_adapters.washer_model import WasherGeometry
from vision.choice import FRAME_WASHERS
from vision.features import FeatureParams
from vision.identify import IdentifyParams
from vision.orientation import (
    ComparisonRow,
    ComparisonTable,
    OrientationModel,
    build_training_set,
    make_classifier,
)


@pytest.fixture(scope="module")
def forest_file(tmp_path_factory):
    # a forest on the features of rendered scenes of the simulated cell's camera (3.2 px/mm, 20 mm washers)
    geometry = WasherGeometry.kartridge(20.0)
    ip = IdentifyParams.from_mm(geometry.od_mm, 3.2, 0.2)
    scenes = [random_feeder_scene(60 + k, 40, geometry, px_per_mm=3.2) for k in range(3)]
    data = build_training_set(
        [im for im, _ in scenes], [t for _, t in scenes], ip, FeatureParams.for_camera((511.5, 383.5))
    )
    row = ComparisonRow(
        "RandomForestClassifier", 50, 50, 0, 0, 1.0, 1.0, 1.0, 1.0, 0.0, 0.1, 1.0, 0.8, 0, 1.0, 0, 0, 1.0, 0.0, 2,
        frame_ms=0.25,
    )  # fmt: skip
    table = ComparisonTable((row,), row.name, 100, 100, 3, 3, "test features", 2)
    pipe = make_classifier("RandomForestClassifier", 0).fit(data.X, data.y)
    model = OrientationModel(pipe, "RandomForestClassifier", data.feature_params, ip, comparison=table)
    return model.save(tmp_path_factory.mktemp("bench") / "rf.model")


@pytest.mark.slow
def test_the_bench_times_the_file_on_a_frame_of_the_cell(forest_file):
    deployed = deployed_model("sim", "ka-real", str(forest_file))
    assert (
        deployed.source == f"model file {forest_file}"
        and deployed.model.classifier == "RandomForestClassifier"
    )
    frame = cell_frame(deployed, seed=3)
    assert frame.image.shape == (768, 1024) and len(frame.rows) > 50 and np.isfinite(frame.rows).all()
    r = bench_model(deployed, frame, repeats=3)
    assert r["evaluated_as"] == "forest as arrays" and r["same_bits_as_sklearn"] is True
    assert r["frame"]["washers"] == FRAME_WASHERS and r["frame"]["measured"] == len(frame.rows)
    assert r["frame"]["rendered"] <= FRAME_WASHERS and r["frame"]["px_per_mm"] == pytest.approx(3.2)
    assert r["predict_ms"]["n"] == 3 and r["predict_ms"]["cpu_min"] > 0
    # the comparison restored from the file's metadata, with each classifier's frame time
    assert (
        "ms/frame" in r["comparison"] and "choice: 1. only classifiers that pass the gate" in r["comparison"]
    )
    text = "\n".join(format_model_bench(r))
    assert "ms/frame  (target <= 1 ms)" in text and "µs/washer" in text
    assert "same bits as scikit-learn on this frame: yes" in text
