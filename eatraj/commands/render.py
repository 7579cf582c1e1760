"""``eatraj render``: render a state grid into a crash-safe, resumable dataset directory."""

from __future__ import annotations

import argparse
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from eatraj.config import resolve, to_dict
from eatraj.job_options import add_job_arguments, check_job_fields, job_config, job_overrides
from render.grids import GridConfig
from render.scene import SceneConfig


@dataclass(frozen=True)
class RenderConfig:
    """Options of ``eatraj render`` (TOML tables ``[grid]``, ``[scene.*]``; see docs/render.md).

    ``workers``, ``engine`` and ``scheduler`` only choose how the work runs: they are not part
    of the job's identity, so a job can be resumed with another engine or worker count.
    """

    grid: GridConfig = field(default_factory=GridConfig)
    scene: SceneConfig = field(default_factory=SceneConfig)
    samples_per_state: int = 4
    root_seed: int = 0
    shard_size: int = 64
    keep_images: bool = True
    image_compression: int = 1
    workers: int = 1
    engine: Literal["local", "dask"] = "local"
    scheduler: str | None = None

    def __post_init__(self) -> None:
        check_job_fields(self)


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``render`` command."""
    parser = subparsers.add_parser(
        "render",
        help="render a state grid into a dataset (PyBullet TinyRenderer)",
        description="Render the target from every state of a grid (several randomized samples "
        "per state) into sharded parquet rows with ground-truth keypoints and per-shard image "
        "files. Re-running the same command resumes an interrupted job.",
    )
    parser.add_argument("--config", type=Path, default=None, help="TOML file (see docs/render.md)")
    parser.add_argument("--out", type=Path, required=True, help="dataset directory")
    add_job_arguments(parser)
    parser.set_defaults(func=handler)


def handler(args: argparse.Namespace) -> int:
    """Resolve the config, build the job and run (or resume) it."""
    from render.grids import states_from_grid
    from render.job import JobSpec, run_job
    from render.task import RenderTask

    overrides = job_overrides(args)
    cfg = resolve(RenderConfig, args.config, overrides)
    spec = JobSpec(states_from_grid(cfg.grid), cfg.samples_per_state, cfg.root_seed, cfg.shard_size)
    data_config = job_config(to_dict(cfg))
    result = run_job(
        RenderTask(cfg.scene, cfg.keep_images),
        spec,
        args.out,
        engine=cfg.engine,
        workers=cfg.workers,
        scheduler=cfg.scheduler,
        config=data_config,
        image_compression=cfg.image_compression,
    )
    print(
        f"{result.n_rows} rows in {result.n_shards} shards ({result.shards_written} written now) "
        f"in {result.out} [{result.seconds:.1f} s]"
    )
    return 0
