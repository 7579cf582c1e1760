"""The end-to-end pipeline: measure -> envelope -> plan -> evaluate -> report.

Composition only: each stage calls the stage packages and passes files between them.

1. ``measure``: the measurement job of :mod:`perception.measure` (render, keypoint CNN, PnP) over
   the ``[measure]`` grid, on the render job machinery (:func:`render.job.run_job`; local
   processes or Dask). Dataset in ``measure/dataset-<hash>/``.
2. ``envelope``: ``eatraj envelope fit`` on that dataset (:mod:`eatraj.commands.envelope`) with
   the ``[envelope]`` options; ``envelope/envelope.json`` and its diagnostics (held-out coverage).
3. ``plan``: one SCvx rendezvous plan (:mod:`planner.rendezvous`) per ``lambda_obs`` with the
   learned envelope; ``plan/trajectories.parquet`` and ``plan/plans.json``.
4. ``evaluate``: the observer along every plan driven (a) by measurements drawn from the
   envelope's output sets and (b) by the perception pipeline in the loop (the measurement job
   on the plans' nodes, one sample per roll-out; :mod:`eatraj.closed_loop`).
5. ``report``: ``report/report.md`` and the self-contained ``report/report.html``
   (:mod:`eatraj.pipeline_report`).

Stages are chained by :func:`eatraj.stages.run_chain`: an unchanged stage is skipped, a changed
one reruns with everything after it, and ``from_stage`` forces reruns. The two jobs write into
directories named by the hash of what they compute, so an interrupted job resumes its shards and
a changed one starts fresh. ``workers``, ``engine`` and ``scheduler`` are not part of any key.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from eatraj import closed_loop, pipeline_report
from eatraj.config import config_hash, to_dict
from eatraj.outputs import RunWriter, package_version
from eatraj.pipeline_config import (
    EvaluateStageConfig,
    MeasureStageConfig,
    PipelineConfig,
)
from eatraj.stages import Stage, run_chain
from envelope.envelope_file import QuadraticEnvelope, load_envelope
from perception.options import DetectorConfig, PnPConfig
from planner.rendezvous_scenario import RendezvousScenario
from planner.scvx_settings import SCvxSettings
from render.scene import SceneConfig
from render.target import DEFAULT_TARGET


@dataclass(frozen=True)
class Sensor:
    """What the perception pipeline is: the target and the model (by content), the scene, PnP
    and detector."""

    target_sha256: str
    model_sha256: str
    scene: SceneConfig
    pnp: PnPConfig
    detector: DetectorConfig


@dataclass(frozen=True)
class MeasureKey:
    """What the measure stage's output depends on (hashed into its key and dataset name)."""

    sensor: Sensor
    measure: MeasureStageConfig


@dataclass(frozen=True)
class PlanKey:
    """The plan stage's own settings (the envelope enters through the chained key)."""

    lambda_obs: list[float]
    scenario: RendezvousScenario
    scvx: SCvxSettings


@dataclass(frozen=True)
class EvaluateKey:
    """What the evaluate stage computes with, besides the plans (chained key)."""

    sensor: Sensor
    evaluate: EvaluateStageConfig


def _keep_only(stage_dir: Path, keep: set[str]) -> None:
    """Remove what an earlier run of the stage left in ``stage_dir``, except ``keep``."""
    for entry in stage_dir.iterdir():
        if entry.name in keep:
            continue
        if entry.is_dir():
            shutil.rmtree(entry)
        else:
            entry.unlink()


def _job_name(prefix: str, key: Any, states: np.ndarray) -> str:
    digest = hashlib.sha256(f"{config_hash(key)}:".encode() + states.tobytes()).hexdigest()
    return f"{prefix}-{digest[:12]}"


