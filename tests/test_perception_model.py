"""The shipped model: loads, and reproduces its recorded well-lit accuracy on a fresh render set.

The recorded numbers are the well-lit group of ``eatraj perception eval`` on the default
held-out set (``data/models/keypoint_cnn.eval.json``). Here a small fresh set (its own root
seed, 96 well-lit samples over the same ranges) must reproduce them within sampling tolerance.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from eatraj.commands.measure import DEFAULT_MODEL
from perception.evaluate import summarize
from perception.measure import MeasureTask
from perception.weights import read_info
from render.camera import Intrinsics
from render.grids import spherical_grid
from render.job import JobSpec, read_rows, run_job
from render.target import load_target

RECORDED = DEFAULT_MODEL.with_name("keypoint_cnn.eval.json")


def test_shipped_model_metadata() -> None:
    info = read_info(DEFAULT_MODEL)
    assert info.architecture == "keypoint-cnn-v1"
    assert info.keypoints == load_target().keypoint_names
    assert tuple(info.image_size) == (128, 128)
    assert set(info.provenance["dataset_root_seeds"]) == {101, 102}
    assert DEFAULT_MODEL.stat().st_size < 5_000_000


@pytest.fixture(scope="module")
def fresh_rows(tmp_path_factory: pytest.TempPathFactory):
    # Sun angle < 60 deg: azimuths around 180 deg at low elevation (Sun along -x).
    states = spherical_grid(
        np.array([10.5, 16.5, 22.5, 28.5, 34.5, 39.0]),
        np.radians([150.0, 170.0, 190.0, 210.0]),
        np.radians([-25.0, 25.0]),
    )
    out = tmp_path_factory.mktemp("shipped") / "m"
    run_job(MeasureTask(str(DEFAULT_MODEL)), JobSpec(states, 2, 8123, 48), out, workers=0)
    return read_rows(out)


def test_shipped_model_reproduces_recorded_accuracy(fresh_rows) -> None:
    recorded = json.loads(RECORDED.read_text())["well_lit"]
    assert np.degrees(fresh_rows["sun_angle_rad"]).max() < 60
    cam = Intrinsics()
    got = summarize(fresh_rows, [8.0, 40.0], cam.K, (cam.height, cam.width))["well_lit"]
    assert got["n"] == 96
    assert got["acceptance"] >= recorded["acceptance"] - 0.08
    assert got["kp_median_px"] <= 1.4 * recorded["kp_median_px"] + 0.1
    assert got["rel_median"] <= 1.5 * recorded["rel_median"] + 0.002
