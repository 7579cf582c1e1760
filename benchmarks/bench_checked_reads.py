"""Cost of the checksum-verified dataset readers against unverified reads of the same files.

``render.job.read_rows`` / ``load_images`` read every shard and image file once, check its
SHA-256 against the manifest and decode it from the checked bytes; the baseline is the reader
without checks (``pd.read_parquet`` / ``np.load`` on the paths). Both run alternately on the same
dataset, ``--repeats`` times each; the script prints the median seconds and the ratio.

    eatraj render --config data/configs/render_sun_sweep.toml --out data/runs/issue14/new --workers 2
    .venv/bin/python benchmarks/bench_checked_reads.py data/runs/issue14/new
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import numpy as np
import pandas as pd

from render.job import load_images, read_rows
from render.manifest import Dataset, shard_name


def unchecked(out: Path) -> tuple[pd.DataFrame, np.ndarray]:
    """Rows and images of ``out`` read without any checksum (the readers before issue 14)."""
    manifest = Dataset.read_manifest(out)
    rows = pd.concat(
        [pd.read_parquet(out / shard_name(k)) for k in range(manifest["n_shards"])],
        ignore_index=True,
    )
    cache: dict[str, np.ndarray] = {}
    images = []
    for name, index in zip(rows["image_file"], rows["image_index"], strict=True):
        if name not in cache:
            with np.load(out / name, allow_pickle=False) as data:
                cache[name] = data["images"]
        images.append(cache[name][index])
    return rows, np.stack(images)


def checked(out: Path) -> tuple[pd.DataFrame, np.ndarray]:
    rows = read_rows(out)
    return rows, load_images(out, rows)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("dataset", type=Path)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    times: dict[str, list[float]] = {"unchecked": [], "checked": []}
    for _ in range(args.repeats):
        for name, fn in (("unchecked", unchecked), ("checked", checked)):
            start = time.perf_counter()
            rows, images = fn(args.dataset)
            times[name].append(time.perf_counter() - start)
    med = {k: statistics.median(v) for k, v in times.items()}
    print(f"{len(rows)} rows, images {list(images.shape)} ({images.nbytes / 2**20:.0f} MiB)")
    for name, value in med.items():
        print(f"{name:>9}: median {value:.3f} s over {args.repeats} runs {times[name]}")
    print(f"checked / unchecked: {med['checked'] / med['unchecked']:.2f}")


if __name__ == "__main__":
    main()
