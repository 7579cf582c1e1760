"""``eatraj plan dubins``: outputs on a small config, and one clear error line on bad input."""

from __future__ import annotations

import json
from pathlib import Path

import pandas as pd
import pytest

from eatraj.cli import main

SMALL = "rollouts = 300\n[scenario]\nT = 30\n"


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
    assert summary["config"]["scenario"]["T"] == 30 and summary["config"]["gamma"] == [4.0]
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
        ("unknown_key = 1\n", [], "unknown config key 'scenario.unknown_key'"),
        ("", ["--gamma", "-1"], "gamma must be finite and >= 0"),
        ("[scenario.btr]\neps = nan\n", [], "scenario.btr.eps: must be finite"),
        ("[scenario.btr]\nalpha = 0.0\n", [], "scenario.btr: alpha must be > 0, got 0.0"),
        (
            f"Q = {[[(-1.0 if i == j == 0 else float(i == j)) for j in range(6)] for i in range(6)]}\n",
            [],
            "scenario: Q must be positive semidefinite",
        ),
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


def test_readme_lists_the_nested_config_tables() -> None:
    """The README's TOML keys of ``eatraj plan dubins`` are the fields of the nested dataclasses."""
    import dataclasses
    import re
    import typing

    from planner.btr_settings import BTRSettings
    from planner.dubins_scenario import DubinsScenario

    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    text = " ".join(readme.split("### eatraj plan dubins")[1].split("### ")[0].split())
    for table, schema in (("[scenario]", DubinsScenario), ("[scenario.btr]", BTRSettings)):
        listed = re.search(re.escape(f"`{table}`") + r" \([^:]*: ([^)]*)\)", text).group(1)
        names = {re.match(r"\w+", item.strip()).group(0) for item in listed.split(",")}
        hints = typing.get_type_hints(schema)
        nested = {name for name, hint in hints.items() if dataclasses.is_dataclass(hint)}
        assert names | nested == {f.name for f in dataclasses.fields(schema)}, table
