"""Dataset job tests: resume after SIGKILL, engine equivalence, pluggable tasks, bad input."""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from _tiny_data import error_line

from eatraj.cli import main
from render.job import JobSpec, ShardOutput, Task, WorkItem, load_images, read_rows, run_job
from render.randomization import sample_seed

TINY = """samples_per_state = 2
shard_size = 3
root_seed = {seed}
[grid]
range_m = [10.0, 30.0]
azimuth_deg = [0.0, 180.0]
elevation_deg = [20.0]
"""


def _config(tmp_path: Path, text: str, name: str = "c.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def _snapshot(directory: Path) -> dict[str, str]:
    return {
        p.name: hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(directory.iterdir())
        if p.is_file()
    }


def _shard_digests(out: Path) -> dict:
    return json.loads((out / "manifest.json").read_text())["shards"]


def test_sigkilled_job_resumes_to_the_uninterrupted_result(tmp_path: Path) -> None:
    text = TINY.format(seed=3).replace("shard_size = 3", "shard_size = 4")
    text = text.replace("range_m = [10.0, 30.0]", "range_m = [10.0, 12.0, 14.0, 16.0, 18.0]")
    text = text.replace("azimuth_deg = [0.0, 180.0]", "azimuth_deg = [0.0, 60.0, 120.0, 180.0]")
    text = text.replace("samples_per_state = 2", "samples_per_state = 12")
    cfg = _config(tmp_path, text)  # 20 states x 12 samples = 240 rows in 60 shards
    killed = tmp_path / "killed"
    cmd = [sys.executable, "-m", "eatraj.cli", "render", "--config", str(cfg), "--out", str(killed)]
    proc = subprocess.Popen(
        [*cmd, "--workers", "1"],
        start_new_session=True,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and proc.poll() is None:
            manifest = killed / "manifest.json"
            if manifest.exists():
                try:
                    if len(json.loads(manifest.read_text())["shards"]) >= 3:
                        break
                except json.JSONDecodeError:
                    pass
            time.sleep(0.005)
        assert proc.poll() is None, "the job ended before it could be killed"
        os.killpg(proc.pid, signal.SIGKILL)
    finally:
        proc.wait()
    partial = json.loads((killed / "manifest.json").read_text())
    assert not partial["complete"] and 3 <= len(partial["shards"]) < 60
    assert main(["render", "--config", str(cfg), "--out", str(killed), "--workers", "0"]) == 0
    reference = tmp_path / "reference"
    assert main(["render", "--config", str(cfg), "--out", str(reference), "--workers", "0"]) == 0
    rows, ref = read_rows(killed), read_rows(reference)
    assert len(rows) == 240
    assert not rows.duplicated(["state_index", "sample_index"]).any()
    pd.testing.assert_frame_equal(rows, ref)
    np.testing.assert_array_equal(load_images(killed, rows), load_images(reference, ref))
    assert _shard_digests(killed) == _shard_digests(reference)
    assert not [p for p in killed.iterdir() if p.name.startswith(".")]


def test_dask_and_local_engines_give_identical_data(tmp_path: Path) -> None:
    cfg = _config(tmp_path, TINY.format(seed=5))
    local, dask = tmp_path / "local", tmp_path / "dask"
    assert main(["render", "--config", str(cfg), "--out", str(local), "--workers", "1"]) == 0
    args = ["render", "--config", str(cfg), "--out", str(dask), "--engine", "dask"]
    assert main([*args, "--workers", "2"]) == 0
    assert _shard_digests(local) == _shard_digests(dask)
    rows = read_rows(local)
    pd.testing.assert_frame_equal(rows, read_rows(dask))
    assert len(rows) == 8 and rows["image_file"].nunique() == 3
    seeds = [sample_seed(5, s, k) for s, k in zip(rows.state_index, rows.sample_index, strict=True)]
    assert rows["seed"].tolist() == seeds
    assert {"kp10_u", "kp10_vis", "target_qw", "sun_angle_rad", "range_m"} <= set(rows.columns)


class CountingTask(Task):
    """A cheap task: records the items it saw and how often ``setup`` ran."""

    name = "counting"

    def __init__(self, scale: float) -> None:
        self.scale = scale
        self.setups = 0

    def describe(self) -> dict:
        return {"scale": self.scale}

    def setup(self) -> None:
        self.setups += 1

    def process(self, items: Sequence[WorkItem]) -> ShardOutput:
        rows = pd.DataFrame(
            {
                "scaled_x0": [self.scale * it.x[0] for it in items],
                "setups": [self.setups] * len(items),
            }
        )
        return ShardOutput(rows=rows)


def test_custom_task_over_an_explicit_state_list(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    states = np.array([[7.0, 20.0, 10.0, 0.1, 0.0, 0.0], [-12.0, 3.0, 2.0, 0.0, 0.2, 0.0]])
    spec = JobSpec(states, samples_per_state=3, root_seed=9, shard_size=4)
    assert [len(spec.items(k)) for k in range(spec.n_shards)] == [4, 2]
    with caplog.at_level("INFO", logger="render.job"):
        result = run_job(CountingTask(2.0), spec, tmp_path / "d", workers=0, progress=False)
    assert "counting: 2/2 shards, 6 samples" in caplog.text
    rows = read_rows(result.out)
    assert result.n_rows == 6 and "image_file" not in rows.columns
    np.testing.assert_array_equal(rows[[f"x{i}" for i in range(6)]], np.repeat(states, 3, axis=0))
    np.testing.assert_allclose(rows["scaled_x0"], 2.0 * rows["x0"])
    assert (rows["setups"] == 1).all()  # setup ran once for both shards
    assert rows["sample_index"].tolist() == [0, 1, 2, 0, 1, 2]
    again = run_job(CountingTask(2.0), spec, tmp_path / "d", workers=0, progress=False)
    assert again.shards_written == 0
    with pytest.raises(ValueError, match="different job"):
        run_job(CountingTask(3.0), spec, tmp_path / "d", workers=0, progress=False)
    with pytest.raises(ValueError, match="zero states"):
        JobSpec(np.zeros((0, 6)), 1, 0)


def test_bad_inputs_fail_with_one_line_and_leave_outputs_intact(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "out"
    good = _config(tmp_path, TINY.format(seed=1))
    assert main(["render", "--config", str(good), "--out", str(out), "--workers", "0"]) == 0
    capsys.readouterr()
    before = _snapshot(out)
    cases = {
        "unknown config key 'scene.camera.zoom'": TINY.format(seed=1)
        + "[scene.camera]\nzoom = 2\n",
        "zero states": TINY.format(seed=1).replace("[20.0]", "[]"),
        "inside the target": '[grid]\nkind = "list"\nstates = [[0, 0, 0, 0, 0, 0]]\n',
        "holds a different job": TINY.format(seed=2),
    }
    for message, text in cases.items():
        bad = _config(tmp_path, text, "bad.toml")
        assert message in error_line(
            ["render", "--config", bad, "--out", out, "--workers", "0"], capsys
        )
        assert _snapshot(out) == before
    fresh = tmp_path / "fresh"
    bad = _config(tmp_path, cases["inside the target"], "bad.toml")
    error_line(["render", "--config", bad, "--out", fresh], capsys)
    assert not fresh.exists()
    blocker = tmp_path / "a-file"
    blocker.write_text("not a directory")
    argv = ["render", "--config", good, "--out", blocker / "sub", "--workers", "0"]
    assert "cannot write to output directory" in error_line(argv, capsys)
    assert blocker.read_text() == "not a directory"
    other = tmp_path / "other"
    other.mkdir()
    (other / "summary.json").write_text("{}")
    argv = ["render", "--config", good, "--out", other, "--workers", "0"]
    assert "no dataset manifest" in error_line(argv, capsys)
    assert _snapshot(other) == {"summary.json": hashlib.sha256(b"{}").hexdigest()}
