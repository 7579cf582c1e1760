"""Dataset jobs: a pluggable per-shard task over a deterministic list of work items.

A job is the pair (:class:`JobSpec`, :class:`Task`):

- :class:`JobSpec` fixes the work: states ``X: [S, 6]`` (a grid or any list, e.g. trajectory
  nodes), ``N`` samples per state and a root seed. Work item ``i`` is state ``i // N``, sample
  ``i % N``, with seed ``sample_seed(root_seed, state, sample)``
  (``SeedSequence([root_seed, state_index, sample_index])``). Shard ``k`` is items
  ``[k * shard_size, (k + 1) * shard_size)``, so the content of every shard is fixed by the spec,
  whatever the engine, worker count or order of completion.
- :class:`Task` turns a shard's items into rows (and optionally images). Its instance is pickled
  to the workers (keep only settings in ``__init__``); :meth:`Task.setup` runs once per worker
  process before its first shard (create the PyBullet client, load a network, ...).

:func:`run_job` writes the dataset directory described in conventions.md (``manifest.json``,
``shard-00000.parquet``, ... and ``shard-00000.images.npz`` when the task returns images),
resuming an interrupted job (see :mod:`render.manifest`). Workers encode the shard files; the
calling process only writes bytes and the manifest, so it never becomes the bottleneck.
"""

from __future__ import annotations

import hashlib
import io
import logging
import sys
import time
import zipfile
from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import pandas as pd

from render.engines import make_engine
from render.grids import states_from_grid
from render.limits import JobLimits, check_job, check_loaded_images
from render.manifest import (
    Dataset,
    directory_lock,
    images_name,
    job_hash,
    shard_name,
    verified_bytes,
)
from render.randomization import sample_seed

log = logging.getLogger(__name__)

STATE_COLUMNS = tuple(f"x{i}" for i in range(6))
BASE_COLUMNS = ("state_index", "sample_index", *STATE_COLUMNS, "seed")


@dataclass(frozen=True)
class WorkItem:
    """One sample to produce: state ``x: [6]`` (Hill frame) and its seed."""

    state_index: int
    sample_index: int
    x: tuple[float, float, float, float, float, float]
    seed: int


