"""``eatraj plan dubins``: outputs on a small config, and one clear error line on bad input."""

from __future__ import annotations

import json
from pathlib import Path

import pandas as pd
import pytest

from eatraj.cli import main

SMALL = "T = 30\nrollouts = 300\n"


def test_plan_dubins_writes_the_run_directory(tmp_path: Path) -> None:
    cfg = tmp_path / "c.toml"
    cfg.write_text(SMALL)
    out = tmp_path / "run"
    assert main(["plan", "dubins", "--config", str(cfg), "--gamma", "4", "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert {"scenario", "sensor", "epsilon", "runs", "config", "version"} <= set(summary)
    assert summary["scenario"] == "dubins" and summary["sensor"]["kind"] == "light_source"
    assert [r["gamma"] for r in summary["runs"]] == [0.0, 4.0]  # nominal included
    keys = {"gamma", "D_lower", "D_lower_history", "iterations", "max_deviation", "converged"}
    for run in summary["runs"]:
        assert keys | {"seconds", "mc"} <= set(run)
        assert set(run["mc"]) == {
            "rollouts",
            "mean_integrated_error",
            "max_error",
            "final_cov_trace",
        }
        assert run["mc"]["rollouts"] == 300
    assert summary["config"]["T"] == 30 and summary["config"]["gamma"] == [4.0]
    df = pd.read_parquet(out / "trajectories.parquet")
    expected = ["run", "gamma", "t"] + [f"x{i}" for i in range(6)] + ["u0", "u1"]
    assert list(df.columns) == expected
    assert len(df) == 2 * 31
    assert df.t.max() == pytest.approx(30 * 0.2)  # t in seconds (dt = 0.2 s)
    last = df[df.t == df.t.max()]
    assert last[["u0", "u1"]].isna().all().all()
    assert not df[df.t < df.t.max()][["u0", "u1"]].isna().any().any()
    for name in ("trajectories", "errors", "covariance", "btr_history"):
        assert (out / f"{name}.png").stat().st_size > 1000


@pytest.mark.parametrize(
    ("config", "args", "message"),
    [
        ("unknown_key = 1\n", [], "unknown config key 'unknown_key'"),
        ("", ["--gamma", "-1"], "gamma must be finite and >= 0"),
        ("epsilon = nan\n", [], "epsilon: must be finite"),
        ("lq_Q = [[-1.0, 0, 0, 0, 0, 0]" + ", [0, 1, 0, 0, 0, 0]" * 5 + "]\n", [], "lq_Q"),
        ("v_max = 0.01\n", [], "CLARABEL: infeasible"),
    ],
)
def test_bad_input_gives_one_error_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], config: str, args: list[str], message: str
) -> None:
    cfg = tmp_path / "c.toml"
    cfg.write_text(SMALL + config)
    out = tmp_path / "run"
    code = main(["plan", "dubins", "--config", str(cfg), *args, "--out", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 1
    lines = [line for line in err if "error" in line]
    assert len(lines) == 1 and lines[0].startswith("eatraj plan dubins: error: ")
    assert message in lines[0]
    if "subproblem" in message:
        assert "nominal SCP iteration" in lines[0]
    assert not out.exists() or not any(out.iterdir())  # no partial results
