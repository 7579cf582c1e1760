"""``eatraj render``: render a state grid into a crash-safe, resumable dataset directory.

The options are :class:`render.options.RenderConfig` (see docs/render.md).
"""

from __future__ import annotations

import argparse

from eatraj.config import to_dict
from eatraj.job_options import add_command, resolve_job
from render.options import RenderConfig, job_config, run_options


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``render`` command."""
    add_command(
        subparsers,
        "render",
        handler,
        "render a state grid into a dataset (PyBullet TinyRenderer)",
        "Render the target from every state of a grid (several randomized samples per state) "
        "into sharded parquet rows with ground-truth keypoints and per-shard image files. "
        "Re-running the same command resumes an interrupted job.",
        config="TOML file (see docs/render.md)",
        out="dataset directory",
        job=True,
    )


def handler(args: argparse.Namespace) -> int:
    """Resolve the config, build the job and run (or resume) it."""
    from render.job import grid_spec, run_job
    from render.task import RenderTask

    cfg = resolve_job(RenderConfig, args)
    result = run_job(
        RenderTask(cfg.scene, cfg.keep_images),
        grid_spec(cfg),
        args.out,
        config=job_config(to_dict(cfg)),
        image_compression=cfg.image_compression,
        **run_options(cfg),
    )
    print(
        f"{result.n_rows} rows in {result.n_shards} shards ({result.shards_written} written now) "
        f"in {result.out} [{result.seconds:.1f} s]"
    )
    return 0
