"""The options that choose where a job runs (``--workers``, ``--engine``, ``--scheduler``).

They are shared by every command that runs render/measurement jobs. They never change the data,
so they are kept out of the configuration that a job records and hashes (:data:`RUN_OPTIONS`).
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
