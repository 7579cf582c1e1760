"""Step-synchronous batches of work items on a persistent pool of the job engines.

A dataset job (:func:`render.job.run_job`) knows all its items up front. A closed loop does not:
the states of step ``t + 1`` exist only once step ``t`` is done. :class:`BatchRunner` keeps one
engine of :mod:`render.engines` (local spawn pool, in-process, or Dask) open across calls, and
each worker sets a task up once (:meth:`render.job.Task.setup`: the PyBullet client, the network)
and keeps it for every later batch, so a batch costs the work plus one round trip.

A batch of ``N`` items is cut into chunks of ``chunk_size`` items in item order (the cut does
not depend on the engine or the worker count), the chunks run on the workers, and the rows come
back in item order. The rows of an item depend only on its state and seed (and on its chunk, for
a task that batches, e.g. the keypoint network), so local and Dask runs, and any worker count,
give identical rows.
"""

from __future__ import annotations

import time
from collections.abc import Sequence

import numpy as np
import pandas as pd

from render.engines import Engine, make_engine
from render.job import Task, WorkItem
from render.manifest import job_hash
from render.randomization import sample_seed

_TASKS: dict[str, Task] = {}


def _ready(task: Task) -> Task:
    """This process's set-up instance of ``task`` (cached by class and settings)."""
    cls = type(task)
    key = job_hash({"class": f"{cls.__module__}.{cls.__qualname__}", "task": task.describe()})
    if key not in _TASKS:
        task.setup()
        _TASKS[key] = task
    return _TASKS[key]


def process_chunk(
    task: Task, index: int, items: Sequence[WorkItem], columns: Sequence[str] | None
) -> tuple[int, pd.DataFrame, float, float]:
    """Rows of ``items`` (only ``columns`` if given), the worker's wall and CPU seconds; runs in
    a worker."""
    start, cpu_start = time.perf_counter(), time.process_time()
    rows = _ready(task).process(items).rows.reset_index(drop=True)
    if len(rows) != len(items):
        raise RuntimeError(f"task {task.name!r} returned {len(rows)} rows for {len(items)} items")
    if columns is not None:
        rows = rows[list(columns)]
    return index, rows, time.perf_counter() - start, time.process_time() - cpu_start


class BatchRunner:
    """A persistent engine running batches of one task (module docstring).

    Parameters
    ----------
    task : the per-item work (:class:`render.job.Task`).
    engine, workers, scheduler : as :func:`render.engines.make_engine`.
    chunk_size : items per chunk (>= 1).
    columns : the task's columns to return (``None``: all).

    Attributes
    ----------
    worker_seconds, worker_cpu_seconds : sums of the chunks' wall and CPU seconds inside the
        workers.
    items : number of items processed.
    """

    def __init__(
        self,
        task: Task,
        engine: str = "local",
        workers: int = 1,
        scheduler: str | None = None,
        chunk_size: int = 25,
        columns: Sequence[str] | None = None,
    ) -> None:
        if chunk_size < 1:
            raise ValueError(f"chunk_size must be at least 1, got {chunk_size}")
        self.task, self.chunk_size = task, chunk_size
        self.columns = None if columns is None else tuple(columns)
        self._engine: Engine = make_engine(engine, workers, scheduler)
        self._open = False
        self.worker_seconds = self.worker_cpu_seconds = 0.0
        self.items = 0

    def __enter__(self) -> BatchRunner:
        self._engine.__enter__()
        self._open = True
        return self

    def __exit__(self, *exc_info: object) -> None:
        self._open = False
        self._engine.__exit__(*exc_info)

    def run(self, items: Sequence[WorkItem]) -> pd.DataFrame:
        """Rows of ``items`` in item order (index ``0 .. N-1``)."""
        if not self._open:
            raise RuntimeError("BatchRunner used outside its with-block")
        cuts = range(0, len(items), self.chunk_size)
        args = [
            (self.task, k, list(items[s : s + self.chunk_size]), self.columns)
            for k, s in enumerate(cuts)
        ]
        parts: dict[int, pd.DataFrame] = {}
        for index, rows, seconds, cpu in self._engine.map_unordered(process_chunk, args):
            parts[index] = rows
            self.worker_seconds += seconds
            self.worker_cpu_seconds += cpu
        self.items += len(items)
        if not parts:
            return pd.DataFrame(columns=list(self.columns or ()))
        return pd.concat([parts[k] for k in range(len(args))], ignore_index=True)


def work_items(
    X: np.ndarray, state_index: np.ndarray, sample_index: np.ndarray, root_seed: int
) -> list[WorkItem]:
    """Work items at states ``X: [N, 6]`` with the job's seeds (:func:`sample_seed`:
    ``SeedSequence([root_seed, state_index, sample_index])``); index arrays ``[N]``."""
    return [
        WorkItem(int(s), int(r), tuple(float(v) for v in x), sample_seed(root_seed, int(s), int(r)))
        for x, s, r in zip(np.asarray(X, dtype=float), state_index, sample_index, strict=True)
    ]
