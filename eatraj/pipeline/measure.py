"""Pipeline stage ``measure``: the perception measurement job over the ``[measure]`` grid.

Writes ``measure/dataset-<hash>/`` (the job's shards, resumable; the hash is that of the
sensor, the ``[measure]`` options and the grid's states) and ``measure/per_state.parquet``;
its summary holds the acceptance and error metrics of :func:`perception.evaluate.summarize`.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from eatraj.pipeline.context import Context, Sensor, job_name
from eatraj.pipeline_config import MeasureStageConfig
from eatraj.stages import Stage


@dataclass(frozen=True)
class MeasureKey:
    """What the measure stage's output depends on (hashed into its key and dataset name)."""

    sensor: Sensor
    measure: MeasureStageConfig


def _run(ctx: Context, stage_dir: Path, results: dict[str, Any]) -> dict[str, Any]:
    from perception.evaluate import per_state, scene_metrics
    from render.grids import states_from_grid
    from render.job import read_rows

    m = ctx.cfg.measure
    states = states_from_grid(m.grid)
    name = job_name("dataset", MeasureKey(ctx.sensor, m), states)
    job = ctx.measurement_job(
        states, m.samples_per_state, m.root_seed, m.shard_size, stage_dir / name
    )
    rows = read_rows(job.out)
    r = np.linalg.norm(states[:, :3], axis=1)
    per_state(rows).reset_index().to_parquet(stage_dir / "per_state.parquet", index=False)
    metrics = scene_metrics(rows, m.range_edges_m, ctx.cfg.scene)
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


def stage(ctx: Context) -> Stage:
    """The measure stage of ``ctx`` (see the module docstring)."""
    return Stage("measure", MeasureKey(ctx.sensor, ctx.cfg.measure), lambda d, r: _run(ctx, d, r))
