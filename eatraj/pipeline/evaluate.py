"""Pipeline stage ``evaluate``: every plan flown in closed loop, two measurement sources.

``mode = "closed_loop"`` (default; docs/closed-loop.md): each plan ``X: [T+1, 6]``,
``U: [T, 3]`` of ``plan/trajectories.parquet`` is flown by :mod:`planner.closed_loop` (truth
with the disturbances of ``[evaluate.loop.disturbances]``, the estimator of ``[evaluate.loop]``
on the measurements, the tracking LQR on the estimate) with (a) measurements uniform in the
envelope's output sets at the true state (``loop_envelope_rollouts``) and (b) the rendered
sensor at the true state (``perception_rollouts``): the loop runs step-synchronously, all
roll-outs of all plans rendered at node ``t`` as one batch on a persistent pool
(:class:`perception.rendered_sensor.RenderedMeasure`). Both sources use the same disturbance streams
per plan (run index ``k``). With the gated Kalman filter an ungated one runs alongside on the
same measurements and commands (it does not steer), for the max error with and without gating.
With ``replan_interval`` (off by default) every roll-out of both sources re-solves its plan from
its estimate every that many nodes (:mod:`planner.replan`; the cost per replan in its metrics).
Writes ``evaluate/series.parquet`` (per plan, source and node: error mean / max, covariance
trace, NEES, distance to the keep-out sphere), ``evaluate/terminal.parquet`` (every roll-out's
terminal deviation from the plan's end), ``evaluate/measurements.parquet`` (every rendered
measurement with ``Lambda`` at its true state); its summary holds per plan the simulator's
metrics (``closed_loop``), the replay-compatible scalars, and the comparisons against the
smallest ``lambda_obs`` (mean estimation error and terminal position error).

``mode = "replay"`` (the earlier evaluation): for each plan ``X: [T+1, 6]``, ``U: [T, 3]`` of ``plan/trajectories.parquet`` the Luenberger
observer (:mod:`planner.evaluation`) runs on measurements drawn (a) uniformly from the
envelope's output sets ``B(h(x_t), Lambda(x_t))`` (``envelope_rollouts`` roll-outs) and (b) by
the perception pipeline in the loop: the measurement job on the plans' nodes, one sample per
roll-out (``perception_rollouts``), in ``evaluate/perception-<hash>/``. Writes
``evaluate/series.parquet`` (error and covariance over time per plan and source) and
``evaluate/measurements.parquet`` (every perception measurement with ``Lambda`` at its state);
its summary holds per-plan scalars, each plan's mean error against the smallest ``lambda_obs``
and the share of accepted measurements inside the predicted set.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from eatraj.pipeline.context import Context, Sensor, job_name
from eatraj.pipeline_config import EvaluateStageConfig
from eatraj.stages import Stage
from planner import evaluation
from planner import evaluation_tables as tables
from planner.trajectories import read_trajectories
from render.outputs import RunWriter


@dataclass(frozen=True)
class EvaluateKey:
    """What the evaluate stage computes with, besides the plans (chained key)."""

    sensor: Sensor
    evaluate: EvaluateStageConfig


def _perception_job(ctx: Context, stage_dir: Path, states: np.ndarray) -> tuple[str, Any]:
    """Run (or resume) the perception job on the plans' nodes ``states: [K (T+1), 6]``."""
    ev = ctx.cfg.evaluate
    name = job_name("perception", EvaluateKey(ctx.sensor, ev), states)
    job = ctx.measurement_job(
        states, ev.perception_rollouts, ev.seed, ev.shard_size, stage_dir / name
    )
    return name, job


def _plans(ctx: Context, results: dict[str, Any]) -> tuple[list, list[float], Any, Any]:
    """The plan stage's runs, their ``lambda_obs``, the learned envelope (checked positive along
    every plan) and the CW model of the scenario: what both evaluate modes start from."""
    from envelope.envelope_file import load_envelope
    from planner.cw import ClohessyWiltshire

    scenario = ctx.scenario
    runs = read_trajectories(ctx.out / "plan" / "trajectories.parquet")
    lambdas = [r.labels["lambda_obs"] for r in runs]
    env = load_envelope(ctx.out / results["envelope"]["envelope_file"], state_dim=6)
    tables.check_envelope_on_plans(env, lambdas, [r.X for r in runs])
    return runs, lambdas, env, ClohessyWiltshire(scenario.dt, scenario.mean_motion)


