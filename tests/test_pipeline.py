"""`eatraj pipeline`: the tiny chain end to end with the shipped model, resume, --from, bad input,
and the closed-loop wiring (rows -> measurements -> observer)."""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from _tiny_data import config_error, error_line

from eatraj.cli import main
from eatraj.pipeline import STAGES
from planner import evaluation
from planner.cw import ClohessyWiltshire

TINY = Path(__file__).resolve().parents[1] / "data" / "configs" / "pipeline_tiny.toml"
ROW_KEYS = {
    "lambda_obs",
    "final_sun_angle_deg",
    "fuel",
    "D_lower",
    "envelope_mean_error",
    "envelope_max_error",
    "perception_mean_error",
    "perception_mean_error_se",
    "perception_max_error",
    "perception_inside_share",
}


def _config(tmp_path: Path, replace: dict[str, str] | None = None) -> Path:
    text = TINY.read_text()
    for old, new in (replace or {}).items():
        assert old in text
        text = text.replace(old, new)
    path = tmp_path / "pipeline.toml"
    path.write_text(text)
    return path


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("pipeline") / "run"
    assert main(["pipeline", "--config", str(TINY), "--out", str(out)]) == 0
    return out


def _summary(out: Path) -> dict:
    return json.loads((out / "summary.json").read_text())


def test_tiny_pipeline_writes_report_and_summary(tiny_run: Path) -> None:
    summary = _summary(tiny_run)
    assert summary["version"] and summary["config"]["plan"]["scenario"]["nodes"] == 16
    assert list(summary["stages"]) == STAGES
    assert all(not s["skipped"] and s["seconds"] > 0 for s in summary["stages"].values())
    rows = summary["per_lambda_obs"]
    assert [r["lambda_obs"] for r in rows] == [0.0, 1.0, 2.0, 3.0]
    assert all(ROW_KEYS <= set(r) for r in rows)
    assert all(r["fuel"] >= 0 and 0 <= r["final_sun_angle_deg"] <= 180 for r in rows)
    inside = summary["inside"]
    assert inside["n_measurements"] == 4 * 16 * 3
    assert 0 <= inside["inside_share"] <= 1 and inside["n_accepted"] > 0
    assert [c["lambda_obs"] for c in summary["comparison"]["perception"]] == [1.0, 2.0, 3.0]
    md = (tiny_run / "report" / "report.md").read_text()
    assert "| lambda_obs | converged | final Sun angle (deg)" in md
    assert "have ||z|| <= Lambda(x)" in md and "lambda_obs = 3: mean error" in md
    assert "Verdict: lambda_obs = 3 " in md and "what the envelope predicts" in md
    for name in ("trajectories", "envelope", "measurements", "errors", "scvx_history"):
        assert f"({name}.png)" in md and (tiny_run / "report" / f"{name}.png").is_file()
    for name in ("terminal_dispersion", "keepout_distance", "error_nees"):  # closed loop
        assert f"({name}.png)" in md and (tiny_run / "report" / f"{name}.png").is_file()
    assert "## Closed-loop guidance" in md and "Innovation gate" in md
    page = (tiny_run / "report" / "report.html").read_text()
    assert page.count("data:image/png;base64,") == 8 and ".png" not in page
    series = pd.read_parquet(tiny_run / "evaluate" / "series.parquet")
    assert set(series["source"]) == {"envelope", "perception"} and len(series) == 2 * 4 * 16


def test_rerun_skips_every_stage(tiny_run: Path, capsys: pytest.CaptureFixture) -> None:
    before = (tiny_run / "report" / "report.html").stat().st_mtime_ns
    assert main(["pipeline", "--config", str(TINY), "--out", str(tiny_run)]) == 0
    summary = _summary(tiny_run)
    assert all(s["skipped"] and s["seconds"] == 0 for s in summary["stages"].values())
    assert all(s["seconds_when_run"] > 0 for s in summary["stages"].values())
    assert (tiny_run / "report" / "report.html").stat().st_mtime_ns == before
    assert "measure   skipped" in capsys.readouterr().out


def test_from_stage_reruns_from_it_with_the_same_numbers(tiny_run: Path, tmp_path: Path) -> None:
    out = tmp_path / "run"
    shutil.copytree(tiny_run, out)
    before = _summary(out)["per_lambda_obs"]
    assert main(["pipeline", "--config", str(TINY), "--out", str(out), "--from", "evaluate"]) == 0
    summary = _summary(out)
    assert [summary["stages"][s]["skipped"] for s in STAGES] == [True, True, True, False, False]
    assert summary["per_lambda_obs"] == before  # same seeds, same numbers (closed loop)


