"""Execution engines for dataset jobs: an in-process loop, a spawn process pool, Dask.

Every engine maps a picklable top-level function over argument tuples and yields results as
they complete; the job writes each one as it arrives, so the order does not matter.

- ``local`` with ``workers = 0``: in the calling process (no start-up cost; small jobs, tests;
  its thread settings are left alone).
- ``local`` with ``workers >= 1``: ``concurrent.futures.ProcessPoolExecutor`` with the *spawn*
  start method (a PyBullet client never crosses a fork), OpenMP/BLAS threads pinned to 1 in the
  workers' environment from their start.
- ``dask``: a ``dask.distributed.Client`` on ``scheduler`` (``tcp://host:port``) or, when none
  is given, on a ``LocalCluster`` of ``workers`` single-threaded worker processes; each task is
  retried ``RETRIES`` times (a lost worker re-runs its shard elsewhere). With a remote scheduler
  the workers must be able to import this package; results travel back to the caller, so no
  shared file system is needed.

Trust: Dask sends pickled tasks to the scheduler's workers and this process unpickles their
results, so a scheduler address must point at a cluster you trust. Its connection can be
encrypted and authenticated with TLS: :func:`tls_config` gives the Dask configuration
(``distributed.comm.tls.*``, ``require-encryption``) for a CA file and a client certificate and
key; the client is then built with ``distributed.security.Security`` from that configuration
and only accepts a ``tls://`` scheduler.
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing
import os
import sys
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from typing import Any

RETRIES = 2
THREAD_ENV = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}


def pin_threads() -> None:
    """One compute thread in a worker process: OpenMP/BLAS variables, and torch if loaded."""
    os.environ.update(THREAD_ENV)
    torch = sys.modules.get("torch")
    if torch is not None:
        torch.set_num_threads(1)


class Engine:
    """Base engine: runs tasks in this process; a context manager owning its workers."""

    def __enter__(self) -> Engine:
        return self

    def __exit__(self, *exc_info: object) -> None:
        return None

    def map_unordered(self, fn: Callable[..., Any], args: Sequence[tuple]) -> Iterator[Any]:
        """Yield ``fn(*a)`` for every ``a`` in ``args``, in completion order."""
        for a in args:
            yield fn(*a)


@contextlib.contextmanager
def _environment(values: dict[str, str]) -> Iterator[None]:
    """Set environment variables for the duration of the block (children inherit them)."""
    saved = {k: os.environ.get(k) for k in values}
    os.environ.update(values)
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


class LocalEngine(Engine):
    """A spawn process pool of ``workers`` processes."""

    def __init__(self, workers: int) -> None:
        self.workers = workers
        self._stack = contextlib.ExitStack()
        self._pool: ProcessPoolExecutor | None = None

    def __enter__(self) -> LocalEngine:
        self._stack.enter_context(_environment(THREAD_ENV))
        ctx = multiprocessing.get_context("spawn")
        self._pool = self._stack.enter_context(
            ProcessPoolExecutor(self.workers, mp_context=ctx, initializer=pin_threads)
        )
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None and self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
        self._stack.close()

    def map_unordered(self, fn: Callable[..., Any], args: Sequence[tuple]) -> Iterator[Any]:
        assert self._pool is not None, "LocalEngine used outside its with-block"
        futures = [self._pool.submit(fn, *a) for a in args]
        for future in as_completed(futures):
            yield future.result()


class DaskEngine(Engine):
    """``dask.distributed`` on ``scheduler``, or on a ``LocalCluster`` of ``workers`` processes."""

    connect_timeout_s = 10.0
    """How long a client waits for a remote scheduler."""

    def __init__(self, workers: int, scheduler: str | None) -> None:
        self.workers = max(workers, 1)
        self.scheduler = scheduler
        self._stack = contextlib.ExitStack()
        self._client = None

    def __enter__(self) -> DaskEngine:
        import dask
        from dask.distributed import Client, LocalCluster

        logging.getLogger("distributed").setLevel(logging.WARNING)
        if self.scheduler is None and dask.config.get("distributed.comm.require-encryption"):
            raise ValueError(
                "the TLS options apply to a remote --scheduler tls://...; the local Dask "
                "cluster runs on this machine without them"
            )
        if self.scheduler is None:
            # The workers' statistical profiler samples every 10 ms and takes the GIL from
            # the Python-heavy shard loop; a render job does not need it.
            self._stack.enter_context(
                dask.config.set({"distributed.worker.profile.enabled": False})
            )
            cluster = self._stack.enter_context(
                LocalCluster(
                    n_workers=self.workers,
                    threads_per_worker=1,
                    processes=True,
                    dashboard_address=None,
                    env=THREAD_ENV,
                )
            )
            self._client = self._stack.enter_context(Client(cluster))
        else:
            from distributed.security import Security

            security = Security()
            if security.require_encryption and not self.scheduler.startswith("tls://"):
                raise ValueError(
                    f"TLS is configured, so the scheduler address must start with tls:// "
                    f"(got {self.scheduler})"
                )
            if self.scheduler.startswith("tls://") and not security.tls_ca_file:
                raise ValueError(
                    f"scheduler {self.scheduler} uses TLS: give --tls-ca-file, --tls-cert and "
                    "--tls-key"
                )
            try:
                self._client = self._stack.enter_context(
                    Client(self.scheduler, timeout=self.connect_timeout_s, security=security)
                )
            except (OSError, TimeoutError, ValueError, TypeError) as exc:
                message = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
                raise OSError(
                    f"cannot reach the Dask scheduler at {self.scheduler}: {message}"
                ) from exc
        return self

    def __exit__(self, *exc_info: object) -> None:
        self._stack.close()

    def map_unordered(self, fn: Callable[..., Any], args: Sequence[tuple]) -> Iterator[Any]:
        from dask.distributed import as_completed as dask_completed

        assert self._client is not None, "DaskEngine used outside its with-block"
        futures = [self._client.submit(fn, *a, retries=RETRIES, pure=False) for a in args]
        for future in dask_completed(futures):
            yield future.result()


def tls_config(ca_file: str, cert: str, key: str) -> dict[str, Any]:
    """Dask configuration for a TLS client: CA file, client certificate and key (PEM paths).

    Apply it with ``dask.config.set(tls_config(...))``; it also sets
    ``distributed.comm.require-encryption``, so only a ``tls://`` scheduler is accepted.
    """
    return {
        "distributed.comm.require-encryption": True,
        "distributed.comm.tls.ca-file": str(ca_file),
        "distributed.comm.tls.client.cert": str(cert),
        "distributed.comm.tls.client.key": str(key),
    }


def make_engine(kind: str, workers: int, scheduler: str | None = None) -> Engine:
    """The engine ``kind`` (``"local"`` or ``"dask"``) with ``workers`` workers.

    Raises
    ------
    ValueError
        Unknown kind, negative worker count, or a scheduler address with the local engine, or
        one that is not ``tcp://``, ``tls://`` or ``host:port``.
    """
    if workers < 0:
        raise ValueError("workers must be non-negative")
    if kind == "local":
        if scheduler is not None:
            raise ValueError("--scheduler needs --engine dask")
        return Engine() if workers == 0 else LocalEngine(workers)
    if kind == "dask":
        if scheduler is not None:
            check_scheduler_address(scheduler)
        return DaskEngine(workers, scheduler)
    raise ValueError(f"unknown engine {kind!r} (use 'local' or 'dask')")


def check_scheduler_address(address: str) -> None:
    """Raise ``ValueError`` unless ``address`` looks like ``tcp://host:port``, ``tls://host:port``
    or ``host:port`` (the forms a Dask client connects to)."""
    rest = address.split("://", 1)[1] if "://" in address else address
    scheme = address.split("://", 1)[0] if "://" in address else "tcp"
    host, _, port = rest.rpartition(":")
    if scheme not in ("tcp", "tls") or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"scheduler address {address!r} is not tcp://HOST:PORT or tls://HOST:PORT")
