"""`eatraj perception train/eval` on a tiny rendered dataset: smoke training, bad inputs."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch
from _tiny_data import error_line

from eatraj.cli import main
from perception.dataset import load_render_dataset
from perception.network import KeypointNet
from perception.options import TrainConfig
from perception.train import train
from perception.weights import ModelInfo, save_weights
from render.grids import spherical_grid
from render.job import JobSpec, run_job
from render.target import load_target
from render.task import RenderTask

torch.set_num_threads(2)


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """48 rendered images (12 states x 4 samples) with keypoint labels."""
    out = tmp_path_factory.mktemp("tiny") / "render"
    states = spherical_grid(
        [10.0, 20.0], np.radians([150.0, 180.0, 210.0]), np.radians([-20.0, 20.0])
    )
    run_job(RenderTask(), JobSpec(states, 4, root_seed=3, shard_size=16), out, workers=0)
    return out


def test_training_smoke_loss_falls_on_rendered_images(tiny_dataset: Path, tmp_path: Path) -> None:
    data = load_render_dataset(tiny_dataset)
    assert data.images.shape == (48, 128, 128, 3) and data.visible.any()
    cfg = TrainConfig(epochs=3, batch_size=8, lr=3e-3, holdout_fraction=0.2, seed=0, threads=2)
    _, history = train(data, tmp_path / "run", cfg, "smoke")
    assert history[-1]["last_loss"] < 0.8 * history[0]["first_loss"]
    assert (tmp_path / "run" / "checkpoint.safetensors").is_file()


def test_train_command_writes_model_and_resumes(tiny_dataset: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "train"
    config = tmp_path / "train.toml"
    config.write_text("batch_size = 8\n")  # 44 training samples: the default 64 is refused
    args = ["perception", "train", "--data", str(tiny_dataset), "--out", str(out), "--epochs", "1"]
    args += ["--config", str(config)]
    assert main(args) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["epochs"] == 1 and summary["config"]["epochs"] == 1
    assert {"model.safetensors", "training.png", "checkpoint.safetensors"} <= {
        p.name for p in out.iterdir()
    }
    # The same command again resumes from the checkpoint: nothing left to train.
    assert main(args) == 0
    again = json.loads((out / "summary.json").read_text())
    assert again["epochs"] == 1 and again["history"] == summary["history"]
    # Different seed in the same directory: refused.
    assert "different configuration" in error_line([*args, "--seed", "9"], capsys)


def test_bad_inputs_give_one_error_line(tiny_dataset: Path, tmp_path: Path, capsys) -> None:
    # A dataset without keypoint labels: copy the tiny dataset's rows without the kp columns.
    unlabeled = tmp_path / "unlabeled"
    unlabeled.mkdir()
    manifest = json.loads((tiny_dataset / "manifest.json").read_text())
    for k in range(manifest["n_shards"]):
        name = f"shard-{k:05d}.parquet"
        rows = pd.read_parquet(tiny_dataset / name)
        rows.drop(columns=[c for c in rows.columns if c.startswith("kp")]).to_parquet(
            unlabeled / name
        )
        # Record the new shard's checksum (the readers verify every shard they read).
        digest = hashlib.sha256((unlabeled / name).read_bytes()).hexdigest()
        manifest["shards"][str(k)]["sha256"] = digest
    (unlabeled / "manifest.json").write_text(json.dumps(manifest))
    out = tmp_path / "out"
    argv = ["perception", "train", "--data", unlabeled, "--out", out]
    assert "no keypoint labels" in error_line(argv, capsys)
    assert not out.exists() or not any(out.iterdir())

    corrupted = tmp_path / "corrupted.safetensors"
    corrupted.write_bytes(b"\x08\x00\x00\x00\x00\x00\x00\x00{bad json")
    argv = ["perception", "eval", "--model", corrupted, "--out", out]
    assert "not a readable safetensors" in error_line(argv, capsys)

    wrong_arch = tmp_path / "wrong.safetensors"
    save_weights(wrong_arch, KeypointNet(11), ModelInfo("unet-9", tuple("abcdefghijk"), (128, 128)))
    argv = ["measure", "--model", wrong_arch, "--out", out]
    assert "architecture 'unet-9'" in error_line(argv, capsys)

    small = tmp_path / "small.safetensors"
    save_weights(
        small, KeypointNet(11), ModelInfo("keypoint-cnn-v1", load_target().keypoint_names, (64, 64))
    )
    argv = ["perception", "eval", "--model", small, "--out", out]
    assert "expects 64 x 64 images" in error_line(argv, capsys)
    assert not out.exists() or not any(out.iterdir())