def _sha256(path: Path, what: str) -> str:
    if not path.is_file():
        raise OSError(f"{what} not found: {path}")
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _run_measurement_job(
    cfg: PipelineConfig, states: np.ndarray, samples: int, seed: int, shard: int, out: Path
) -> Any:
    """The perception measurement job (render, CNN, PnP) on explicit states."""
    from perception.measure import MeasureTask
    from render.job import JobSpec, run_job

    task = MeasureTask(str(cfg.model_path), cfg.scene, cfg.pnp, cfg.detector, keep_images=False)
    spec = JobSpec(states, samples, seed, shard)
    return run_job(task, spec, out, engine=cfg.engine, workers=cfg.workers, scheduler=cfg.scheduler)


def _load_plans(out: Path) -> tuple[list[float], list[np.ndarray], list[np.ndarray]]:
    frame = pd.read_parquet(out / "plan" / "trajectories.parquet")
    lambdas, Xs, Us = [], [], []
    for _, group in frame.groupby("run", sort=True):
        lambdas.append(float(group["lambda_obs"].iloc[0]))
        Xs.append(group[[f"x{i}" for i in range(6)]].to_numpy(float))
        Us.append(group[[f"u{i}" for i in range(3)]].to_numpy(float)[:-1])
    return lambdas, Xs, Us


def _check_envelope_on_plans(env: QuadraticEnvelope, lambdas: list[float], Xs: list) -> None:
    for lam, X in zip(lambdas, Xs, strict=True):
        sizes = env(X)
        if np.min(sizes) < 0:
            t = int(np.argmin(sizes))
            raise ValueError(
                f"the envelope is negative ({sizes[t]:.3g} m) at node {t} of the lambda_obs = "
                f"{lam:g} plan; it is not a set size there (let the measure grid cover the plans)"
            )