def _run(ctx: Context, stage_dir: Path, results: dict[str, Any]) -> dict[str, Any]:
    from planner.sensors import QuadraticSensor
    from render.job import read_rows

    ev, scenario = ctx.cfg.evaluate, ctx.scenario
    runs, lambdas, env, model = _plans(ctx, results)
    name, job = _perception_job(ctx, stage_dir, evaluation.node_states([r.X for r in runs]))
    rows = read_rows(job.out)
    nodes = len(runs[0].X)
    Y_b = evaluation.measurements_from_rows(rows, len(runs), nodes, ev.perception_rollouts)
    Lambda_rows = env(rows[[f"x{i}" for i in range(6)]].to_numpy(float))
    sensor = QuadraticSensor.from_envelope(env)
    source_a = (sensor, ev.envelope_rollouts, ev.seed)
    per_plan, series, by_run = tables.replay_entries(
        model, runs, lambdas, source_a, Y_b, rows, Lambda_rows
    )
    with RunWriter(stage_dir) as writer:
        pd.concat(series).to_parquet(writer.path("series.parquet"), index=False)
        frame = tables.measurement_frame(rows, lambdas, nodes, scenario.dt, Lambda_rows)
        frame.to_parquet(writer.path("measurements.parquet"), index=False)
    return {
        "mode": "replay",
        "plans": per_plan,
        "comparison": tables.against_baseline(lambdas, by_run, evaluation.compare_mean_errors),
        "inside": evaluation.inside_share(rows, Lambda_rows),
        "perception_job": f"evaluate/{name}",
        "job_seconds": job.seconds,
        "worker_seconds": job.worker_seconds,
    }


def fly_rendered(ctx: Context, flights: list, nodes: int) -> tuple[pd.DataFrame, dict[str, Any]]:
    """Fly ``flights`` with the rendered sensor (b); returns its rows and timings."""
    import time

    from perception.measure import MeasureTask
    from perception.rendered_sensor import RENDERED_COLUMNS, RenderedMeasure
    from planner.closed_loop import fly
    from render.batch import BatchRunner

    cfg, ev = ctx.cfg, ctx.cfg.evaluate
    task = MeasureTask(str(cfg.model_path), cfg.scene, cfg.pnp, cfg.detector)
    task.check_states(np.concatenate([f.Xbar for f in flights]))
    start, cpu_start = time.perf_counter(), time.process_time()
    runner = BatchRunner(
        task, cfg.engine, cfg.workers, cfg.scheduler, ev.chunk_size, RENDERED_COLUMNS
    )
    with runner:
        opened = time.perf_counter()
        sensor = RenderedMeasure(runner, len(flights), ev.perception_rollouts, nodes, ev.seed)
        fly(flights, sensor)
    seconds = time.perf_counter() - start
    return sensor.rows(), {
        "job_seconds": seconds,
        "pool_start_seconds": opened - start,
        "worker_seconds": runner.worker_seconds,
        "worker_cpu_seconds": runner.worker_cpu_seconds,
        "cpu_seconds": time.process_time() - cpu_start,
        "rendered": runner.items,
        "seconds_per_measurement": seconds / max(runner.items, 1),
    }


def _replanner(ctx: Context, env: Any, results: dict[str, Any]) -> Any:
    """The remaining-horizon problems of ``[evaluate] replan_interval`` (:mod:`planner.replan`)
    with the plan stage's scenario, SCvx settings, loop and sensor error model (the chance
    margin's, when the scenario has ``keepout_delta``: the one the plan stage calibrated, from
    its summary's ``sensor_error``); ``None`` when replanning is off."""
    ev, scenario = ctx.cfg.evaluate, ctx.scenario
    if ev.replan_interval is None:
        return None
    from planner.replan import Replanner

    options: dict[str, Any] = {"settings": ctx.cfg.plan.scvx, "loop": ev.loop}
    if scenario.keepout_delta is not None:
        options["sensor_error"] = _sensor_error(results)
    return Replanner(scenario, env, **options)


def _sensor_error(results: dict[str, Any]) -> Any:
    """The rendered sensor's error model the plan stage calibrated (its summary's
    ``sensor_error``; :class:`planner.sensor_error.RadialError`)."""
    from planner.sensor_error import RadialError

    return RadialError(**results["plan"]["sensor_error"])


