"""The evaluation protocol: state-bootstrap intervals (perception/evaluate.py), the refused
seeds and test-set size, pooled seeds and the recorded selection seeds (``perception eval``,
``perception record-selection``)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from _tiny_data import render_tiny, run_cli
from safetensors.torch import load_file

from perception.eval_protocol import (
    EvalConfig,
    check_eval_seeds,
    check_test_size,
    eval_targets,
    expected_well_lit,
)
from perception.evaluate import bootstrap_contrast, bootstrap_interval
from perception.network import KeypointNet
from perception.weights import (
    SELECTION_SEEDS,
    ModelInfo,
    read_info,
    rewrite_provenance,
    save_weights,
)
from render.checked_records import read_checked_json
from render.job import read_rows
from render.target import load_target

REPO = Path(__file__).resolve().parents[1]


def _clustered(n_states: int, per_state: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Values with a per-state offset (states differ) plus per-sample noise."""
    rng = np.random.default_rng(seed)
    offset = rng.normal(0.0, 1.0, n_states)
    states = np.repeat(np.arange(n_states), per_state)
    return offset[states] + rng.normal(0.0, 0.3, states.size), states


def test_median_interval_covers_the_population_median() -> None:
    # 200 repetitions of a 60-state set: the population median of offset + noise is 0.
    hits = 0
    for rep in range(200):
        values, states = _clustered(60, 8, rep)
        lo, hi = bootstrap_interval(values, states, n_boot=400, seed=rep)
        hits += lo <= 0.0 <= hi
    assert 0.88 <= hits / 200 <= 0.99


def test_cluster_interval_is_wider_than_a_sample_interval() -> None:
    # Treating correlated samples as independent understates the uncertainty.
    values, states = _clustered(40, 10, 3)
    lo_c, hi_c = bootstrap_interval(values, states, seed=1)
    lo_s, hi_s = bootstrap_interval(values, np.arange(values.size), seed=1)
    assert hi_c - lo_c > 1.5 * (hi_s - lo_s)
    assert lo_c <= np.median(values) <= hi_c


def test_mean_interval_and_determinism() -> None:
    ok = np.r_[np.ones(90), np.zeros(10)]
    states = np.arange(100) // 4
    a = bootstrap_interval(ok, states, "mean", seed=5)
    assert a == bootstrap_interval(ok, states, "mean", seed=5)
    assert a[0] < 0.9 < a[1]


@pytest.mark.parametrize("level", [0.0, 1.0, 1.5])
def test_bad_level(level: float) -> None:
    with pytest.raises(ValueError, match="level"):
        bootstrap_interval(np.ones(3), np.arange(3), level=level)


def test_contrast_intervals_contain_the_point_ratio() -> None:
    # Two groups of 50 states each, the second with twice the typical error.
    rng = np.random.default_rng(4)
    states = np.repeat(np.arange(100), 6)
    scale = np.where(states < 50, 1.0, 2.0)
    rel = scale * rng.lognormal(0.0, 0.5, states.size)
    ok = rng.random(states.size) < np.where(states < 50, 0.98, 0.9)
    better, worse = states < 50, states >= 50
    got = bootstrap_contrast(rel, ok, states, worse, better, n_boot=500)
    ratio = np.median(rel[worse & ok]) / np.median(rel[better & ok])
    drop = ok[better].mean() - ok[worse].mean()
    lo, hi = got["rel_median_ratio_ci"]
    assert lo <= ratio <= hi and lo > 1.5 and hi < 2.6
    lo, hi = got["acceptance_drop_ci"]
    assert lo <= drop <= hi and lo > 0


# ------------------------------------------------------------------- the eval protocol (CLI)
def _info(train: list[int], selection: list[int]) -> ModelInfo:
    names = load_target().keypoint_names
    prov = {"dataset_root_seeds": train, SELECTION_SEEDS: selection}
    return ModelInfo("keypoint-cnn-v1", names, (128, 128), prov)


def test_training_and_selection_seeds_are_refused() -> None:
    info = _info([101, 102], [7001, 7002])
    with pytest.raises(ValueError, match="root seed 102 is a seed of the model's training data"):
        check_eval_seeds([9101, 102], info)
    with pytest.raises(ValueError, match="root seed 7002 was used to select the model"):
        check_eval_seeds([9101, 7002], info)
    check_eval_seeds([9101, 9102], info)
    check_eval_seeds([7002], info, validation=True)  # a validation run may use it
    with pytest.raises(ValueError, match="training data"):
        check_eval_seeds([101], info, validation=True)


def test_shipped_models_record_their_selection_seeds() -> None:
    for name in ("keypoint_cnn", "keypoint_cnn_dark"):
        info = read_info(REPO / "data" / "models" / f"{name}.safetensors")
        assert info.selection_seeds == [7001, 7002, 7003]
        assert not set(EvalConfig().root_seeds) & set(info.training_seeds + info.selection_seeds)


@pytest.mark.parametrize("seeds", [["--seed", "7001"], ["--seed", "105"], ["--seed", "9101"]])
def test_cli_refuses_before_writing(seeds: list[str], tmp_path: Path, capsys) -> None:
    out = tmp_path / "out"
    rc, _, err = run_cli(["perception", "eval", "--out", out, *seeds], capsys)
    assert rc == 1 and len(err) == 1
    assert ("select" in err[0]) or ("training data" in err[0]) or ("too small" in err[0])
    assert not out.exists()