def build_stages(cfg: PipelineConfig, out: Path) -> list[Stage]:
    """The stage list for ``cfg`` writing under ``out`` (see the module docstring)."""
    out = Path(out)
    sensor = Sensor(
        _sha256(DEFAULT_TARGET, "target model"),
        _sha256(cfg.model_path, "keypoint model"),
        cfg.scene,
        cfg.pnp,
        cfg.detector,
    )
    scenario = cfg.scenario

    def measure(stage_dir: Path, results: dict) -> dict:
        from perception.evaluate import per_state, summarize
        from render.grids import states_from_grid
        from render.job import read_rows

        states = states_from_grid(cfg.measure.grid)
        m = cfg.measure
        name = _job_name("dataset", MeasureKey(sensor, m), states)
        _keep_only(stage_dir, {name})
        job = _run_measurement_job(
            cfg, states, m.samples_per_state, m.root_seed, m.shard_size, stage_dir / name
        )
        rows = read_rows(job.out)
        r = np.linalg.norm(states[:, :3], axis=1)
        per_state(rows).reset_index().to_parquet(stage_dir / "per_state.parquet", index=False)
        cam = cfg.scene.camera
        metrics = summarize(rows, m.range_edges_m, cam.K, (cam.height, cam.width))
        return {
            "dataset": f"measure/{name}",
            "manifest_hash": job.manifest.get("job_hash"),
            "states": int(states.shape[0]),
            "range_m": [float(r.min()), float(r.max())],
            "samples": job.n_rows,
            "acceptance": metrics["all"]["acceptance"],
            "job_seconds": job.seconds,
            "worker_seconds": job.worker_seconds,
            "metrics": metrics,
        }

    def envelope(stage_dir: Path, results: dict) -> dict:
        from eatraj.commands.envelope import run_fit

        _keep_only(stage_dir, set())
        options = {f.name: getattr(cfg.envelope, f.name) for f in dataclasses.fields(cfg.envelope)}
        options |= {"data": out / results["measure"]["dataset"], "out": stage_dir}
        run_fit(argparse.Namespace(config=None, **options))
        fit = json.loads((stage_dir / "summary.json").read_text())
        name = fit["primary_estimator"]
        diag = fit["estimators"][name]["diagnostics"]
        keys = (
            "coverage_train",
            "coverage_holdout",
            "sample_coverage_train",
            "sample_coverage_holdout",
            "mean_gap_train",
            "max_violation",
            "min_eig_Q",
            "coords",
            "dropped_coords",
        )
        return {
            "estimator": name,
            "envelope_file": "envelope/envelope.json",
            "figure": f"envelope/fit-{name}.png",
            "states": fit["dataset"]["n_states"],
            "rejection_rate": fit["dataset"]["rejection_rate"],
            **{k: diag.get(k) for k in keys},
        }

    def plan(stage_dir: Path, results: dict) -> dict:
        from planner.rendezvous import Rendezvous

        _keep_only(stage_dir, set())
        env = load_envelope(out / results["envelope"]["envelope_file"], state_dim=6)
        problem = Rendezvous(scenario, env, cfg.plan.scvx)
        plans = [problem.plan(lam) for lam in cfg.plan.lambda_obs]
        lo, hi = results["measure"]["range_m"]
        frames, entries = [], []
        for run, p in enumerate(plans):
            U = np.vstack([p.U, np.full((1, 3), np.nan)])
            frame = pd.DataFrame(p.X, columns=[f"x{i}" for i in range(6)])
            frame[[f"u{i}" for i in range(3)]] = U
            frame.insert(0, "t", np.arange(len(p.X)) * scenario.dt)
            frame.insert(0, "lambda_obs", p.lambda_obs)
            frame.insert(0, "run", run)
            frames.append(frame)
            fuel = float(np.linalg.norm(p.U, axis=1).sum())
            ranges = np.linalg.norm(p.X[:, :3], axis=1)
            entry = {k: v for k, v in p.summary().items() if k not in ("history", "mc")}
            entries.append(
                entry
                | {
                    "fuel": fuel,
                    "delta_v_mps": fuel * scenario.dt,
                    "max_range_m": float(ranges.max()),
                    "leaves_measured_ranges": bool(
                        ranges.min() < lo - 1e-6 or ranges.max() > hi + 1e-6
                    ),
                }
            )
        with RunWriter(stage_dir) as writer:
            pd.concat(frames).to_parquet(writer.path("trajectories.parquet"), index=False)
            writer.write_json("plans.json", [p.summary() for p in plans])
        return {"plans": entries}

    def evaluate(stage_dir: Path, results: dict) -> dict:
        from planner.cw import ClohessyWiltshire
        from planner.observer import sample_measurements
        from planner.sensors import QuadraticSensor
        from render.job import read_rows

        ev = cfg.evaluate
        lambdas, Xs, Us = _load_plans(out)
        env = load_envelope(out / results["envelope"]["envelope_file"], state_dim=6)
        _check_envelope_on_plans(env, lambdas, Xs)
        model = ClohessyWiltshire(scenario.dt, scenario.mean_motion)
        sensor_a = QuadraticSensor.from_envelope(env)
        states = closed_loop.node_states(Xs)
        name = _job_name("perception", EvaluateKey(sensor, ev), states)
        _keep_only(stage_dir, {name})
        nodes = len(Xs[0])
        job = _run_measurement_job(
            cfg, states, ev.perception_rollouts, ev.seed, ev.shard_size, stage_dir / name
        )
        rows = read_rows(job.out)
        Y_b = closed_loop.measurements_from_rows(rows, len(Xs), nodes, ev.perception_rollouts)
        Lambda_rows = env(rows[[f"x{i}" for i in range(6)]].to_numpy(float))
        by_run: dict[str, list] = {"envelope": [], "perception": []}
        series, per_plan = [], []
        for k, (lam, X, U) in enumerate(zip(lambdas, Xs, Us, strict=True)):
            Y_a = sample_measurements(model, sensor_a, X, ev.envelope_rollouts, ev.seed, k)
            in_plan = rows["state_index"].to_numpy(int) // nodes == k
            entry: dict[str, Any] = {"lambda_obs": lam}
            for source, Y in (("envelope", Y_a), ("perception", Y_b[k])):
                loop = closed_loop.observe(model, X, U, Y)
                by_run[source].append(loop)
                entry[source] = loop.scalars()
                series.append(
                    pd.DataFrame(
                        {
                            "lambda_obs": lam,
                            "source": source,
                            "t": np.arange(nodes) * scenario.dt,
                            "err_mean": loop.stats.err_mean,
                            "err_max": loop.stats.err_max,
                            "cov_trace": loop.stats.cov_trace,
                        }
                    )
                )
            entry["inside"] = closed_loop.inside_share(rows[in_plan], Lambda_rows[in_plan])
            per_plan.append(entry)
        node_frame = pd.DataFrame(
            {
                "lambda_obs": np.asarray(lambdas)[rows["state_index"].to_numpy(int) // nodes],
                "t": (rows["state_index"].to_numpy(int) % nodes) * scenario.dt,
                "ok": rows["ok"].to_numpy(bool),
                "z_norm": rows["z_norm"].to_numpy(float),
                "Lambda": Lambda_rows,
                "range_m": rows["range_m"].to_numpy(float),
                "sun_angle_rad": rows["sun_angle_rad"].to_numpy(float),
            }
        )
        with RunWriter(stage_dir) as writer:
            pd.concat(series).to_parquet(writer.path("series.parquet"), index=False)
            node_frame.to_parquet(writer.path("measurements.parquet"), index=False)
        base = int(np.argmin(lambdas))
        comparisons = {
            source: [
                {"lambda_obs": lambdas[k], "baseline_lambda_obs": lambdas[base]}
                | closed_loop.compare_mean_errors(loops[k], loops[base])
                for k in range(len(lambdas))
                if k != base
            ]
            for source, loops in by_run.items()
        }
        return {
            "plans": per_plan,
            "comparison": comparisons,
            "inside": closed_loop.inside_share(rows, Lambda_rows),
            "perception_job": f"evaluate/{name}",
            "job_seconds": job.seconds,
            "worker_seconds": job.worker_seconds,
        }

    def report(stage_dir: Path, results: dict) -> dict:
        _keep_only(stage_dir, set())
        return pipeline_report.write_report(out, stage_dir, results, scenario, cfg.report.dpi)

    return [
        Stage("measure", MeasureKey(sensor, cfg.measure), measure),
        Stage("envelope", cfg.envelope, envelope),
        Stage("plan", PlanKey(list(cfg.plan.lambda_obs), scenario, cfg.plan.scvx), plan),
        Stage("evaluate", EvaluateKey(sensor, cfg.evaluate), evaluate),
        Stage("report", cfg.report, report),
    ]


def run_pipeline(cfg: PipelineConfig, out: Path, from_stage: str | None = None) -> dict[str, Any]:
    """Run (or resume) the pipeline into ``out``; write and return ``out/summary.json``.

    Raises
    ------
    ValueError
        For an unknown ``from_stage``; :class:`eatraj.stages.StageError` (a ``ValueError``)
        naming the stage that failed, with the outputs of the earlier stages kept.
    """
    out = Path(out)
    (out / "summary.json").unlink(missing_ok=True)  # it would describe an earlier run
    records = run_chain(build_stages(cfg, out), out, from_stage)
    stages = {
        name: {
            "seconds": 0.0 if rec["skipped"] else rec["seconds"],
            "skipped": rec["skipped"],
            "seconds_when_run": rec["seconds"],
            "key": rec["key"],
        }
        for name, rec in records.items()
    }
    summary = {
        "version": package_version(),
        "config": to_dict(cfg),
        "stages": stages,
        "total_seconds": sum(s["seconds"] for s in stages.values()),
        "report": {"markdown": "report/report.md", "html": "report/report.html"},
        **pipeline_report.headline({name: rec["summary"] for name, rec in records.items()}),
    }
    with RunWriter(out) as writer:
        writer.write_json("summary.json", summary)
    return summary
