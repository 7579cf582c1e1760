"""The options that choose where a job runs (``--workers``, ``--engine``, ``--scheduler``).

They are shared by every command that runs render/measurement jobs. They never change the data,
so they are kept out of the configuration that a job records and hashes (:data:`RUN_OPTIONS`).
:func:`check_job_fields` validates the job fields that those commands' configs share.

``--tls-ca-file``, ``--tls-cert`` and ``--tls-key`` (PEM files) secure the connection to a
remote Dask scheduler (``--scheduler tls://HOST:PORT``): :func:`dask_tls` applies them as
Dask's TLS configuration for the command (:func:`render.engines.tls_config`), so the client is
built with ``distributed.security.Security`` and refuses unencrypted schedulers. They are not
config keys (certificates are credentials, not part of a job).
"""

from __future__ import annotations

import argparse
import contextlib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

TLS_OPTIONS = {"tls_ca_file": "--tls-ca-file", "tls_cert": "--tls-cert", "tls_key": "--tls-key"}
"""argparse destinations of the TLS options and their flags."""

RUN_OPTIONS = ("workers", "engine", "scheduler")
"""Config keys that only choose how a job runs."""


def add_job_arguments(parser: argparse.ArgumentParser) -> None:
    """Add ``--workers``, ``--engine`` and ``--scheduler`` (defaults ``None``: not given)."""
    parser.add_argument("--workers", type=int, default=None, help="worker processes (0: inline)")
    parser.add_argument("--engine", choices=["local", "dask"], default=None)
    parser.add_argument(
        "--scheduler", default=None, help="Dask scheduler address (tcp://... or tls://...)"
    )
    parser.add_argument("--tls-ca-file", type=Path, default=None, help="Dask TLS: CA file (PEM)")
    parser.add_argument(
        "--tls-cert", type=Path, default=None, help="Dask TLS: client certificate (PEM)"
    )
    parser.add_argument("--tls-key", type=Path, default=None, help="Dask TLS: client key (PEM)")


@contextlib.contextmanager
def dask_tls(args: argparse.Namespace) -> Iterator[None]:
    """Apply the command's TLS options (if any) as Dask's configuration for the block.

    Raises
    ------
    ValueError
        Only some of the three options are given, or one is not a readable file.
    """
    given = {dest: getattr(args, dest, None) for dest in TLS_OPTIONS}
    if not any(v is not None for v in given.values()):
        yield
        return
    missing = [TLS_OPTIONS[d] for d, v in given.items() if v is None]
    if missing:
        raise ValueError(
            f"TLS needs --tls-ca-file, --tls-cert and --tls-key ({missing[0]} missing)"
        )
    for dest, path in given.items():
        if not Path(path).is_file():
            raise ValueError(f"{TLS_OPTIONS[dest]}: {path} is not a file")
    import dask

    from render.engines import tls_config

    with dask.config.set(tls_config(given["tls_ca_file"], given["tls_cert"], given["tls_key"])):
        yield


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
    if getattr(config, "root_seed", 0) < 0:
        raise ValueError("root_seed must be non-negative")
    edges = getattr(config, "range_edges_m", None)
    if edges is not None and (
        len(edges) < 2 or any(b <= a for a, b in zip(edges, edges[1:], strict=False))
    ):
        raise ValueError("range_edges_m must be at least two increasing values")
