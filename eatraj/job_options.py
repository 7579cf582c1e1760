"""The options that choose where a job runs (``--workers``, ``--engine``, ``--scheduler``).

They are shared by every command that runs render/measurement jobs. They never change the data,
so they are kept out of the configuration that a job records and hashes (:data:`RUN_OPTIONS`).
:func:`check_job_fields` validates the job fields that those commands' configs share.
"""

from __future__ import annotations

import argparse
from typing import Any

RUN_OPTIONS = ("workers", "engine", "scheduler")
"""Config keys that only choose how a job runs."""


def add_job_arguments(parser: argparse.ArgumentParser) -> None:
    """Add ``--workers``, ``--engine`` and ``--scheduler`` (defaults ``None``: not given)."""
    parser.add_argument("--workers", type=int, default=None, help="worker processes (0: inline)")
    parser.add_argument("--engine", choices=["local", "dask"], default=None)
    parser.add_argument("--scheduler", default=None, help="Dask scheduler address (tcp://...)")


def job_overrides(args: argparse.Namespace) -> dict[str, Any]:
    """The job options given on the command line, as config overrides."""
    return {key: getattr(args, key) for key in RUN_OPTIONS}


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
    if config.root_seed < 0:
        raise ValueError("root_seed must be non-negative")
    edges = getattr(config, "range_edges_m", None)
    if edges is not None and (
        len(edges) < 2 or any(b <= a for a, b in zip(edges, edges[1:], strict=False))
    ):
        raise ValueError("range_edges_m must be at least two increasing values")