def test_replay_mode_resumes_its_job(tiny_run: Path, tmp_path: Path) -> None:
    out = tmp_path / "run"
    shutil.copytree(tiny_run, out)
    cfg = _config(tmp_path, {"[evaluate]\n": '[evaluate]\nmode = "replay"\n'})
    assert main(["pipeline", "--config", str(cfg), "--out", str(out)]) == 0
    assert _summary(out)["stages"]["evaluate"]["skipped"] is False  # the mode is in the key
    shards = {p: p.stat().st_mtime_ns for p in (out / "evaluate").glob("perception-*/shard-*")}
    before = _summary(out)["per_lambda_obs"]
    assert main(["pipeline", "--config", str(cfg), "--out", str(out), "--from", "evaluate"]) == 0
    assert shards and {p: p.stat().st_mtime_ns for p in shards} == shards
    assert _summary(out)["per_lambda_obs"] == before


def test_bad_input_stops_at_its_stage_and_keeps_earlier_outputs(
    tiny_run: Path, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    out = tmp_path / "run"
    shutil.copytree(tiny_run, out)
    kept = {s: (out / s / "stage.json").read_text() for s in ("measure", "envelope")}
    cfg = _config(
        tmp_path, {"[plan.scenario]\n": "[plan.scenario]\nx0 = [5.0, 2.0, 1.0, 0, 0, 0]\n"}
    )
    line = error_line(["pipeline", "--config", cfg, "--out", out], capsys)
    assert line.startswith("eatraj pipeline: error: stage plan: initial position")
    assert "keep-out sphere" in line
    assert {s: (out / s / "stage.json").read_text() for s in kept} == kept
    assert not (out / "plan" / "stage.json").exists() and not (out / "summary.json").exists()


def test_bad_grid_stops_at_measure(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    cfg = _config(tmp_path, {"range_m = [10.0, 25.0]": "range_m = [1.0, 25.0]"})
    line = error_line(["pipeline", "--config", cfg, "--out", tmp_path / "run"], capsys)
    assert line.startswith("eatraj pipeline: error: stage measure: ")


@pytest.mark.parametrize(
    ("line", "key"),
    [
        ('mode = "open_loop"\n', "evaluate.mode"),
        ('[evaluate.loop]\nestimator = "ekf"\n', "evaluate.loop.estimator"),
        ("replan_interval = 0\n", "replan_interval"),
        (
            "[evaluate.loop.disturbances]\naccel_sigma = -1e-6\n",
            "evaluate.loop.disturbances: accel_sigma",
        ),
        (
            "[evaluate.loop.disturbances]\nP0 = [[1, 0, 0, 0, 0, 0], [0, 1, 0, 0, 0, 0], "
            "[0, 0, 1, 0, 0, 0], [0, 0, 0, 1, 0, 0], [0, 0, 0, 0, 1, 0], [0, 0, 0, 0, 0, -1]]\n",
            "evaluate.loop.disturbances: P0 must be positive semidefinite",
        ),
    ],
)
def test_bad_closed_loop_config_names_the_key(
    tiny_run: Path, tmp_path: Path, capsys: pytest.CaptureFixture, line: str, key: str
) -> None:
    out = tmp_path / "run"
    shutil.copytree(tiny_run, out)
    kept = {s: (out / s / "stage.json").read_text() for s in STAGES}
    text = TINY.read_text().replace("[report]\n", line + "\n[report]\n")
    cfg = tmp_path / "bad.toml"
    cfg.write_text(text)
    assert key in error_line(["pipeline", "--config", cfg, "--out", out], capsys)
    assert {s: (out / s / "stage.json").read_text() for s in STAGES} == kept


def test_replanning_in_the_evaluate_stage(tiny_run: Path, tmp_path: Path) -> None:
    out = tmp_path / "run"
    shutil.copytree(tiny_run, out)
    kept = {s: (out / s / "stage.json").read_text() for s in ("measure", "envelope", "plan")}
    line = "replan_interval = 5\nloop_envelope_rollouts = 2\nperception_rollouts = 2\n"
    cfg = _config(tmp_path, {"perception_rollouts = 3\n": line})
    assert main(["pipeline", "--config", str(cfg), "--out", str(out), "--from", "evaluate"]) == 0
    assert {s: (out / s / "stage.json").read_text() for s in kept} == kept
    summary = json.loads((out / "evaluate" / "stage.json").read_text())["summary"]
    assert summary["replan_interval"] == 5
    for plan in summary["plans"]:
        for source in ("envelope", "perception"):
            m = plan["closed_loop"][source]
            assert m["replan_interval"] == 5 and m["replans"] == 2 * 2  # t = 5, 10; 2 roll-outs
            assert m["replan_iterations_max"] >= 1 and 0 < m["replan_adopted_share"] <= 1


def test_the_calibrated_filter_noise_in_the_evaluate_stage(tiny_run: Path, tmp_path: Path) -> None:
    """``filter_noise = "calibrated"``: the plan stage calibrates the sensor's error model (with
    or without a chance margin), the rendered flights' filter uses it, the envelope's keep the
    ball (their filter's NEES is that of a ball filter on ball measurements)."""
    out = tmp_path / "run"
    shutil.copytree(tiny_run, out)
    cfg = _config(
        tmp_path, {"[report]": '[evaluate.loop]\nfilter_noise = "calibrated"\n\n[report]'}
    )
    assert main(["pipeline", "--config", str(cfg), "--out", str(out), "--from", "plan"]) == 0
    plan = json.loads((out / "plan" / "stage.json").read_text())["summary"]
    assert plan["sensor_error"] is not None and plan["sensor_error"]["lateral_var"] < 0.2
    ball = json.loads((tiny_run / "evaluate" / "stage.json").read_text())["summary"]["plans"]
    cal = json.loads((out / "evaluate" / "stage.json").read_text())["summary"]["plans"]
    for b, c in zip(ball, cal, strict=True):
        rendered = [p["closed_loop"]["perception"]["nees_mean"] for p in (b, c)]
        assert rendered[0] != rendered[1]
        lo, hi = c["closed_loop"]["envelope"]["nees_band_95"]
        assert lo < c["closed_loop"]["envelope"]["nees_mean"] < hi


def test_bad_config_names_the_key(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    cfg = _config(tmp_path, {"[measure]\n": "[measure]\nsamples = 3\n"})
    out = tmp_path / "run"
    assert main(["pipeline", "--config", str(cfg), "--out", str(out)]) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("eatraj pipeline: error: unknown config key 'measure.samples'")
    assert not out.exists()
    cfg = _config(tmp_path, {"[envelope]\n": '[envelope]\ndata = "somewhere"\n'})
    assert main(["pipeline", "--config", str(cfg), "--out", str(out)]) == 1
    assert "unknown config key 'envelope.data'" in capsys.readouterr().err


def test_declared_mirror_must_hold_for_the_sun(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    # A Sun with a z component breaks the mirror in z that the default envelope imposes.
    line = config_error(
        ["pipeline"], "[scene.sun]\ndirection = [-1.0, 0.0, 0.5]\n", tmp_path, capsys
    )
    assert "envelope.symmetry: a mirror in z needs the Sun" in line
    cfg = tmp_path / "sun.toml"
    cfg.write_text('[scene.sun]\ndirection = [-1.0, 0.0, 0.5]\n[envelope]\nsymmetry = ["y"]\n')
    from eatraj.config import resolve
    from eatraj.pipeline_config import PipelineConfig

    assert resolve(PipelineConfig, cfg).envelope.symmetry == ["y"]


@pytest.mark.slow
def test_dask_engine_gives_the_same_numbers(tiny_run: Path, tmp_path: Path) -> None:
    out = tmp_path / "dask"
    args = ["pipeline", "--config", str(TINY), "--out", str(out), "--engine", "dask"]
    assert main([*args, "--workers", "2"]) == 0
    assert _summary(out)["per_lambda_obs"] == _summary(tiny_run)["per_lambda_obs"]


# ----------------------------------------------------------------- closed-loop wiring


def _rows(n_plans: int, nodes: int, rollouts: int, X: np.ndarray, rng) -> pd.DataFrame:
    s, r = np.divmod(np.arange(n_plans * nodes * rollouts), rollouts)
    x = np.tile(X, (n_plans, 1))[s]
    z = 0.01 * rng.standard_normal((s.size, 3))
    ok = rng.random(s.size) > 0.2
    y = np.where(ok[:, None], x[:, :3] + z, np.nan)
    frame = pd.DataFrame({"state_index": s, "sample_index": r, "ok": ok})
    frame[["y0", "y1", "y2"]] = y
    frame["z_norm"] = np.where(ok, np.linalg.norm(z, axis=1), np.nan)
    return frame.sample(frac=1.0, random_state=0)  # order must not matter


def test_measurements_from_rows_maps_nodes_and_rollouts() -> None:
    rng = np.random.default_rng(0)
    X = np.column_stack([np.linspace(20, 10, 5), np.ones((5, 2)), np.zeros((5, 3))])
    rows = _rows(2, 5, 4, X, rng)
    Y = evaluation.measurements_from_rows(rows, 2, 5, 4)
    assert Y.shape == (2, 4, 5, 3)
    first = rows.sort_index().iloc[7]  # plan 0, node 1, roll-out 3
    assert first["state_index"] == 1 and first["sample_index"] == 3
    np.testing.assert_array_equal(Y[0, 3, 1], first[["y0", "y1", "y2"]].to_numpy(float))
    assert np.isnan(Y).any(axis=-1).sum() == (~rows["ok"]).sum()
    with pytest.raises(ValueError, match="expected 2 plans x 5 nodes x 4 roll-outs"):
        evaluation.measurements_from_rows(rows.iloc[1:], 2, 5, 4)


def test_observer_on_exact_measurements_has_no_error_and_missing_ones_count() -> None:
    model = ClohessyWiltshire(2.0)
    U = np.full((30, 3), 1e-3)
    X = model.rollout(np.array([15.0, 5.0, 2.0, 0.0, -0.1, 0.0]), U)
    Y = np.broadcast_to(X[:, :3], (3, 31, 3)).copy()
    Y[1, 4:9] = np.nan
    loop = evaluation.observe(model, X, U, Y)
    assert loop.stats.max_error < 1e-9 and loop.missing == pytest.approx(5 / 93)
    noisy = evaluation.observe(
        model, X, U, Y + 0.05 * np.random.default_rng(1).normal(size=Y.shape)
    )
    assert noisy.scalars()["mean_error"] > 1e-3
    cmp = evaluation.compare_mean_errors(loop, noisy)
    assert cmp["difference"] > 0 and cmp["lower_by_more_than_se"]


def test_inside_share_counts_accepted_measurements() -> None:
    rows = pd.DataFrame({"ok": [True, True, False, True], "z_norm": [0.1, 0.3, np.nan, 0.2]})
    share = evaluation.inside_share(rows, np.array([0.2, 0.2, 0.2, 0.2]))
    assert share == {
        "n_measurements": 4,
        "n_accepted": 3,
        "acceptance": 0.75,
        "inside_share": pytest.approx(2 / 3),
        "n_outside": 1,
    }


def test_shipped_default_config_is_the_embedded_default() -> None:
    from eatraj.config import resolve
    from eatraj.pipeline_config import PipelineConfig

    path = TINY.with_name("pipeline_default.toml")
    assert resolve(PipelineConfig, path) == PipelineConfig()


def test_a_partial_table_keeps_the_pipelines_defaults_of_that_table() -> None:
    """A ``[plan.scvx]`` table with one key changes that key only: the others keep the
    pipeline's rendezvous SCvx settings (solver RICCATI, tol_step 1e-6), not the generic
    ``SCvxSettings`` defaults; an unknown key in it is still an error naming it."""
    from eatraj.config import ConfigError, build
    from eatraj.pipeline_config import PipelineConfig
    from planner.rendezvous_scenario import RENDEZVOUS_SCVX
    from planner.scvx_settings import SCvxSettings

    cfg = build(PipelineConfig, {"plan": {"scvx": {"max_iterations": 300}}})
    assert cfg.plan.scvx == dataclasses.replace(RENDEZVOUS_SCVX, max_iterations=300)
    assert cfg.plan.scvx.solver != SCvxSettings().solver
    assert cfg.plan.lambda_obs == PipelineConfig().plan.lambda_obs
    with pytest.raises(ConfigError, match="unknown config key 'plan.scvx.iters'"):
        build(PipelineConfig, {"plan": {"scvx": {"iters": 3}}})


@dataclasses.dataclass(frozen=True)
class _Inner:
    a: int = 1
    b: str = "x"


@dataclasses.dataclass(frozen=True)
class _Outer:
    given: _Inner | None = dataclasses.field(default_factory=lambda: _Inner(a=5, b="y"))
    empty: _Inner | None = None


def test_a_partial_table_for_an_optional_settings_field_merges_over_its_default() -> None:
    """A field typed ``Settings | None`` whose default is an instance merges a partial table
    over that instance (not over the type's defaults); a ``None`` default builds the table
    from the type's defaults; a non-table value is still checked against the union."""
    from eatraj.config import ConfigError, build

    cfg = build(_Outer, {"given": {"a": 7}, "empty": {"b": "z"}})
    assert cfg.given == _Inner(a=7, b="y") and cfg.empty == _Inner(a=1, b="z")
    assert build(_Outer, {"given": None}).given is None
    with pytest.raises(ConfigError, match="given"):
        build(_Outer, {"given": 3})
