"""Options of a render job (``eatraj render``) and the checks of the job fields every job shares.

A job renders ``samples_per_state`` randomized samples at each state of a grid, seeded from
``root_seed``, into shards of ``shard_size`` rows (:mod:`render.job`). ``workers``, ``engine``
and ``scheduler`` only choose where it runs (:mod:`render.engines`): they are not part of the
job's identity, so a job can be resumed with another engine or worker count.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal

from render.grids import GridConfig
from render.scene import SceneConfig

RUN_OPTIONS = ("workers", "engine", "scheduler")
"""Config keys that only choose how a job runs."""


def run_options(cfg: Any) -> dict[str, Any]:
    """``engine``, ``workers`` and ``scheduler`` of a config: the engine keywords of
    :func:`render.job.run_job`."""
    return {key: getattr(cfg, key) for key in RUN_OPTIONS}


def job_config(config: dict[str, Any]) -> dict[str, Any]:
    """A resolved config dictionary without the options that only choose how the job runs."""
    return {k: v for k, v in config.items() if k not in RUN_OPTIONS}


def check_job_fields(config: Any) -> None:
    """Validate the job fields a config has (``samples_per_state``, ``shard_size``,
    ``root_seed``, and where present ``workers``, ``image_compression``, ``range_edges_m``).

    Raises
    ------
    ValueError
        Naming the first field out of range.
    """
    if config.samples_per_state < 1:
        raise ValueError("samples_per_state must be at least 1")
    if config.shard_size < 1:
        raise ValueError("shard_size must be at least 1")
    if not 0 <= getattr(config, "image_compression", 0) <= 9:
        raise ValueError("image_compression must be in 0..9")
    if getattr(config, "workers", 0) < 0:
        raise ValueError("workers must be non-negative")
    if getattr(config, "root_seed", 0) < 0:
        raise ValueError("root_seed must be non-negative")
    edges = getattr(config, "range_edges_m", None)
    if edges is not None and (
        len(edges) < 2 or any(b <= a for a, b in zip(edges, edges[1:], strict=False))
    ):
        raise ValueError("range_edges_m must be at least two increasing values")


@dataclass(frozen=True)
class RenderConfig:
    """Options of ``eatraj render`` (TOML tables ``[grid]``, ``[scene.*]``; see docs/render.md)."""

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
