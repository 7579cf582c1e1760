"""``eatraj plan rendezvous``: outputs of a run, and bad input giving one error line."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from eatraj.cli import main
from planner.rendezvous import default_envelope


def test_run_writes_summary_trajectories_and_figures(tmp_path: Path, capsys) -> None:
    out = tmp_path / "run"
    argv = ["plan", "rendezvous", "--lambda-obs", "0", "3", "--rollouts", "200"]
    assert main([*argv, "--seed", "4", "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["scenario"] == "rendezvous"
    assert summary["keepout_radius"] == 10.0 and summary["sun"] == [-1.0, 0.0, 0.0]
    assert summary["envelope"]["path"].endswith("envelope_default.json")
    assert len(summary["envelope"]["sha256"]) == 64
    assert summary["config"]["rollouts"] == 200 and summary["config"]["seed"] == 4
    assert summary["config"]["scenario"]["nodes"] == 150 and summary["version"]
    runs = summary["runs"]
    assert [r["lambda_obs"] for r in runs] == [0.0, 3.0]
    for r in runs:
        assert r["converged"] and r["max_virtual_control"] < 1e-6
        assert r["min_keepout_margin"] >= -1e-9
        assert r["mc"]["rollouts"] == 200 and len(r["history"]) == r["iterations"]
        for key in ("seconds", "solve_seconds", "compile_seconds", "D_lower", "final_position"):
            assert key in r
    assert runs[1]["final_sun_angle_deg"] < 3.0 < 60.0 < runs[0]["final_sun_angle_deg"]
    assert runs[1]["mc"]["mean_integrated_error"] < runs[0]["mc"]["mean_integrated_error"]

    traj = pd.read_parquet(out / "trajectories.parquet")
    columns = ["run", "t"] + [f"x{j}" for j in range(6)] + [f"u{j}" for j in range(3)]
    assert list(traj.columns) == columns
    assert len(traj) == 2 * 150
    last = traj.groupby("run").tail(1)
    assert last[["u0", "u1", "u2"]].isna().all().all()
    assert not traj.groupby("run").head(149)[["u0", "u1", "u2"]].isna().any().any()
    first = traj[traj.run == 1]
    assert np.allclose(first[["x0", "x1", "x2"]].to_numpy()[-1], runs[1]["final_position"])
    mc = pd.read_parquet(out / "monte_carlo.parquet")
    assert list(mc.columns) == ["run", "t", "err_mean", "err_max", "cov_trace"]
    for name in ("trajectories.png", "errors.png", "covariance.png", "scvx_history.png"):
        assert (out / name).stat().st_size > 10_000
    assert not [p for p in out.iterdir() if p.name.startswith(".")]  # no staging left


def _envelope_file(tmp_path: Path, name: str, **changes) -> Path:
    data = default_envelope().to_dict()
    data.update(changes)
    path = tmp_path / f"{name}.json"
    path.write_text(json.dumps(data))
    return path


def _bad_cases(tmp_path: Path) -> dict[str, tuple[list[str], str]]:
    non_psd = np.diag([1.0, 1.0, -1.0, 0.0, 0.0, 0.0]).tolist()
    nan_b = [float("nan")] + [0.0] * 5
    inside = tmp_path / "inside.toml"
    inside.write_text("[scenario]\nx0 = [3.0, 4.0, 5.0, 0.0, 0.0, 0.0]\n")
    failing = tmp_path / "failing.toml"
    failing.write_text("[scenario]\nnodes = 20\ndt = 15.0\n[scvx]\nsolver_max_iterations = 1\n")
    return {
        "non-PSD Q": (
            ["--envelope", str(_envelope_file(tmp_path, "non_psd", Q=non_psd))],
            "not positive semidefinite",
        ),
        "wrong dimension": (
            [
                "--envelope",
                str(
                    _envelope_file(tmp_path, "dim3", state_dim=3, Q=np.eye(3).tolist(), b=[0.0] * 3)
                ),
            ],
            "state_dim is 3",
        ),
        "NaN": (["--envelope", str(_envelope_file(tmp_path, "nan", b=nan_b))], "NaN"),
        "start inside": (["--config", str(inside)], "inside the keep-out sphere"),
        "all solvers fail": (["--config", str(failing)], "not solved by any solver"),
        "negative weight": (["--lambda-obs", "1", "-2"], "lambda_obs must be finite and >= 0"),
    }


@pytest.mark.parametrize(
    "case",
    ["non-PSD Q", "wrong dimension", "NaN", "start inside", "all solvers fail", "negative weight"],
)
def test_bad_input_is_one_error_line_and_no_outputs(tmp_path: Path, capsys, case: str) -> None:
    extra, message = _bad_cases(tmp_path)[case]
    out = tmp_path / "run"
    capsys.readouterr()
    code = main(["plan", "rendezvous", "--rollouts", "10", *extra, "--out", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    errors = [line for line in err if line.startswith("eatraj plan rendezvous: error:")]
    assert code == 1
    assert len(errors) == 1 and message in errors[0], err
    assert [line for line in err if "error" in line.lower()] == errors
    assert not out.exists() or not any(out.iterdir())


def test_out_is_checked_before_planning(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    """A file where --out belongs is refused at once (before the plans are computed)."""
    target = tmp_path / "file"
    target.write_text("mine")
    for scenario in ("rendezvous", "dubins"):
        capsys.readouterr()
        assert main(["plan", scenario, "--out", str(target)]) == 1
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "not a directory" in err[0]
    assert target.read_text() == "mine"


def test_no_figures_writes_the_data_and_no_png(tmp_path: Path) -> None:
    out = tmp_path / "run"
    argv = ["plan", "rendezvous", "--lambda-obs", "1", "--rollouts", "2", "--no-figures"]
    assert main([*argv, "--out", str(out)]) == 0
    assert {p.name for p in out.iterdir()} == {
        "summary.json",
        "trajectories.parquet",
        "monte_carlo.parquet",
    }
    assert json.loads((out / "summary.json").read_text())["config"]["figures"] is False
