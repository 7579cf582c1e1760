"""Perception timings: CNN inference, PnP, and the measurement job against the sum of its parts.

Prints (and writes as JSON with ``--json FILE``):

1. network inference images/s at 128 x 128: batched (batch 128) and single images, with 2 and 1
   torch threads, for the raw network and for the detector (full-frame pass + zoomed pass-2 views);
2. PnP time per sample (``solvePnPRansac`` SQPnP + LM refinement + checks) on the detector's
   keypoints of rendered images;
3. the measurement job (``eatraj measure`` machinery, local engine) in samples/s on 1 and 2
   workers, against the sum of its parts measured in the same run in one process with one torch
   thread: render per frame + detection per image (batched over a shard) + PnP per sample.

Usage::

    python benchmarks/bench_perception.py [--model data/models/keypoint_cnn.safetensors]
        [--samples 512] [--json data/runs/bench_perception.json] [--view-angles 0]
        [--zoom-fill 0.55 0.7]

No timing is asserted anywhere; the numbers are for BENCHMARKS.md.
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from perception.detector import KeypointDetector
from perception.measure import MeasureTask
from perception.options import DetectorConfig
from perception.pnp import estimate_pose
from render.grids import spherical_grid
from render.job import JobSpec, run_job
from render.scene import Scene, SceneConfig

DEFAULT_MODEL = Path(__file__).resolve().parents[1] / "data" / "models" / "keypoint_cnn.safetensors"


def _rate(fn, n_items: int, repeats: int) -> float:
    """Items per second of ``fn()`` (one warm-up call, then the best of ``repeats``)."""
    fn()
    best = np.inf
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - start)
    return n_items / best


def bench_inference(detector: KeypointDetector, images: np.ndarray) -> dict:
    """Images/s of the raw network and of the two-pass detector, batched and single."""
    out = {}
    batch = torch.from_numpy(images[:128]).permute(0, 3, 1, 2).float() / 255.0
    batch = batch.contiguous(memory_format=torch.channels_last)
    single = batch[:1].contiguous(memory_format=torch.channels_last)
    for threads in (2, 1):
        torch.set_num_threads(threads)
        with torch.inference_mode():
            out[f"net_batch128_threads{threads}"] = _rate(lambda: detector.net(batch), 128, 3)
            out[f"net_single_threads{threads}"] = _rate(
                lambda: [detector.net(single) for _ in range(20)], 20, 3
            )
        out[f"detector_batch128_threads{threads}"] = _rate(
            lambda: detector.detect(images[:128]), 128, 3
        )
        out[f"detector_single_threads{threads}"] = _rate(
            lambda: [detector.detect(images[i : i + 1]) for i in range(20)], 20, 3
        )
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, default=DEFAULT_MODEL)
    parser.add_argument("--samples", type=int, default=512, help="measurement-job samples")
    parser.add_argument("--json", type=Path, default=None)
    parser.add_argument(
        "--view-angles",
        type=float,
        nargs="+",
        default=None,
        help="detector pass-2 views in degrees (default: the detector's default)",
    )
    parser.add_argument(
        "--zoom-fill",
        type=float,
        nargs="+",
        default=None,
        help="detector pass-2 zoom fills (default: the detector's default)",
    )
    parser.add_argument(
        "--target-keypoints",
        type=Path,
        default=None,
        help="the target's keypoints file of a model of other keypoints (default: target.json's)",
    )
    args = parser.parse_args()
    scene_config = SceneConfig(target_keypoints=args.target_keypoints)
    default = DetectorConfig()
    config = DetectorConfig(
        view_angles_deg=tuple(args.view_angles or default.view_angles_deg),
        zoom_fill=tuple(args.zoom_fill or default.zoom_fill),
    )

    states = spherical_grid(
        np.linspace(10.0, 38.0, 8), np.radians(np.arange(0.0, 360.0, 45.0)), np.radians([0.0])
    )
    n_per_state = max(1, args.samples // len(states))
    spec = JobSpec(states, n_per_state, root_seed=424242, shard_size=64)
    items = spec.items(0)

    # Parts, in this process with one torch thread (as in a measurement worker).
    torch.set_num_threads(1)
    scene = Scene(scene_config)
    start = time.perf_counter()
    samples = [scene.render(np.asarray(it.x), it.seed) for it in items]
    t_render = (time.perf_counter() - start) / len(items)
    images = np.stack([s.image for s in samples])
    detector = KeypointDetector(args.model, config)
    detector.detect(images[:8])
    start = time.perf_counter()
    uv, conf = detector.detect(images)
    t_detect = (time.perf_counter() - start) / len(items)
    body = scene_config.load_target().keypoints
    start = time.perf_counter()
    for i, s in enumerate(samples):
        estimate_pose(uv[i], conf[i], body, s.K, s.R_CH)
    t_pnp = (time.perf_counter() - start) / len(items)
    scene.close()
    parts_rate = 1.0 / (t_render + t_detect + t_pnp)

    tiled = np.concatenate([images] * (128 // len(images) + 1))[:128]
    inference = bench_inference(detector, tiled)

    job = {}
    for workers in (1, 2):
        out = Path(tempfile.mkdtemp(prefix="bench-measure-"))
        try:
            res = run_job(
                MeasureTask(str(args.model), scene_config, detector=config),
                spec,
                out / "d",
                workers=workers,
                progress=False,
            )
            job[f"workers{workers}"] = res.n_rows / res.seconds
        finally:
            shutil.rmtree(out, ignore_errors=True)

    result = {
        "inference_images_per_s": inference,
        "pnp_ms_per_sample": 1e3 * t_pnp,
        "parts_ms_per_sample": {
            "render": 1e3 * t_render,
            "detect": 1e3 * t_detect,
            "pnp": 1e3 * t_pnp,
        },
        "sum_of_parts_samples_per_s": parts_rate,
        "measure_job_samples_per_s": job,
        "job_vs_parts": {k: v / parts_rate for k, v in job.items()},
        "job_samples": spec.n_items,
        "view_angles_deg": list(config.view_angles_deg),
        "zoom_fill": list(config.zoom_fill),
    }
    print(json.dumps(result, indent=2))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
