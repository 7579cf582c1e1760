"""``eatraj measure``: the perception map ``y = p(x)`` over a state grid (render + CNN + PnP).

Runs the measurement task (:mod:`perception.measure`) on the render job machinery: the dataset
directory ``--out`` gets ``manifest.json`` and ``shard-*.parquet`` with the measurement columns
of conventions.md (``y0..y2, z0..z2, z_norm, ok, n_inliers, reproj_px``, plus ground truth);
running the same command again resumes it. Images are kept only with ``keep_images = true``.
When the job is complete, ``summary.json`` (acceptance and error statistics, rejection reasons)
and ``per_state.parquet`` (per-state acceptance rate and mean / max ``||z||`` of the accepted
samples) are written next to the shards. The options are
:class:`perception.options.MeasureConfig`.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from eatraj import package_version
from eatraj.config import to_dict
from eatraj.job_options import add_command, resolve_job
from perception.options import MeasureConfig
from perception.shipped import DEFAULT_MODEL
from render.options import job_config
from render.outputs import RunWriter


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``measure`` command."""
    parser = add_command(
        subparsers,
        "measure",
        handler,
        "perception map over a state grid: render, keypoint CNN, PnP",
        "Render every state of a grid (several randomized samples per state), estimate the "
        "relative position with the keypoint CNN and PnP, and write the measurement errors as a "
        "resumable sharded dataset.",
        config="TOML file (docs/perception.md)",
        out="dataset directory",
        job=True,
    )
    parser.add_argument("--model", type=Path, default=None, help="weights file (default: shipped)")


def handler(args: argparse.Namespace) -> int:
    """Resolve the config, check the model, run (or resume) the job, summarise it."""
    from perception.evaluate import per_state, scene_metrics
    from perception.measure import measure_job, measurement_summary
    from render.job import grid_spec, read_rows

    cfg = resolve_job(MeasureConfig, args)
    model = cfg.model or DEFAULT_MODEL
    result = measure_job(
        cfg,
        grid_spec(cfg),
        args.out,
        model,
        keep_images=cfg.keep_images,
        config=job_config(to_dict(cfg)),
        image_compression=cfg.image_compression,
    )
    rows = read_rows(args.out)
    metrics = scene_metrics(rows, cfg.range_edges_m, cfg.scene)
    states = per_state(rows)
    with RunWriter(args.out) as run:
        states.reset_index().to_parquet(run.path("per_state.parquet"), index=False)
        summary = measurement_summary(
            to_dict(cfg), package_version(), model, result, states, metrics
        )
        run.write_json("summary.json", summary)
    print(
        f"{result.n_rows} samples over {len(states)} states ({result.shards_written} shards "
        f"written now), acceptance {metrics['all']['acceptance']:.3f} -> {args.out}"
    )
    return 0
