"""Size limits of dataset jobs: estimates made before anything is computed or written.

A job's size follows from its config alone: ``S`` states (the product of the grid's axis
lengths, known before the grid is built), ``N`` samples per state, so ``S * N`` rows in
``ceil(S * N / shard_size)`` shards; a camera of ``W x H`` pixels rendered at ``s x s``
supersampling; images of ``H * W * 3`` bytes each. :class:`JobLimits` bounds these so that a
typo (a 10^9-state grid, a 20000 x 20000 camera) is refused with one line instead of running
for minutes and failing on memory, or leaving a manifest of millions of shards behind.

The defaults (:data:`DEFAULT_LIMITS`) are far above every shipped config (the largest training
set has 21,384 rows of 128 x 128 images, 1.05 GB); the environment variable
``EATRAJ_ALLOW_LARGE=1`` (or the command line's ``eatraj --allow-large ...``) lifts them all.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

ALLOW_LARGE_ENV = "EATRAJ_ALLOW_LARGE"
"""Environment variable; ``1`` lifts every size limit (``eatraj --allow-large`` sets it)."""

GiB = 1 << 30


@dataclass(frozen=True)
class JobLimits:
    """Upper bounds on a dataset job (module docstring).

    Attributes
    ----------
    max_states : states of a grid (``S``).
    max_rows : rows of a job (``S * N``).
    max_shards : shards of a job.
    max_camera_pixels : rendered pixels per image (``W * H * s^2``).
    max_shard_image_bytes : bytes of one shard's images (``shard_size * H * W * 3``).
    max_loaded_image_bytes : bytes of the images a reader loads at once (``rows * H * W * 3``).
    """

    max_states: int = 1_000_000
    max_rows: int = 10_000_000
    max_shards: int = 100_000
    max_camera_pixels: int = 4096 * 4096
    max_shard_image_bytes: int = 2 * GiB
    max_loaded_image_bytes: int = 8 * GiB


DEFAULT_LIMITS = JobLimits()
UNLIMITED = JobLimits(*(1 << 62,) * 6)


def allow_large() -> bool:
    """Whether ``EATRAJ_ALLOW_LARGE`` asks to lift the size limits."""
    return os.environ.get(ALLOW_LARGE_ENV, "").strip().lower() in ("1", "true", "yes")


def job_limits() -> JobLimits:
    """The limits in force: :data:`DEFAULT_LIMITS`, or none with ``EATRAJ_ALLOW_LARGE=1``."""
    return UNLIMITED if allow_large() else DEFAULT_LIMITS


def refuse(what: str, value: float, limit: float) -> None:
    """Raise the one-line ``ValueError`` of a size above its limit."""
    raise ValueError(
        f"{what} is {value:,.0f}, above the limit of {limit:,.0f} "
        f"(set {ALLOW_LARGE_ENV}=1 or run `eatraj --allow-large ...` to lift it)"
    )


def check_states(n_states: int, limits: JobLimits | None = None) -> None:
    """Refuse a grid of more than ``max_states`` states (before it is built)."""
    limits = limits or job_limits()
    if n_states > limits.max_states:
        refuse("the grid's number of states", n_states, limits.max_states)


def check_camera(
    width: int, height: int, supersample: int, limits: JobLimits | None = None
) -> None:
    """Refuse a camera that renders more than ``max_camera_pixels`` pixels per image."""
    limits = limits or job_limits()
    pixels = width * height * supersample**2
    if pixels > limits.max_camera_pixels:
        refuse(
            f"the camera's rendered pixels per image ({width} x {height} at supersample "
            f"{supersample})",
            pixels,
            limits.max_camera_pixels,
        )


def check_job(
    n_states: int,
    samples_per_state: int,
    shard_size: int,
    image_bytes: int = 0,
    limits: JobLimits | None = None,
) -> None:
    """Refuse a job above the row, shard or per-shard image limits.

    ``image_bytes`` is the size of one kept image (``H * W * 3``; 0 when no images are kept).
    """
    limits = limits or job_limits()
    rows = n_states * samples_per_state
    if rows > limits.max_rows:
        refuse(
            f"the job's rows ({n_states:,} states x {samples_per_state:,} samples)",
            rows,
            limits.max_rows,
        )
    shards = -(-rows // shard_size)
    if shards > limits.max_shards:
        refuse(
            f"the job's shards ({rows:,} rows / shard_size {shard_size:,})",
            shards,
            limits.max_shards,
        )
    shard_bytes = min(shard_size, rows) * image_bytes
    if shard_bytes > limits.max_shard_image_bytes:
        refuse(
            "one shard's image bytes (shard_size x H x W x 3)",
            shard_bytes,
            limits.max_shard_image_bytes,
        )


def check_loaded_images(n_images: int, image_bytes: int, limits: JobLimits | None = None) -> None:
    """Refuse loading ``n_images`` images of ``image_bytes`` each above the memory limit."""
    limits = limits or job_limits()
    total = n_images * image_bytes
    if total > limits.max_loaded_image_bytes:
        refuse(f"the memory for {n_images:,} images (bytes)", total, limits.max_loaded_image_bytes)
