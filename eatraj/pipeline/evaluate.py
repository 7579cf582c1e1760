"""Pipeline stage ``evaluate``: the observer along every plan, two measurement sources.

For each plan ``X: [T+1, 6]``, ``U: [T, 3]`` of ``plan/trajectories.parquet`` the Luenberger
observer (:mod:`eatraj.closed_loop`) runs on measurements drawn (a) uniformly from the
envelope's output sets ``B(h(x_t), Lambda(x_t))`` (``envelope_rollouts`` roll-outs) and (b) by
the perception pipeline in the loop: the measurement job on the plans' nodes, one sample per
roll-out (``perception_rollouts``), in ``evaluate/perception-<hash>/``. Writes
``evaluate/series.parquet`` (error and covariance over time per plan and source) and
``evaluate/measurements.parquet`` (every perception measurement with ``Lambda`` at its state);
its summary holds per-plan scalars, each plan's mean error against the smallest ``lambda_obs``
and the share of accepted measurements inside the predicted set.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from eatraj import closed_loop
from eatraj.outputs import RunWriter
from eatraj.pipeline.context import Context, Sensor, job_name, keep_only
from eatraj.pipeline_config import EvaluateStageConfig
from eatraj.stages import Stage
from eatraj.trajectories import read_trajectories

SOURCES = ("envelope", "perception")
"""(a) measurements from the envelope's output sets, (b) perception in the loop."""


@dataclass(frozen=True)
class EvaluateKey:
    """What the evaluate stage computes with, besides the plans (chained key)."""

    sensor: Sensor
    evaluate: EvaluateStageConfig


def _check_envelope_on_plans(env: Any, lambdas: list[float], Xs: list[np.ndarray]) -> None:
    for lam, X in zip(lambdas, Xs, strict=True):
        sizes = env(X)
        if np.min(sizes) < 0:
            t = int(np.argmin(sizes))
            raise ValueError(
                f"the envelope is negative ({sizes[t]:.3g} m) at node {t} of the lambda_obs = "
                f"{lam:g} plan; it is not a set size there (let the measure grid cover the plans)"
            )


def _series(lam: float, source: str, t: np.ndarray, loop: closed_loop.ClosedLoop) -> pd.DataFrame:
    """Error and covariance over time ``t: [T+1]`` of one plan and source."""
    return pd.DataFrame(
        {
            "lambda_obs": lam,
            "source": source,
            "t": t,
            "err_mean": loop.stats.err_mean,
            "err_max": loop.stats.err_max,
            "cov_trace": loop.stats.cov_trace,
        }
    )


def _node_frame(
    rows: pd.DataFrame, lambdas: list[float], nodes: int, dt: float, Lambda_rows: np.ndarray
) -> pd.DataFrame:
    """Every perception measurement with its plan, time and ``Lambda`` at its true state."""
    s = rows["state_index"].to_numpy(int)
    return pd.DataFrame(
        {
            "lambda_obs": np.asarray(lambdas)[s // nodes],
            "t": (s % nodes) * dt,
            "ok": rows["ok"].to_numpy(bool),
            "z_norm": rows["z_norm"].to_numpy(float),
            "Lambda": Lambda_rows,
            "range_m": rows["range_m"].to_numpy(float),
            "sun_angle_rad": rows["sun_angle_rad"].to_numpy(float),
        }
    )


def _comparisons(lambdas: list[float], by_run: dict[str, list]) -> dict[str, list[dict]]:
    """Each plan's mean error against the smallest ``lambda_obs``'s, per source."""
    base = int(np.argmin(lambdas))
    return {
        source: [
            {"lambda_obs": lambdas[k], "baseline_lambda_obs": lambdas[base]}
            | closed_loop.compare_mean_errors(loops[k], loops[base])
            for k in range(len(lambdas))
            if k != base
        ]
        for source, loops in by_run.items()
    }


def _perception_job(ctx: Context, stage_dir: Path, states: np.ndarray) -> tuple[str, Any]:
    """Run (or resume) the perception job on the plans' nodes ``states: [K (T+1), 6]``."""
    ev = ctx.cfg.evaluate
    name = job_name("perception", EvaluateKey(ctx.sensor, ev), states)
    keep_only(stage_dir, {name})
    job = ctx.measurement_job(
        states, ev.perception_rollouts, ev.seed, ev.shard_size, stage_dir / name
    )
    return name, job


def _run(ctx: Context, stage_dir: Path, results: dict[str, Any]) -> dict[str, Any]:
    from envelope.envelope_file import load_envelope
    from planner.cw import ClohessyWiltshire
    from planner.observer import sample_measurements
    from planner.sensors import QuadraticSensor
    from render.job import read_rows

    ev, scenario = ctx.cfg.evaluate, ctx.scenario
    runs = read_trajectories(ctx.out / "plan" / "trajectories.parquet")
    lambdas = [r.labels["lambda_obs"] for r in runs]
    env = load_envelope(ctx.out / results["envelope"]["envelope_file"], state_dim=6)
    _check_envelope_on_plans(env, lambdas, [r.X for r in runs])
    model = ClohessyWiltshire(scenario.dt, scenario.mean_motion)
    name, job = _perception_job(ctx, stage_dir, closed_loop.node_states([r.X for r in runs]))
    rows = read_rows(job.out)
    nodes = len(runs[0].X)
    Y_b = closed_loop.measurements_from_rows(rows, len(runs), nodes, ev.perception_rollouts)
    Lambda_rows = env(rows[[f"x{i}" for i in range(6)]].to_numpy(float))
    plan_of_row = rows["state_index"].to_numpy(int) // nodes
    sensor_a = QuadraticSensor.from_envelope(env)
    by_run: dict[str, list] = {source: [] for source in SOURCES}
    series, per_plan = [], []
    for k, run in enumerate(runs):
        Y_a = sample_measurements(model, sensor_a, run.X, ev.envelope_rollouts, ev.seed, k)
        entry: dict[str, Any] = {"lambda_obs": lambdas[k]}
        for source, Y in zip(SOURCES, (Y_a, Y_b[k]), strict=True):
            loop = closed_loop.observe(model, run.X, run.U, Y)
            by_run[source].append(loop)
            entry[source] = loop.scalars()
            series.append(_series(lambdas[k], source, run.t, loop))
        in_plan = plan_of_row == k
        entry["inside"] = closed_loop.inside_share(rows[in_plan], Lambda_rows[in_plan])
        per_plan.append(entry)
    with RunWriter(stage_dir) as writer:
        pd.concat(series).to_parquet(writer.path("series.parquet"), index=False)
        frame = _node_frame(rows, lambdas, nodes, scenario.dt, Lambda_rows)
        frame.to_parquet(writer.path("measurements.parquet"), index=False)
    return {
        "plans": per_plan,
        "comparison": _comparisons(lambdas, by_run),
        "inside": closed_loop.inside_share(rows, Lambda_rows),
        "perception_job": f"evaluate/{name}",
        "job_seconds": job.seconds,
        "worker_seconds": job.worker_seconds,
    }


def stage(ctx: Context) -> Stage:
    """The evaluate stage of ``ctx`` (see the module docstring)."""
    key = EvaluateKey(ctx.sensor, ctx.cfg.evaluate)
    return Stage("evaluate", key, lambda d, r: _run(ctx, d, r))
