"""``eatraj envelope fit --calibrate --alpha --symmetry`` and the ``psi2`` estimator: results and
bad input (one line, exit 1, nothing written)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from _tiny_data import error_line

from eatraj.cli import main
from envelope.envelope_file import load_envelope
from envelope.synthetic import SunRangeSize, SyntheticMeasurements, grid_states

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    X = grid_states(np.array([10.0, 17.5, 25.0]), 80, seed=2)
    out = tmp_path_factory.mktemp("cal")
    return SyntheticMeasurements(X, SunRangeSize(), 12, "gaussian", 0.02, seed=4).write(out)


def _fit(data: Path, out: Path, *extra: str) -> list[str]:
    return ["envelope", "fit", "--data", str(data), "--out", str(out), "--no-figures", *extra]


def test_calibrated_fit_writes_the_promise(
    dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "run"
    argv = _fit(dataset, out, "--form", "lsq", "--calibrate", "--alpha", "0.1", "--symmetry", "z")
    argv += ["--coords", "x0", "x1", "x2", "--estimator", "quantile", "psi2", "--no-compare"]
    assert main(argv) == 0
    assert "calibrated: scale" in capsys.readouterr().out
    summary = json.loads((out / "summary.json").read_text())
    diag = summary["estimators"]["quantile"]["diagnostics"]
    cal = diag["calibration"]
    assert cal["alpha"] == 0.1 and cal["kind"] == "scale" and cal["n"] == 96  # half of 192
    held = diag["calibrated_holdout"]
    lo, hi = held["coverage_ci"]
    assert held["promise"] == 0.9 and lo <= held["sample_coverage"] <= hi
    assert 0.8 < held["sample_coverage"] < 1.0
    assert diag["symmetry"]["z"]["declared"] and diag["symmetry"]["z"]["fit_max_relative"] < 1e-9
    env = load_envelope(out / "envelope.json", state_dim=6)
    assert env.fit["calibration"]["promise"] == "P(||z|| <= Lambda(x)) >= 0.9"
    psi2 = summary["estimators"]["psi2"]["diagnostics"]
    assert psi2["calibration"]["value"] > 0
    # Files written before calibration existed still load.
    assert load_envelope(REPO / "data" / "envelope_default.json", state_dim=6).state_dim == 6


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--calibrate", "--alpha", "0"], "alpha must lie in (0, 1), got 0.0"),
        (["--calibrate", "--alpha", "1"], "alpha must lie in (0, 1), got 1.0"),
        (["--alpha", "1.5"], "alpha must lie in (0, 1), got 1.5"),
        (["--calibrate", "--alpha", "-0.1"], "alpha must lie in (0, 1), got -0.1"),
        (["--symmetry", "w"], "symmetry: unknown axis 'w' (known: x, y, z)"),
        (["--calibrate", "--calibration", "0"], "calibration must lie in (0, 1), got 0.0"),
        (
            ["--calibrate", "--form", "lsq", "--calibration", "0.001"],
            "calibration: zero calibration states",
        ),
        (
            ["--calibrate", "--form", "lsq", "--calibration", "0.05"],
            "calibration: 10 calibration states are too few for alpha=0.05 (the guarantee "
            "needs at least 19)",
        ),
    ],
)
def test_bad_calibration_input(
    dataset: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    extra: list[str],
    message: str,
) -> None:
    out = tmp_path / "run"
    line = error_line(_fit(dataset, out, "--coords", "x0", "x1", "x2", *extra), capsys)
    assert message in line, line
    assert not out.exists() or not any(p.is_file() for p in out.rglob("*"))


def test_psi2_with_too_few_samples_names_the_state(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    X = grid_states(np.array([10.0, 20.0]), 20, seed=0)
    data = SyntheticMeasurements(X, SunRangeSize(), 4, "ball", seed=1).write(tmp_path / "ds")
    out = tmp_path / "run"
    capsys.readouterr()
    assert main(_fit(data, out, "--estimator", "psi2")) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert (
        len(err) == 1
        and "psi2 needs at least 5 accepted samples per state; state 0 has 4" in (err[0])
    )
    assert not out.exists() or not any(p.is_file() for p in out.rglob("*"))