def test_default_test_set_is_large_enough_and_one_seed_is_not() -> None:
    assert expected_well_lit(EvalConfig()) == (3072, 512)  # 512 well-lit states x 2 x 3 seeds
    check_test_size(EvalConfig())
    with pytest.raises(ValueError, match=r"test set too small: 1024 well-lit samples"):
        check_test_size(EvalConfig(root_seeds=[9101]))
    with pytest.raises(ValueError, match="given twice"):
        EvalConfig(root_seeds=[9101, 9101])


def test_targets_use_the_interval() -> None:
    lit = {"acceptance": 0.97, "rel_median": 0.0149, "rel_median_ci": [0.014, 0.0159]}
    assert eval_targets(lit, validation=False)["met"] is True
    assert eval_targets(lit | {"rel_median_ci": [0.014, 0.0165]}, False)["met"] is False
    assert eval_targets(lit | {"acceptance": 0.94}, False)["met"] is False
    assert eval_targets(lit | {"rel_median": 0.0151}, False)["met"] is False
    assert eval_targets(lit, validation=True)["met"] is None


POOLED = """samples_per_state = 3
root_seeds = [9101, 9102]
min_well_lit = 0
n_boot = 200
shard_size = 9
workers = 0
[grid]
kind = "list"
states = [[-10.0, 0.0, 0.0, 0.0, 0.0, 0.0], [10.0, 0.0, 0.0, 0.0, 0.0, 0.0],
          [-9.0, 3.0, 2.0, 0.0, 0.0, 0.0], [9.0, -3.0, 2.0, 0.0, 0.0, 0.0],
          [-35.0, 0.0, 3.0, 0.0, 0.0, 0.0], [35.0, 0.0, -3.0, 0.0, 0.0, 0.0]]
"""


def _contains(group: dict, key: str) -> None:
    lo, hi = group[f"{key}_ci"]
    assert lo <= group[key] <= hi


def test_pooled_seeds_with_intervals(tmp_path: Path, capsys) -> None:
    (tmp_path / "c.toml").write_text(POOLED)
    out = tmp_path / "out"
    rc, stdout, err = run_cli(
        ["perception", "eval", "--config", tmp_path / "c.toml", "--out", out], capsys
    )
    assert rc == 0, err
    assert "test set (36 samples, seeds [9101, 9102])" in stdout
    for seed in (9101, 9102):
        rows = read_rows(out / "measurements" / f"seed-{seed}")
        assert len(rows) == 18 and sorted(set(rows["state_index"])) == list(range(6))
    summary = read_checked_json(out / "summary.json")  # written with its checksum
    record = json.loads((out / "record.json").read_text())
    assert summary["eval_set"]["rows"] == 36 and summary["protocol"] == "test"
    assert record["source"]["eval_root_seeds"] == [9101, 9102]
    assert {k: record[k] for k in ("well_lit", "by_range")} == {
        k: summary[k] for k in ("well_lit", "by_range")
    }
    lit = summary["well_lit"]
    assert lit["n"] == 18 and lit["n_states"] == 3  # the seeds' samples join their state
    for group in [summary["well_lit"], summary["poorly_lit"], summary["all"]] + [
        b[g] for b in summary["by_range"] for g in ("all", "well_lit", "poorly_lit")
    ]:
        if group["n"] and group.get("rel_median") is not None:
            _contains(group, "rel_median")
            _contains(group, "acceptance")
    for contrast in summary["state_dependence"].values():
        if contrast.get("rel_median_ratio") is not None:
            _contains(contrast, "rel_median_ratio")
            _contains(contrast, "acceptance_drop")
    assert isinstance(summary["targets"]["met"], bool)


def test_record_selection_keeps_the_tensors(tmp_path: Path, capsys) -> None:
    path = tmp_path / "m.safetensors"
    info = _info([3], [])
    save_weights(path, KeypointNet(len(info.keypoints)), info)
    before = load_file(path)
    rc, stdout, err = run_cli(
        ["perception", "record-selection", "--model", path, "--seed", "11", "--seed", "5"], capsys
    )
    assert rc == 0, err and "[5, 11]" in stdout
    after = load_file(path)
    assert all(torch.equal(before[k], after[k]) for k in before) and before.keys() == after.keys()
    got = read_info(path)
    assert got.selection_seeds == [5, 11] and got.training_seeds == [3]
    with pytest.raises(ValueError, match="selection_root_seeds' must be a list"):
        rewrite_provenance(path, {SELECTION_SEEDS: ["a"]})
    assert read_info(path).selection_seeds == [5, 11]


def test_training_records_selection_seeds_with_the_init_models(tmp_path: Path, capsys) -> None:
    data = render_tiny(tmp_path / "ds", capsys)  # root seed 5
    init = tmp_path / "init.safetensors"
    info = _info([3], [7001])
    save_weights(init, KeypointNet(len(info.keypoints)), info)
    (tmp_path / "t.toml").write_text(
        "batch_size = 2\nholdout_fraction = 0.34\nmax_steps_per_epoch = 1\n"
    )
    argv = ["perception", "train", "--data", data, "--out", tmp_path / "run", "--epochs", "1"]
    argv += ["--config", tmp_path / "t.toml", "--init", init, "--selection-seed", "7005"]
    rc, _, err = run_cli(argv, capsys)
    assert rc == 0, err
    got = read_info(tmp_path / "run" / "model.safetensors")
    assert got.training_seeds == [5, 3]
    assert got.selection_seeds == [7001, 7005]
