"""The shipped models: load, and reproduce their recorded well-lit accuracy on a fresh render set.

The recorded numbers are the well-lit group of ``eatraj perception eval`` on the default test
protocol (root seeds 9101-9103 pooled; ``record.json`` of ``eatraj perception eval --out DIR
--workers 2`` is ``data/models/keypoint_cnn.eval.json``; for the dark-scene sensor of
``data/configs/perception_dark.toml``, ``keypoint_cnn_dark.eval.json``, for the phase-8 model of
``data/configs/perception_phase8.toml``, ``keypoint_cnn_phase8.eval.json``). The record must be of
the model file as shipped (its SHA-256) and of seeds the model was neither trained nor selected
on. Here a small fresh set (its own root seed, 96 well-lit samples over the same ranges) must
reproduce the well-lit numbers within sampling tolerance.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from eatraj.config import resolve
from perception.eval_protocol import EvalConfig
from perception.evaluate import summarize
from perception.measure import MeasureTask, file_sha256
from perception.shipped import DEFAULT_MODEL
from perception.weights import read_info
from render.camera import Intrinsics
from render.grids import spherical_grid
from render.job import JobSpec, read_rows, run_job
from render.target import load_target

CONFIGS = DEFAULT_MODEL.parents[1] / "configs"
SENSORS = {
    "default": EvalConfig(),
    "dark": resolve(EvalConfig, CONFIGS / "perception_dark.toml"),
    "phase8": resolve(EvalConfig, CONFIGS / "perception_phase8.toml"),
}


def _model(cfg: EvalConfig) -> Path:
    if cfg.model is None:
        return DEFAULT_MODEL
    return cfg.model if cfg.model.is_absolute() else DEFAULT_MODEL.parents[2] / cfg.model


@pytest.mark.parametrize(
    ("name", "seeds", "selection"),
    [
        ("default", {101, 102, 104, 105, 106, 107}, [7001, 7002, 7003]),
        ("dark", {101, 102, 103}, [7001, 7002, 7003]),
        ("phase8", {101, 102, 104, 105, 106, 107, 108}, [7001, 7002, 7003, 7004, 7005, 7006]),
    ],
)
def test_shipped_model_metadata(name: str, seeds: set[int], selection: list[int]) -> None:
    model = _model(SENSORS[name])
    info = read_info(model)
    assert info.architecture == "keypoint-cnn-v1"
    assert info.keypoints == load_target().keypoint_names
    assert tuple(info.image_size) == (128, 128)
    assert set(info.provenance["dataset_root_seeds"]) == seeds
    assert info.selection_seeds == selection
    assert model.stat().st_size < 5_000_000


@pytest.mark.parametrize("name", list(SENSORS))
def test_recorded_eval_is_of_this_model_on_test_seeds(name: str) -> None:
    model = _model(SENSORS[name])
    record = json.loads(model.with_suffix(".eval.json").read_text())
    info = read_info(model)
    assert record["protocol"] == "test"
    assert record["source"]["model_sha256"] == file_sha256(model)
    seeds = record["source"]["eval_root_seeds"]
    assert seeds == list(SENSORS[name].root_seeds)
    assert not set(seeds) & set(info.training_seeds + info.selection_seeds)
    lit = record["well_lit"]
    assert lit["n"] >= 1300
    assert lit["rel_median_ci"][0] <= lit["rel_median"] <= lit["rel_median_ci"][1]
    assert lit["acceptance_ci"][0] <= lit["acceptance"] <= lit["acceptance_ci"][1]


@pytest.fixture(scope="module", params=list(SENSORS))
def fresh_rows(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory):
    # Sun angle < 60 deg: azimuths around 180 deg at low elevation (Sun along -x).
    states = spherical_grid(
        np.array([10.5, 16.5, 22.5, 28.5, 34.5, 39.0]),
        np.radians([150.0, 170.0, 190.0, 210.0]),
        np.radians([-25.0, 25.0]),
    )
    cfg = SENSORS[request.param]
    model = _model(cfg)
    task = MeasureTask(str(model), cfg.scene, cfg.pnp, cfg.detector)
    out = tmp_path_factory.mktemp("shipped") / "m"
    run_job(task, JobSpec(states, 2, 8123, 48), out, workers=0)
    return model.with_suffix(".eval.json"), read_rows(out)


def test_shipped_model_reproduces_recorded_accuracy(fresh_rows) -> None:
    recorded_file, fresh_rows = fresh_rows
    recorded = json.loads(recorded_file.read_text())["well_lit"]
    assert np.degrees(fresh_rows["sun_angle_rad"]).max() < 60
    cam = Intrinsics()
    got = summarize(fresh_rows, [8.0, 40.0], cam.K, (cam.height, cam.width))["well_lit"]
    assert got["n"] == 96
    assert got["acceptance"] >= recorded["acceptance"] - 0.08
    assert got["kp_median_px"] <= 1.4 * recorded["kp_median_px"] + 0.1
    assert got["rel_median"] <= 1.5 * recorded["rel_median"] + 0.002
