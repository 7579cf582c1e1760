"""`eatraj measure`: measurement columns, no images unless asked, resume, refusal of bad input."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch
from _tiny_data import error_line

from eatraj.cli import main
from perception.network import KeypointNet
from perception.weights import ModelInfo, save_weights
from render.target import load_target

MEASUREMENT_COLUMNS = ["y0", "y1", "y2", "z0", "z1", "z2", "z_norm", "ok", "n_inliers", "reproj_px"]


@pytest.fixture(scope="module")
def model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An (untrained) keypoint network file for the target's keypoints."""
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("model") / "net.safetensors"
    names = load_target().keypoint_names
    save_weights(path, KeypointNet(len(names)), ModelInfo("keypoint-cnn-v1", names, (128, 128)))
    return path


def _config(tmp_path: Path, keep_images: bool = False) -> Path:
    cfg = tmp_path / f"measure-{keep_images}.toml"
    cfg.write_text(
        f"samples_per_state = 3\nshard_size = 4\nworkers = 0\nkeep_images = {str(keep_images).lower()}\n"
        '[grid]\nkind = "spherical"\nrange_m = [12.0, 30.0]\nazimuth_deg = [180.0]\n'
        "elevation_deg = [0.0]\n"
    )
    return cfg


def test_measure_writes_measurement_columns_and_resumes(model: Path, tmp_path: Path) -> None:
    out = tmp_path / "m"
    args = ["measure", "--config", str(_config(tmp_path)), "--model", str(model), "--out", str(out)]
    assert main(args) == 0
    rows = pd.concat(
        [pd.read_parquet(p) for p in sorted(out.glob("shard-*.parquet"))], ignore_index=True
    )
    assert len(rows) == 6 and set(MEASUREMENT_COLUMNS) <= set(rows.columns)
    assert not list(out.glob("*.npz")) and "image_file" not in rows.columns
    p = rows[["x0", "x1", "x2"]].to_numpy()
    y = rows[["y0", "y1", "y2"]].to_numpy()
    z = rows[["z0", "z1", "z2"]].to_numpy()
    done = np.isfinite(y).all(axis=1)
    np.testing.assert_allclose(z[done], y[done] - p[done])
    np.testing.assert_allclose(rows["z_norm"][done], np.linalg.norm(z[done], axis=1))
    assert rows["ok"].dtype == bool and set(rows["reason"]) <= {
        "ok",
        "too_few_keypoints",
        "pnp_failed",
        "too_few_inliers",
        "reprojection",
        "implausible_range",
    }
    summary = json.loads((out / "summary.json").read_text())
    assert summary["rows"] == 6 and summary["states"] == 2
    assert (out / "per_state.parquet").is_file()
    before = {p.name: p.stat().st_mtime_ns for p in out.glob("shard-*.parquet")}
    assert main(args) == 0  # resume: every shard is complete, nothing is rewritten
    assert {p.name: p.stat().st_mtime_ns for p in out.glob("shard-*.parquet")} == before


def test_measure_keeps_images_when_asked(model: Path, tmp_path: Path) -> None:
    out = tmp_path / "m"
    cfg = _config(tmp_path, keep_images=True)
    assert main(["measure", "--config", str(cfg), "--model", str(model), "--out", str(out)]) == 0
    rows = pd.read_parquet(out / "shard-00000.parquet")
    assert "image_file" in rows.columns and (out / rows["image_file"].iloc[0]).is_file()


def test_measure_refuses_a_truncated_model(model: Path, tmp_path: Path, capsys) -> None:
    bad = tmp_path / "truncated.safetensors"
    bad.write_bytes(model.read_bytes()[:5000])
    out = tmp_path / "m"
    cfg = _config(tmp_path)
    error_line(["measure", "--config", cfg, "--model", bad, "--out", out], capsys)
    assert not out.exists()


@pytest.mark.slow
def test_measure_rows_do_not_depend_on_engine(tmp_path: Path) -> None:
    from perception.measure import MeasureTask
    from perception.shipped import DEFAULT_MODEL
    from render.grids import spherical_grid
    from render.job import JobSpec, read_rows, run_job

    states = spherical_grid([12.0, 30.0], np.radians([0.0, 180.0]), np.radians([0.0, 30.0]))
    spec = JobSpec(states, 3, root_seed=11, shard_size=4)
    task = MeasureTask(str(DEFAULT_MODEL))
    run_job(task, spec, tmp_path / "inline", workers=0)
    run_job(task, spec, tmp_path / "dask", engine="dask", workers=2)
    a, b = read_rows(tmp_path / "inline"), read_rows(tmp_path / "dask")
    pd.testing.assert_frame_equal(a, b)
    assert a["ok"].mean() > 0.5