@dataclass(frozen=True)
class JobSpec:
    """The work of a job: ``states: [S, 6]``, samples per state, root seed, shard size."""

    states: np.ndarray
    samples_per_state: int
    root_seed: int
    shard_size: int = 64

    def __post_init__(self) -> None:
        states = np.asarray(self.states, dtype=float)
        if states.ndim != 2 or states.shape[1] != 6:
            raise ValueError(f"states must have shape [S, 6], got {list(states.shape)}")
        if states.shape[0] == 0:
            raise ValueError("the job has zero states (empty grid or state list)")
        if not np.isfinite(states).all():
            raise ValueError("states must be finite")
        if self.samples_per_state < 1:
            raise ValueError("samples_per_state must be at least 1")
        if self.shard_size < 1:
            raise ValueError("shard_size must be at least 1")
        states = states.copy()
        states.setflags(write=False)
        object.__setattr__(self, "states", states)

    @property
    def n_items(self) -> int:
        """Total number of samples (rows) of the job."""
        return self.states.shape[0] * self.samples_per_state

    @property
    def n_shards(self) -> int:
        """Number of shards (the last one may be short)."""
        return -(-self.n_items // self.shard_size)

    def shard(self, k: int) -> ShardWork:
        """The work of shard ``k``, carrying only the states it needs (cheap to send)."""
        start = k * self.shard_size
        stop = min(start + self.shard_size, self.n_items)
        first, last = start // self.samples_per_state, (stop - 1) // self.samples_per_state
        return ShardWork(
            index=k,
            start=start,
            stop=stop,
            samples_per_state=self.samples_per_state,
            root_seed=self.root_seed,
            first_state=first,
            states=self.states[first : last + 1],
        )

    def items(self, k: int) -> list[WorkItem]:
        """The work items of shard ``k``, in row order."""
        return self.shard(k).items()

    def describe(self) -> dict[str, Any]:
        """What defines the work (hashed into the manifest): sizes, seed and a states digest."""
        return {
            "n_states": int(self.states.shape[0]),
            "samples_per_state": self.samples_per_state,
            "root_seed": self.root_seed,
            "shard_size": self.shard_size,
            "states_sha256": hashlib.sha256(self.states.astype("<f8").tobytes()).hexdigest(),
        }


def grid_spec(cfg: Any, root_seed: int | None = None) -> JobSpec:
    """The :class:`JobSpec` of a job config: its grid's states, samples per state,
    ``root_seed`` (default the config's) and shard size."""
    seed = cfg.root_seed if root_seed is None else root_seed
    return JobSpec(states_from_grid(cfg.grid), cfg.samples_per_state, seed, cfg.shard_size)


@dataclass(frozen=True)
class ShardWork:
    """Items ``[start, stop)`` of a job; ``states`` are rows ``first_state, ...`` of its states."""

    index: int
    start: int
    stop: int
    samples_per_state: int
    root_seed: int
    first_state: int
    states: np.ndarray

    def items(self) -> list[WorkItem]:
        """The work items, in row order."""
        n = self.samples_per_state
        return [
            WorkItem(
                state_index=i // n,
                sample_index=i % n,
                x=tuple(float(v) for v in self.states[i // n - self.first_state]),
                seed=sample_seed(self.root_seed, i // n, i % n),
            )
            for i in range(self.start, self.stop)
        ]


@dataclass
class ShardOutput:
    """What a task returns for a shard: ``rows`` (one per item, in item order) and images.

    ``images`` is ``[N, H, W, 3]`` uint8 or ``None``. The job adds the columns
    ``state_index, sample_index, x0..x5, seed`` (and ``image_file, image_index`` with images)
    in front of ``rows``; the task must not return them.
    """

    rows: pd.DataFrame
    images: np.ndarray | None = None


class Task(ABC):
    """Per-shard work of a job; subclass it in an importable module.

    ``__init__`` keeps only settings (the instance is pickled to every worker); build heavy
    state in :meth:`setup`, which runs once per worker process.
    """

    name: ClassVar[str]

    @abstractmethod
    def describe(self) -> dict[str, Any]:
        """Settings that define the output (JSON-ready); hashed into the manifest."""

    def setup(self) -> None:  # noqa: B027 (optional hook)
        """Create per-process state (a PyBullet client, a network); default: nothing."""

    @abstractmethod
    def process(self, items: Sequence[WorkItem]) -> ShardOutput:
        """Rows (and optionally images) for ``items``, in the same order."""

    def check_states(self, states: np.ndarray) -> None:  # noqa: B027 (optional hook)
        """Raise ``ValueError`` for states ``[S, 6]`` the task cannot process; default: none."""

    def manifest_info(self) -> dict[str, Any]:
        """Extra, non-hashed manifest entries (renderer name, intrinsics, versions)."""
        return {}

    def image_bytes(self) -> int:
        """Bytes of one image the task keeps (``H * W * 3``), 0 when it keeps none; the job
        checks its size limits with it."""
        return 0


@dataclass(frozen=True)
class ShardFiles:
    """Encoded files of one finished shard (made in the worker, written by the caller)."""

    index: int
    n_rows: int
    table: bytes
    images: bytes | None
    seconds: float
    cpu_seconds: float


_WORKER_TASKS: dict[str, Task] = {}


def _task_key(task: Task) -> str:
    cls = type(task)
    return job_hash({"class": f"{cls.__module__}.{cls.__qualname__}", "task": task.describe()})


def _worker_task(task: Task) -> Task:
    """This process's set-up instance of ``task`` (``setup()`` runs on first use).

    Instances are cached by class and settings, so a process (including the caller, with
    ``workers = 0``) sets a task up once and reuses it across shards and jobs.
    """
    key = _task_key(task)
    if key not in _WORKER_TASKS:
        task.setup()
        _WORKER_TASKS[key] = task
    return _WORKER_TASKS[key]


def encode_images(images: np.ndarray, level: int) -> bytes:
    """A ``.npz`` holding ``images: [N, H, W, 3]`` uint8, deflate level ``level`` (0 = stored).

    The zip entry has a fixed timestamp, so equal images give byte-identical files.
    """
    array = io.BytesIO()
    np.lib.format.write_array(array, np.ascontiguousarray(images), allow_pickle=False)
    method = zipfile.ZIP_DEFLATED if level > 0 else zipfile.ZIP_STORED
    info = zipfile.ZipInfo("images.npy", date_time=(1980, 1, 1, 0, 0, 0))
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", allowZip64=True) as zf:
        zf.writestr(info, array.getvalue(), compress_type=method, compresslevel=level or None)
    return buf.getvalue()


def process_shard(task: Task, work: ShardWork, image_level: int) -> ShardFiles:
    """Run ``task`` on one shard's ``work`` and encode its files (runs in a worker)."""
    start, cpu_start = time.perf_counter(), time.process_time()
    shard = work.index
    items = work.items()
    output = _worker_task(task).process(items)
    if len(output.rows) != len(items):
        raise RuntimeError(
            f"task {task.name!r} returned {len(output.rows)} rows for {len(items)} items"
        )
    clash = sorted(set(output.rows.columns) & {*BASE_COLUMNS, "image_file", "image_index"})
    if clash:
        raise RuntimeError(f"task {task.name!r} returned reserved columns {clash}")
    base = pd.DataFrame(
        {
            "state_index": np.array([it.state_index for it in items], dtype=np.int64),
            "sample_index": np.array([it.sample_index for it in items], dtype=np.int64),
            **{c: np.array([it.x[i] for it in items]) for i, c in enumerate(STATE_COLUMNS)},
            "seed": np.array([it.seed for it in items], dtype=np.int64),
        }
    )
    images = None
    if output.images is not None:
        if output.images.shape[0] != len(items) or output.images.dtype != np.uint8:
            raise RuntimeError(f"task {task.name!r} returned images that do not match its rows")
        base["image_file"] = images_name(shard)
        base["image_index"] = np.arange(len(items), dtype=np.int64)
        images = encode_images(output.images, image_level)
    frame = pd.concat([base, output.rows.reset_index(drop=True)], axis=1)
    buf = io.BytesIO()
    frame.to_parquet(buf, engine="pyarrow", index=False)
    return ShardFiles(
        index=shard,
        n_rows=len(items),
        table=buf.getvalue(),
        images=images,
        seconds=time.perf_counter() - start,
        cpu_seconds=time.process_time() - cpu_start,
    )


@dataclass
class JobResult:
    """Outcome of :func:`run_job`.

    ``worker_seconds`` and ``worker_cpu_seconds`` sum the shards' wall and CPU times inside the
    workers; ``cpu_seconds`` is this (coordinating) process's CPU time.
    """

    out: Path
    n_rows: int
    n_shards: int
    shards_written: int
    seconds: float
    worker_seconds: float = 0.0
    worker_cpu_seconds: float = 0.0
    cpu_seconds: float = 0.0
    manifest: dict[str, Any] = field(repr=False, default_factory=dict)


def run_job(
    task: Task,
    spec: JobSpec,
    out: Path,
    *,
    engine: str = "local",
    workers: int = 1,
    scheduler: str | None = None,
    config: dict[str, Any] | None = None,
    image_compression: int = 1,
    progress: bool | None = None,
    limits: JobLimits | None = None,
) -> JobResult:
    """Run (or resume) a dataset job into ``out``.

    Parameters
    ----------
    task, spec
        What to compute per item, and the items.
    out
        Dataset directory. A directory holding the same job is resumed (complete shards are
        kept); one holding a different job, or other files, is refused.
    engine, workers, scheduler
        ``"local"``: a spawn process pool of ``workers`` processes (``workers = 0`` runs in this
        process); ``"dask"``: ``dask.distributed`` at ``scheduler``, or a ``LocalCluster`` of
        ``workers`` single-threaded processes when it is ``None``. None of these change the data.
    config
        The resolved configuration to record in the manifest (hashed with the task and spec).
    image_compression
        Deflate level 0-9 of the per-shard image files.
    progress
        tqdm bar (``True``), periodic log lines (``False``); ``None``: a bar on a terminal.
    limits
        Size limits (:mod:`render.limits`) checked before anything is written; ``None``: the
        limits in force (:func:`render.limits.job_limits`).

    The task's states, the size limits and the engine's options are checked, the engine is
    started and ``out`` is locked (:func:`render.manifest.directory_lock`) before the manifest
    is written, so a refused job leaves nothing on disk.

    Raises
    ------
    ValueError
        ``out`` holds a different job or unrelated files, is in use by another job, the job is
        above a size limit, or the engine options are invalid.
    OSError
        ``out`` cannot be written, or the Dask scheduler cannot be reached.
    """
    start, cpu_start = time.perf_counter(), time.process_time()
    out = Path(out)
    task.check_states(spec.states)
    check_job(
        spec.states.shape[0], spec.samples_per_state, spec.shard_size, task.image_bytes(), limits
    )
    pool = make_engine(engine, workers, scheduler)
    header = {
        "task": task.name,
        "task_config": task.describe(),
        "job": spec.describe(),
        "config": config or {},
        "image_compression": image_compression,
    }
    worker_seconds = worker_cpu = 0.0
    with directory_lock(out):
        dataset = Dataset.open_existing(out, header)
        pending = list(range(spec.n_shards)) if dataset is None else dataset.pending_shards()
        meter = ProgressMeter(len(pending), spec.shard_size, task.name, progress)
        if pending:
            # The engine starts (and a scheduler is reached) before the first manifest is
            # written, so a job refused by its engine leaves nothing behind.
            with pool:
                if dataset is None:
                    dataset = Dataset.create(out, header, task.manifest_info(), spec.n_shards)
                args = [(task, spec.shard(k), image_compression) for k in pending]
                for files in pool.map_unordered(process_shard, args):
                    dataset.write_shard(files)
                    worker_seconds += files.seconds
                    worker_cpu += files.cpu_seconds
                    meter.update(files.n_rows)
        meter.close()
        manifest = dataset.finish()
    return JobResult(
        out=Path(out),
        n_rows=spec.n_items,
        n_shards=spec.n_shards,
        shards_written=len(pending),
        seconds=time.perf_counter() - start,
        worker_seconds=worker_seconds,
        worker_cpu_seconds=worker_cpu,
        cpu_seconds=time.process_time() - cpu_start,
        manifest=manifest,
    )


class ProgressMeter:
    """A tqdm bar on a terminal; otherwise a log line (shards, samples/s, ETA) every 10 s."""

    interval_s = 10.0

    def __init__(self, total: int, shard_size: int, name: str, bar: bool | None) -> None:
        self.total, self.done, self.samples = total, 0, 0
        self.name = name
        self.start = self.last = time.perf_counter()
        use_bar = sys.stderr.isatty() if bar is None else bar
        self.bar = None
        if use_bar and total:
            from tqdm import tqdm

            self.bar = tqdm(total=total * shard_size, unit="sample", desc=name, file=sys.stderr)

    def update(self, n_rows: int) -> None:
        """Record one finished shard of ``n_rows`` samples."""
        self.done += 1
        self.samples += n_rows
        if self.bar is not None:
            self.bar.update(n_rows)
            return
        now = time.perf_counter()
        if now - self.last >= self.interval_s or self.done == self.total:
            self.last = now
            rate = self.samples / max(now - self.start, 1e-9)
            eta = (self.total - self.done) * (now - self.start) / self.done
            log.info(
                "%s: %d/%d shards, %d samples, %.1f samples/s, ETA %.0f s",
                self.name,
                self.done,
                self.total,
                self.samples,
                rate,
                eta,
            )

    def close(self) -> None:
        """Close the bar, if any."""
        if self.bar is not None:
            self.bar.close()


def _shard_entry(out: Path, manifest: dict[str, Any], k: int) -> dict[str, Any]:
    entry = manifest["shards"].get(str(k))
    if not isinstance(entry, dict):
        raise ValueError(f"dataset {out}: manifest.json lists no shard {k}; re-run the job")
    return entry


def read_rows(out: Path) -> pd.DataFrame:
    """All rows of a complete dataset directory, in row order (shard by shard).

    Every shard's bytes are checked against the SHA-256 of the manifest before they are decoded.

    Raises
    ------
    ValueError
        If the directory holds no manifest, the job is not complete, or a shard is missing,
        damaged (checksum) or unreadable; the message names the file. Re-running the job that
        wrote the dataset re-makes the damaged shards.
    """
    out = Path(out)
    manifest = Dataset.read_manifest(out)
    if not manifest.get("complete"):
        raise ValueError(f"dataset {out} is not complete; re-run the job to finish it")
    frames = []
    for k in range(manifest["n_shards"]):
        name = shard_name(k)
        data = verified_bytes(out, name, _shard_entry(out, manifest, k).get("sha256"))
        try:
            frames.append(pd.read_parquet(io.BytesIO(data)))
        except Exception as exc:  # noqa: BLE001 (any decoder error of a checked file)
            raise ValueError(
                f"dataset {out}: {name} is not a readable parquet file ({exc})"
            ) from exc
    return pd.concat(frames, ignore_index=True)


def _decode_images(out: Path, name: str, data: bytes) -> np.ndarray:
    """``images: [n, H, W, 3]`` uint8 of an image file's checked bytes; one-line errors."""
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as npz:
            images = npz["images"]
    except (zipfile.BadZipFile, ValueError, KeyError, OSError, EOFError) as exc:
        raise ValueError(f"dataset {out}: {name} is not a readable image file ({exc})") from exc
    if images.dtype != np.uint8 or images.ndim != 4 or images.shape[-1] != 3:
        raise ValueError(
            f"dataset {out}: {name} holds {images.dtype} {list(images.shape)}, not uint8 images"
        )
    return images


def load_images(out: Path, rows: pd.DataFrame) -> np.ndarray:
    """Images ``[len(rows), H, W, 3]`` uint8 referenced by ``rows`` of the dataset ``out``.

    Only the image files the manifest records are read (a reference such as ``../x.npz`` is
    refused), each checked against its SHA-256 before it is decoded; the memory for the images
    is checked against :mod:`render.limits` first.

    Raises
    ------
    ValueError
        A reference to a file that is not one of the dataset's image files, an index out of
        range, or a missing, damaged or unreadable image file (the message names it).
    """
    out = Path(out)
    manifest = Dataset.read_manifest(out)
    known = {}
    for k in range(manifest["n_shards"]):
        entry = manifest["shards"].get(str(k))
        if isinstance(entry, dict) and entry.get("images_sha256") is not None:
            known[images_name(k)] = entry["images_sha256"]
    names = rows["image_file"].to_numpy()
    indices = rows["image_index"].to_numpy()
    stray = sorted({str(n) for n in names} - set(known))
    if stray:
        raise ValueError(
            f"dataset {out}: rows reference {stray[0]!r}, which is not an image file of this "
            "dataset's manifest"
        )
    camera = manifest.get("camera") or {}
    size = int(camera.get("width", 0)) * int(camera.get("height", 0)) * 3
    check_loaded_images(len(rows), size)
    cache: dict[str, np.ndarray] = {}
    images = []
    for name, index in zip(names, indices, strict=True):
        if name not in cache:
            cache[name] = _decode_images(out, name, verified_bytes(out, name, known[name]))
        if not 0 <= index < len(cache[name]):
            raise ValueError(f"dataset {out}: image_index {index} is outside {name}")
        images.append(cache[name][index])
    return np.stack(images)
