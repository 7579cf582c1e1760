"""``eatraj envelope fit|show`` on synthetic measurement datasets, and every bad input."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from _tiny_data import error_line

from eatraj.cli import main
from envelope.envelope_file import load_envelope
from envelope.synthetic import (
    QuadraticSize,
    SunRangeSize,
    SyntheticMeasurements,
    grid_states,
    write_dataset,
)

ESTIMATORS = ["max", "bound", "quantile", "subgaussian", "paper"]


@pytest.fixture(scope="module")
def grid() -> np.ndarray:
    return grid_states(np.array([10.0, 20.0, 30.0]), 60, seed=1)


@pytest.fixture(scope="module")
def sun_dataset(tmp_path_factory: pytest.TempPathFactory, grid: np.ndarray) -> Path:
    out = tmp_path_factory.mktemp("sun")
    return SyntheticMeasurements(grid, SunRangeSize(), 70, "ball", reject_prob=0.02, seed=3).write(
        out
    )


def _fails(argv: list[str], capsys: pytest.CaptureFixture[str], out: Path, message: str) -> None:
    """The command exits 1 with one stderr line naming the problem (:func:`_tiny_data.error_line`)
    and writes no result."""
    line = error_line(argv, capsys)
    assert message in line, line
    assert not out.exists() or not any(p.is_file() for p in out.rglob("*"))


def test_fit_writes_envelope_summary_and_figures(
    sun_dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "run"
    argv = ["envelope", "fit", "--data", str(sun_dataset), "--out", str(out), "--estimator"]
    assert main([*argv, *ESTIMATORS]) == 0
    names = {p.name for p in out.iterdir()}
    expected = {"envelope.json", "summary.json", "states.parquet"}
    expected |= {f"envelope-{e}.json" for e in ESTIMATORS} | {f"fit-{e}.png" for e in ESTIMATORS}
    assert names == expected
    env = load_envelope(out / "envelope.json", state_dim=6)
    assert env.estimator == "max" and env.fit["coverage_train"] == 1.0
    assert env.provenance["manifest_hash"] and env.fit["max_violation"] == 0.0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["config"]["form"] == "lp" and summary["dataset"]["n_states"] == 180
    assert summary["dataset"]["n_holdout"] == 36
    for name in ESTIMATORS:
        diag = summary["estimators"][name]["diagnostics"]
        assert diag["coverage_train"] == 1.0 and diag["max_violation"] == 0.0
        assert 0.0 <= diag["coverage_holdout"] <= 1.0
        assert 0.0 <= diag["sample_coverage_holdout"] <= 1.0
        assert diag["min_eig_Q"] >= 0.0 and diag["mean_gap_train"] > 0.0
        comparison = summary["estimators"][name]["comparison"]
        # lsq minimizes the squared gap over the PSD cone, which contains the lp's DD set.
        assert comparison["lsq"]["sum_squared_gap"] <= comparison["lp"]["sum_squared_gap"] + 1e-9
    samples = {
        n: summary["estimators"][n]["diagnostics"]["sample_coverage_holdout"] for n in ESTIMATORS
    }
    assert samples["max"] > samples["subgaussian"]  # the point estimate is not a bound
    states = pd.read_parquet(out / "states.parquet")
    assert len(states) == 180 and states["holdout"].sum() == 36
    assert main(["envelope", "show", str(out / "envelope.json")]) == 0
    shown = capsys.readouterr().out
    assert "Lambda(x) = x' Q x + b' x + c" in shown and "estimator max" in shown


def test_known_quadratic_through_the_pipeline(
    tmp_path: Path, grid: np.ndarray, capsys: pytest.CaptureFixture[str]
) -> None:
    Q = np.diag([1e-4, 1.5e-4, 0.8e-4, 0.5, 0.4, 0.6])
    Q[0, 1] = Q[1, 0] = 2e-5
    truth = QuadraticSize(Q=Q, b=np.array([2e-3, 0.0, -1e-3, 0.0, 0.1, 0.0]), c=0.05)
    data = SyntheticMeasurements(grid, truth, 5, "sphere", seed=4).write(tmp_path / "quad")
    config = tmp_path / "fit.toml"
    config.write_text('form = "lsq"\nholdout = 0.0\ncompare = false\nfigures = false\n')
    out = tmp_path / "run"
    argv = ["envelope", "fit", "--config", str(config), "--data", str(data), "--out", str(out)]
    assert main([*argv, "--form", "lp"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["config"]["form"] == "lp" and summary["config"]["holdout"] == 0.0
    env = load_envelope(out / "envelope.json", state_dim=6)
    np.testing.assert_allclose(env.Q, truth.Q, atol=1e-6 * np.abs(truth.Q).max())
    np.testing.assert_allclose(env.b, truth.b, atol=1e-6 * np.abs(truth.b).max())
    assert env.c == pytest.approx(truth.c, rel=1e-5)
    assert env.fit["coverage_train"] == 1.0 and env.fit["coverage_holdout"] is None


def _write(path: Path, frame: pd.DataFrame) -> Path:
    return write_dataset(path, frame, {"test": path.name})


def test_bad_inputs_fail_with_one_line(
    tmp_path: Path, grid: np.ndarray, capsys: pytest.CaptureFixture[str]
) -> None:
    good = SyntheticMeasurements(grid[:40], SunRangeSize(), 4, seed=5).frame()
    cases: dict[str, tuple[Path, list[str], str]] = {}

    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "manifest.json").write_text("{}")
    cases["no shards"] = (empty, [], "is empty: no shard-*.parquet files")
    no_rows = tmp_path / "no_rows"
    no_rows.mkdir()
    (no_rows / "manifest.json").write_text("{}")
    pq.write_table(
        pa.Table.from_pandas(good.iloc[:0], preserve_index=False), no_rows / "shard-00000.parquet"
    )
    cases["no rows"] = (no_rows, [], "is empty: the shards hold no rows")
    all_rejected = good.copy()
    sel = all_rejected["state_index"] == 7
    all_rejected.loc[sel, "ok"] = False
    all_rejected.loc[sel, ["z0", "z1", "z2", "z_norm"]] = np.nan
    cases["no accepted"] = (
        _write(tmp_path / "rej", all_rejected),
        [],
        "state 7 has no accepted samples",
    )
    for label, value in (("nan", np.nan), ("inf", np.inf)):
        bad = good.copy()
        bad.loc[5, "z1"] = value
        cases[label] = (_write(tmp_path / label, bad), [], "NaN or inf error in column z1")
    cases["columns"] = (
        _write(tmp_path / "cols", good.drop(columns=["z_norm"])),
        [],
        "lacks the column(s) z_norm",
    )
    incomplete = _write(tmp_path / "incomplete", good)
    manifest = json.loads((incomplete / "manifest.json").read_text())
    (incomplete / "manifest.json").write_text(json.dumps({**manifest, "complete": False}))
    cases["incomplete"] = (incomplete, [], "is incomplete (manifest.json says complete: false")
    lost = _write(tmp_path / "lost", good)
    (lost / "shard-00000.parquet").unlink()
    cases["lost shard"] = (lost, [], "shard-00000.parquet listed in manifest.json is missing")
    altered = _write(tmp_path / "altered", good)
    frame = pd.read_parquet(altered / "shard-00000.parquet")
    frame.loc[0, "z0"] += 1.0
    frame.to_parquet(altered / "shard-00000.parquet", index=False)
    cases["checksum"] = (altered, [], "does not match its checksum")
    data = _write(tmp_path / "good", good)
    cases["gap cap"] = (
        data,
        ["--holdout", "0", "--max-gap", "0.005"],
        "infeasible with margin=0.0 m",
    )
    cases["holdout"] = (data, ["--holdout", "0.5"], "infeasible options: holdout=0.5 leaves 20")
    cases["margin"] = (data, ["--margin", "0.1", "--max-gap", "0.05"], "max_gap=0.05 must exceed")
    cases["estimator"] = (data, ["--estimator", "bound"], "estimator bound needs at least 59")
    cases["missing"] = (tmp_path / "nowhere", [], "dataset directory not found")
    for label, (path, extra, message) in cases.items():
        out = tmp_path / f"out-{label.replace(' ', '-')}"
        _fails(
            ["envelope", "fit", "--data", str(path), "--out", str(out), *extra],
            capsys,
            out,
            message,
        )


def test_grid_without_velocities_drops_them(
    tmp_path: Path, grid: np.ndarray, capsys: pytest.CaptureFixture[str]
) -> None:
    still = grid.copy()
    still[:, 3:] = 0.0  # a render grid of positions only
    data = SyntheticMeasurements(still, SunRangeSize(), 6, "ball", seed=6).write(tmp_path / "still")
    out = tmp_path / "run"
    argv = ["envelope", "fit", "--data", str(data), "--out", str(out), "--no-figures"]
    assert main([*argv, "--form", "lsq", "--no-compare", "--weight", "samples"]) == 0
    diag = json.loads((out / "summary.json").read_text())["estimators"]["max"]["diagnostics"]
    assert diag["coords"] == ["x0", "x1", "x2"] and diag["dropped_coords"] == ["x3", "x4", "x5"]
    env = load_envelope(out / "envelope.json", state_dim=6)
    assert np.all(env.Q[3:] == 0) and np.all(env.b[3:] == 0) and env.fit["form"] == "lsq"
    assert not any(p.name.endswith(".png") for p in out.iterdir())


def test_states_without_accepted_samples_can_be_left_out(
    tmp_path: Path, grid: np.ndarray, capsys: pytest.CaptureFixture[str]
) -> None:
    frame = SyntheticMeasurements(grid[:40], SunRangeSize(), 4, seed=5).frame()
    dark = frame["state_index"].isin([3, 7])
    frame.loc[dark, "ok"] = False
    frame.loc[dark, ["z0", "z1", "z2", "z_norm"]] = np.nan
    data = _write(tmp_path / "dark", frame)
    out = tmp_path / "run"
    argv = ["envelope", "fit", "--data", str(data), "--out", str(out), "--no-figures"]
    assert main([*argv, "--empty-states", "drop", "--holdout", "0"]) == 0
    summary = json.loads((out / "summary.json").read_text())["dataset"]
    assert summary["states_without_accepted"] == [3, 7]
    assert summary["n_states"] == 38 and summary["n_rows"] == 160
    assert summary["rejection_rate"] == pytest.approx(1.0 - summary["n_accepted"] / 160)
    assert summary["rejection_rate"] >= 8 / 160
    everything = frame.assign(ok=False, z_norm=np.nan)
    _fails(
        [
            "envelope",
            "fit",
            "--data",
            str(_write(tmp_path / "all", everything)),
            "--out",
            str(tmp_path / "none"),
            "--empty-states",
            "drop",
        ],
        capsys,
        tmp_path / "none",
        "no state has an accepted sample",
    )


def test_library_fit_equals_the_command(sun_dataset: Path, tmp_path: Path) -> None:
    """``envelope.fit_dataset`` is what the command runs: the same envelope and diagnostics."""
    from envelope.fit_dataset import fit_dataset
    from envelope.options import EnvelopeOptions

    out = tmp_path / "run"
    assert main(["envelope", "fit", "--data", str(sun_dataset), "--out", str(out)]) == 0
    fit = fit_dataset(sun_dataset, EnvelopeOptions(figures=False), "test")
    written = load_envelope(out / "envelope.json", state_dim=6)
    env = fit.envelopes["max"]
    np.testing.assert_array_equal(env.Q, written.Q)
    assert env.c == written.c and fit.primary == "max"
    summary = json.loads((out / "summary.json").read_text())
    assert summary["dataset"] == fit.dataset


def test_out_is_checked_before_the_fit(
    sun_dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """``--out`` the dataset itself (or inside it), or a file, is refused before computing and
    the dataset's files stay as they were."""
    before = {p.name: p.read_bytes() for p in sun_dataset.iterdir() if p.is_file()}
    for out in (sun_dataset, sun_dataset / "fit"):
        _fails(
            ["envelope", "fit", "--data", str(sun_dataset), "--out", str(out)],
            capsys,
            tmp_path / "never",
            "is the --data directory or inside it",
        )
    assert {p.name: p.read_bytes() for p in sun_dataset.iterdir() if p.is_file()} == before
    assert not (sun_dataset / "fit").exists()
    a_file = tmp_path / "file"
    a_file.write_text("mine")
    capsys.readouterr()
    assert main(["envelope", "fit", "--data", str(sun_dataset), "--out", str(a_file)]) == 1
    assert "not a directory" in capsys.readouterr().err
    assert a_file.read_text() == "mine"