def _flights(
    ctx: Context,
    runs: list,
    lambdas: list[float],
    model: Any,
    sensor: Any,
    rollouts: int,
    replanner: Any,
    noise: Any,
) -> list:
    """One :class:`planner.closed_loop.Flight` of ``rollouts`` per plan (run index ``k``); with
    ``[evaluate.loop] filter_noise = "calibrated"`` the filter's measurement covariance is
    ``noise`` (:class:`planner.sensor_error.RadialError`), or the ball model where ``noise`` is
    ``None``."""
    from planner.closed_loop import Flight

    ev = ctx.cfg.evaluate
    loop = ev.loop if noise is not None else dataclasses.replace(ev.loop, filter_noise="ball")
    shadow = loop.estimator == "kalman" and loop.gate_probability is not None
    return [
        Flight(
            model,
            r.X,
            r.U,
            sensor,
            loop,
            rollouts,
            ev.seed,
            k,
            ctx.scenario.keepout_radius,
            shadow,
            None if replanner is None else replanner.policy(lam, ev.replan_interval),
            noise,
        )
        for k, (r, lam) in enumerate(zip(runs, lambdas, strict=True))
    ]


def _fly_envelope(ctx: Context, flights: list, sensor: Any, nodes: int) -> None:
    """Fly ``flights`` with measurements (a) from the envelope's sets at the true state."""
    from planner.closed_loop import EnvelopeMeasure, fly, stacked

    ev = ctx.cfg.evaluate
    R = ev.loop_envelope_rollouts
    measure = [EnvelopeMeasure(sensor, R, nodes, ev.seed, k) for k in range(len(flights))]
    fly(flights, stacked(measure, [R] * len(flights)))


def _run_closed_loop(ctx: Context, stage_dir: Path, results: dict[str, Any]) -> dict[str, Any]:
    from planner.sensors import QuadraticSensor

    ev = ctx.cfg.evaluate
    runs, lambdas, env, model = _plans(ctx, results)
    sensor = QuadraticSensor.from_envelope(env)
    replanner = _replanner(ctx, env, results)
    nodes = len(runs[0].X)
    # The envelope's measurements are uniform in its balls: the ball model is their covariance;
    # the calibrated model is the rendered sensor's.
    noise = _sensor_error(results) if ev.loop.filter_noise == "calibrated" else None
    flown = {
        source: _flights(ctx, runs, lambdas, model, sensor, R, replanner, n)
        for source, R, n in zip(
            tables.SOURCES,
            (ev.loop_envelope_rollouts, ev.perception_rollouts),
            (None, noise),
            strict=True,
        )
    }
    _fly_envelope(ctx, flown["envelope"], sensor, nodes)
    rows, timing = fly_rendered(ctx, flown["perception"], nodes)
    Lambda_rows = env(rows[[f"x{i}" for i in range(6)]].to_numpy(float))
    metrics = {s: [f.metrics() for f in fs] for s, fs in flown.items()}
    times = [r.t for r in runs]
    per_plan, series, terminal = tables.closed_loop_entries(
        times, lambdas, flown, metrics, rows, Lambda_rows
    )
    with RunWriter(stage_dir) as writer:
        pd.concat(series).to_parquet(writer.path("series.parquet"), index=False)
        pd.concat(terminal).to_parquet(writer.path("terminal.parquet"), index=False)
        frame = tables.measurement_frame(rows, lambdas, nodes, ctx.scenario.dt, Lambda_rows)
        frame.to_parquet(writer.path("measurements.parquet"), index=False)
    return {
        "mode": "closed_loop",
        "plans": per_plan,
        "comparison": tables.against_baseline(lambdas, metrics, tables.compare_estimation),
        "closed_loop_comparison": tables.against_baseline(lambdas, metrics, tables.compare_loop),
        "inside": evaluation.inside_share(rows, Lambda_rows),
        "estimator": ev.loop.estimator,
        "gate_probability": ev.loop.gate_probability,
        "replan_interval": ev.replan_interval,
        **timing,
    }


def stage(ctx: Context) -> Stage:
    """The evaluate stage of ``ctx`` (see the module docstring)."""
    key = EvaluateKey(ctx.sensor, ctx.cfg.evaluate)
    run = _run_closed_loop if ctx.cfg.evaluate.mode == "closed_loop" else _run
    return Stage("evaluate", key, lambda d, r: run(ctx, d, r))
