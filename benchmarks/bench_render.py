"""Rendering throughput at 128 x 128: raw getCameraImage, full samples, and dataset jobs.

Measures, in one run on the same states:

- ``raw``: re-pose the target and call ``pybullet.getCameraImage`` (TinyRenderer) only;
- ``scene``: full samples in this process (attitude, render, Earth, noise, keypoints);
- ``job``: :func:`render.job.run_job` with the render task on 1 and 2 local spawn workers and on
  a Dask ``LocalCluster`` of 2 workers: wall time (including worker start-up; images kept), and
  the per-worker compute rate (samples over the summed shard times inside the workers).

Each measurement is repeated (interleaved) and the best rate kept, since the machine is shared.
Prints a Markdown table (samples/s and ratios). Nothing is asserted: machines are noisy.

    python benchmarks/bench_render.py --samples 1200 --repeats 2
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from render.camera import look_at, view_matrix
from render.grids import spherical_grid
from render.job import JobSpec, run_job
from render.randomization import random_attitude
from render.scene import Scene
from render.task import RenderTask


def _states(n_samples: int, per_state: int) -> np.ndarray:
    n_states = -(-n_samples // per_state)
    az = np.linspace(0.0, 2 * np.pi, n_states, endpoint=False)
    grid = spherical_grid([10.0, 20.0, 30.0], az, [0.3])
    return grid[np.linspace(0, len(grid) - 1, n_states).astype(int)]


def raw_rate(scene: Scene, states: np.ndarray, per_state: int) -> float:
    """Samples/s of bare ``getCameraImage`` calls (target re-posed each frame)."""
    cam, sun = scene.config.camera, scene.config.sun
    views = [view_matrix(look_at(x[:3]), x[:3]) for x in states]
    rng = np.random.default_rng(0)
    quats = [random_attitude(rng) for _ in range(len(states) * per_state)]
    start = time.perf_counter()
    for i, q in enumerate(quats):
        scene.pose_target(q)
        scene.renderer.render(cam, views[i // per_state], sun)
    return len(quats) / (time.perf_counter() - start)


def scene_rate(scene: Scene, states: np.ndarray, per_state: int) -> float:
    """Samples/s of full samples rendered in this process."""
    start = time.perf_counter()
    for i in range(len(states) * per_state):
        scene.render(states[i // per_state], seed=i)
    return len(states) * per_state / (time.perf_counter() - start)


def job_rate(spec: JobSpec, engine: str, workers: int, level: int) -> tuple[float, float]:
    """Samples/s of a render job (wall, and worker compute only)."""
    with tempfile.TemporaryDirectory(prefix="bench-render-") as tmp:
        result = run_job(
            RenderTask(),
            spec,
            Path(tmp) / "d",
            engine=engine,
            workers=workers,
            image_compression=level,
            progress=False,
        )
    return spec.n_items / result.seconds, spec.n_items / result.worker_seconds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=1200)
    parser.add_argument("--per-state", type=int, default=8)
    parser.add_argument("--repeats", type=int, default=2, help="best of this many runs")
    parser.add_argument("--json", type=Path, default=None, help="also write the numbers here")
    args = parser.parse_args()
    states = _states(args.samples, args.per_state)
    spec = JobSpec(states, args.per_state, root_seed=0, shard_size=64)
    scene = Scene()
    scene.render(states[0], seed=0)  # warm-up (texture, lookup tables)
    jobs = (
        ("local-1", "local", 1, 1),
        ("local-1-stored", "local", 1, 0),
        ("local-2", "local", 2, 1),
        ("dask-2", "dask", 2, 1),
    )
    results: dict[str, float] = {}

    def keep_best(key: str, rate: float) -> None:
        results[key] = max(rate, results.get(key, 0.0))

    for _ in range(args.repeats):  # interleaved repeats, best of each: the machine is shared
        keep_best("raw", raw_rate(scene, states, args.per_state))
        keep_best("scene", scene_rate(scene, states, args.per_state))
        for name, engine, workers, level in jobs:
            wall, compute = job_rate(spec, engine, workers, level)
            keep_best(name, wall)
            keep_best(name + "-compute", compute)
    scene.close()
    raw, one = results["raw"], results["local-1"]
    print(
        f"{spec.n_items} samples at 128x128, {os.cpu_count()} CPUs, load {os.getloadavg()[0]:.1f}"
    )
    print("| measurement | samples/s (wall) | vs raw | per-worker compute samples/s | vs raw |")
    print("| --- | --- | --- | --- | --- |")
    rows = [
        ("raw getCameraImage, target re-posed (1 process)", "raw"),
        ("full sample in-process (Scene.render)", "scene"),
        ("job, local, 1 worker (npz deflate 1)", "local-1"),
        ("job, local, 1 worker (npz stored)", "local-1-stored"),
        ("job, local, 2 workers (npz deflate 1)", "local-2"),
        ("job, dask LocalCluster, 2 workers", "dask-2"),
    ]
    for label, key in rows:
        rate = results[key]
        compute = results.get(key + "-compute")
        extra = f"{compute:.0f} | {compute / raw:.0%}" if compute else "- | -"
        print(f"| {label} | {rate:.0f} | {rate / raw:.0%} | {extra} |")
    print(f"job, 1 worker, vs in-process samples (wall): {one / results['scene']:.0%}")
    print(f"scaling, 2 vs 1 local workers (wall): {results['local-2'] / one:.2f}x")
    print(
        "Dask overhead vs local, 2 workers (wall): "
        f"{spec.n_items / results['dask-2'] - spec.n_items / results['local-2']:+.2f} s"
    )
    if args.json is not None:
        args.json.write_text(json.dumps(results, indent=2) + "\n")


if __name__ == "__main__":
    main()
