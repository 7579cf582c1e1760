"""Rendering throughput at 128 x 128: raw getCameraImage, full samples, and dataset jobs.

Measures, in one run on the same states:

- ``raw``: re-pose the target and call ``pybullet.getCameraImage`` (TinyRenderer) only;
- ``scene``: full samples in this process (attitude, render, Earth, noise, keypoints);
- ``job``: :func:`render.job.run_job` with the render task on 1 and 2 local spawn workers and on
  a Dask ``LocalCluster`` of 2 workers (images kept).

For each: wall samples/s (jobs: including worker start-up), and CPU milliseconds per sample
(``time.process_time``; for jobs, inside the workers plus the coordinating process), which do
not depend on what else runs on the machine. Each measurement is repeated (interleaved) and
the best kept. Prints a Markdown table. Nothing is asserted: machines are noisy.

    python benchmarks/bench_render.py --samples 1200 --repeats 2
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from render.camera import look_at, view_matrix
from render.grids import spherical_grid
from render.job import JobSpec, run_job
from render.randomization import random_attitude
from render.scene import Scene, SceneConfig
from render.task import RenderTask


def _states(n_samples: int, per_state: int) -> np.ndarray:
    n_states = -(-n_samples // per_state)
    az = np.linspace(0.0, 2 * np.pi, n_states, endpoint=False)
    grid = spherical_grid([10.0, 20.0, 30.0], az, [0.3])
    return grid[np.linspace(0, len(grid) - 1, n_states).astype(int)]


def _timed(n: int, run: Callable[[], None]) -> dict[str, float]:
    wall, cpu = time.perf_counter(), time.process_time()
    run()
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    return {"rate": n / wall, "cpu_ms": 1e3 * cpu / n}


def raw(scene: Scene, states: np.ndarray, per_state: int) -> dict[str, float]:
    """Bare ``getCameraImage`` calls (target re-posed each frame) at the scene's render size
    (``supersample`` times the image size)."""
    s, sun = scene.config.supersample, scene.config.sun
    cam = dataclasses.replace(
        scene.config.camera,
        width=s * scene.config.camera.width,
        height=s * scene.config.camera.height,
    )
    views = [view_matrix(look_at(x[:3]), x[:3]) for x in states]
    rng = np.random.default_rng(0)
    quats = [random_attitude(rng) for _ in range(len(states) * per_state)]

    def run() -> None:
        for i, q in enumerate(quats):
            scene.pose_target(q)
            scene.renderer.render(cam, views[i // per_state], sun)

    return _timed(len(quats), run)


def in_process(scene: Scene, states: np.ndarray, per_state: int) -> dict[str, float]:
    """Full samples rendered in this process."""

    def run() -> None:
        for i in range(len(states) * per_state):
            scene.render(states[i // per_state], seed=i)

    return _timed(len(states) * per_state, run)


def job(
    spec: JobSpec, scene: SceneConfig, engine: str, workers: int, level: int
) -> dict[str, float]:
    """A render job: wall rate, worker and coordinator CPU per sample."""
    with tempfile.TemporaryDirectory(prefix="bench-render-") as tmp:
        r = run_job(
            RenderTask(scene),
            spec,
            Path(tmp) / "d",
            engine=engine,
            workers=workers,
            image_compression=level,
            progress=False,
        )
    n = spec.n_items
    return {
        "rate": n / r.seconds,
        "worker_cpu_ms": 1e3 * r.worker_cpu_seconds / n,
        "main_cpu_ms": 1e3 * r.cpu_seconds / n,
        "cpu_ms": 1e3 * (r.worker_cpu_seconds + r.cpu_seconds) / n,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=1200)
    parser.add_argument("--per-state", type=int, default=8)
    parser.add_argument("--repeats", type=int, default=2, help="best of this many runs")
    parser.add_argument("--supersample", type=int, default=None, help="scene anti-aliasing")
    parser.add_argument("--json", type=Path, default=None, help="also write the numbers here")
    args = parser.parse_args()
    states = _states(args.samples, args.per_state)
    spec = JobSpec(states, args.per_state, root_seed=0, shard_size=64)
    config = SceneConfig()
    if args.supersample is not None:
        config = dataclasses.replace(config, supersample=args.supersample)
    scene = Scene(config)
    scene.render(states[0], seed=0)  # warm-up (texture, lookup tables)
    cases: dict[str, Callable[[], dict[str, float]]] = {
        "raw getCameraImage, target re-posed (1 process)": lambda: raw(scene, states, 8),
        "full sample in-process (Scene.render)": lambda: in_process(scene, states, 8),
        "job, local, 1 worker (npz deflate 1)": lambda: job(spec, config, "local", 1, 1),
        "job, local, 1 worker (npz stored)": lambda: job(spec, config, "local", 1, 0),
        "job, local, 2 workers (npz deflate 1)": lambda: job(spec, config, "local", 2, 1),
        "job, dask LocalCluster, 2 workers (deflate 1)": lambda: job(spec, config, "dask", 2, 1),
    }
    best: dict[str, dict[str, float]] = {}
    for _ in range(args.repeats):  # interleaved repeats, best of each: the machine is shared
        for name, case in cases.items():
            m = case()
            if name not in best:
                best[name] = m
            else:
                best[name] = {
                    k: max(v, best[name][k]) if k == "rate" else min(v, best[name][k])
                    for k, v in m.items()
                }
    scene.close()
    names = list(cases)
    base = best[names[0]]
    load = os.getloadavg()[0]
    size = f"{config.camera.width}x{config.camera.height}"
    print(
        f"{spec.n_items} samples at {size} (supersample {config.supersample}), "
        f"{os.cpu_count()} CPUs, load average {load:.1f}"
    )
    print("| measurement | samples/s (wall) | vs raw | CPU ms/sample | raw CPU / this CPU |")
    print("| --- | ---: | ---: | ---: | ---: |")
    for name in names:
        m = best[name]
        cpu = f"{m['cpu_ms']:.2f}"
        if "main_cpu_ms" in m:
            cpu += f" ({m['worker_cpu_ms']:.2f} workers + {m['main_cpu_ms']:.2f} main)"
        ratio = base["cpu_ms"] / m["cpu_ms"]
        print(
            f"| {name} | {m['rate']:.0f} | {m['rate'] / base['rate']:.0%} | {cpu} | {ratio:.0%} |"
        )
    one, two, dask = (best[names[i]] for i in (2, 4, 5))
    print(f"scaling, 2 vs 1 local workers (wall): {two['rate'] / one['rate']:.2f}x")
    overhead = spec.n_items / dask["rate"] - spec.n_items / two["rate"]
    print(f"Dask overhead vs local, 2 workers (wall): {overhead:+.2f} s")
    if args.json is not None:
        args.json.write_text(json.dumps(best, indent=2) + "\n")


if __name__ == "__main__":
    main()
