"""The measurement task: render, detect keypoints, solve PnP; the perception map ``y = p(x)``.

It plugs into the render job machinery (:mod:`render.job`: shards, manifest, resume, local and
Dask engines). Per work item (state ``x``, sample seed) it renders the image
(:class:`render.task.RenderTask`), runs the keypoint detector (:mod:`perception.detector`) on the
shard's images in one batch, and estimates the pose (:mod:`perception.pnp`). Columns, after the
job's ``state_index, sample_index, x0..x5, seed`` and the render task's ground truth
(``range_m, sun_angle_rad, target_q*, earth, target_px, kp{k}_u, kp{k}_v, kp{k}_vis``):

- ``y0..y2``: estimated Ego position relative to the target (Hill frame, m), NaN if no pose;
- ``z0..z2 = y - h(x)`` (``h(x) = p``) and ``z_norm = ||z||`` (the error ``z_x`` of
  sec:experiment);
- ``ok`` (accepted by the rejection rule of :mod:`perception.pnp`), ``reason``,
  ``n_confident``, ``n_inliers``, ``reproj_px``;
- ``est_qx..est_qw``: estimated target attitude; ``det{k}_u, det{k}_v, det{k}_conf``: detected
  keypoints and confidences (so keypoint errors can be computed from the rows).

Images are kept (in the shard's image file) only with ``keep_images``. Each worker process uses
one torch thread.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from perception.options import DetectorConfig, PnPConfig
from perception.shipped import DEFAULT_MODEL
from render.job import JobResult, JobSpec, ShardOutput, Task, WorkItem, run_job
from render.scene import SceneConfig
from render.task import RenderTask, sample_columns


def file_sha256(path: Path) -> str:
    """SHA-256 of a file's bytes (identifies the model in the job hash)."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


@dataclass
class MeasureTask(Task):
    """Render, detect, PnP for every work item (see the module docstring)."""

    model_path: str
    scene_config: SceneConfig = field(default_factory=SceneConfig)
    pnp: PnPConfig = field(default_factory=PnPConfig)
    detector: DetectorConfig = field(default_factory=DetectorConfig)
    keep_images: bool = False
    name = "measure"

    def __post_init__(self) -> None:
        self._render: RenderTask | None = None
        self._detector: Any = None
        self._model_sha256 = file_sha256(Path(self.model_path))

    def __getstate__(self) -> dict[str, Any]:
        return {
            "model_path": self.model_path,
            "scene_config": self.scene_config,
            "pnp": self.pnp,
            "detector": self.detector,
            "keep_images": self.keep_images,
        }

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__init__(**state)

    def describe(self) -> dict[str, Any]:
        return {
            "render": RenderTask(self.scene_config, keep_images=False).describe(),
            "model_sha256": self._model_sha256,
            "pnp": asdict(self.pnp),
            "detector": asdict(self.detector),
            "keep_images": self.keep_images,
        }

    def manifest_info(self) -> dict[str, Any]:
        info = RenderTask(self.scene_config).manifest_info()
        info["model"] = {"path": str(self.model_path), "sha256": self._model_sha256}
        return info

    def check_states(self, states: np.ndarray) -> None:
        """Refuse bad states, and a model that does not fit the camera, before any writing."""
        from perception.model_target import check_model_target
        from perception.weights import load_weights, read_info

        RenderTask(self.scene_config).check_states(states)
        target = self.scene_config.load_target()
        check_model_target(Path(self.model_path), read_info(Path(self.model_path)), target)
        _, info = load_weights(Path(self.model_path), expect_keypoints=target.keypoint_names)
        self._check_image_size(tuple(info.image_size))

    def _check_image_size(self, image_size: tuple[int, int]) -> None:
        cam = self.scene_config.camera
        if image_size != (cam.height, cam.width):
            raise ValueError(
                f"model {self.model_path} expects {image_size[0]} x {image_size[1]} images, "
                f"the camera renders {cam.height} x {cam.width}"
            )

    def setup(self) -> None:
        import torch

        from perception.detector import KeypointDetector

        torch.set_num_threads(1)
        self._render = RenderTask(self.scene_config, keep_images=False)
        self._render.setup()
        self._detector = KeypointDetector(Path(self.model_path), self.detector)
        self._check_image_size(tuple(self._detector.image_size))

    def process(self, items: Sequence[WorkItem]) -> ShardOutput:
        from perception.pnp import estimate_pose

        if self._render is None or self._detector is None:
            self.setup()
        samples = self._render.render_items(items)
        images = np.stack([s.image for s in samples])
        uv, conf = self._detector.detect(images)
        body = self._render.scene.target.keypoints  # the target the images were rendered of
        estimates = [
            estimate_pose(uv[i], conf[i], body, s.K, s.R_CH, self.pnp)
            for i, s in enumerate(samples)
        ]
        rows = sample_columns(samples, self.scene_config.sun.s)
        p = np.array([s.p for s in samples])
        y = np.array([e.y for e in estimates])
        z = y - p
        cols: dict[str, Any] = {f"y{i}": y[:, i] for i in range(3)}
        cols.update({f"z{i}": z[:, i] for i in range(3)})
        cols["z_norm"] = np.linalg.norm(z, axis=1)
        cols["ok"] = np.array([e.ok for e in estimates])
        cols["reason"] = [e.reason for e in estimates]
        cols["n_confident"] = np.array([e.n_confident for e in estimates], dtype=np.int64)
        cols["n_inliers"] = np.array([e.n_inliers for e in estimates], dtype=np.int64)
        cols["reproj_px"] = np.array([e.reproj_px for e in estimates])
        q = np.array([e.q_hb for e in estimates])
        cols.update({f"est_q{c}": q[:, i] for i, c in enumerate("xyzw")})
        for k in range(uv.shape[1]):
            cols[f"det{k}_u"] = uv[:, k, 0]
            cols[f"det{k}_v"] = uv[:, k, 1]
            cols[f"det{k}_conf"] = conf[:, k]
        rows = pd.concat([rows, pd.DataFrame(cols)], axis=1)
        return ShardOutput(rows=rows, images=images if self.keep_images else None)


def run_measurement(
    spec: JobSpec,
    out: Path,
    model: Path | None = None,
    scene: SceneConfig | None = None,
    pnp: PnPConfig | None = None,
    detector: DetectorConfig | None = None,
    *,
    keep_images: bool = False,
    **job: Any,
) -> JobResult:
    """Run (or resume) the measurement job of the sensor's parts on ``spec`` into ``out``.

    Parameters
    ----------
    spec : the states ``[S, 6]``, samples per state, root seed and shard size.
    out : the dataset directory.
    model, scene, pnp, detector : the sensor: keypoint weights (default :data:`DEFAULT_MODEL`),
        the rendered scene, the PnP and detector settings (defaults: their dataclasses').
    keep_images : also store the rendered images in the shards.
    job : the job's keywords of :func:`render.job.run_job` (``engine``, ``workers``,
        ``scheduler``, ``config``, ``image_compression``, ...).
    """
    task = MeasureTask(
        str(model if model is not None else DEFAULT_MODEL),
        scene if scene is not None else SceneConfig(),
        pnp if pnp is not None else PnPConfig(),
        detector if detector is not None else DetectorConfig(),
        keep_images,
    )
    return run_job(task, spec, out, **job)


def measure_job(cfg: Any, spec: JobSpec, out: Path, model: Path, **job: Any) -> JobResult:
    """Run (or resume) the measurement job of ``cfg``'s sensor (``scene``, ``pnp``,
    ``detector``) and ``model`` on ``spec`` into ``out``, on the engine ``cfg`` names
    (:func:`run_measurement`; ``job``: its other keywords)."""
    from render.options import run_options

    parts = (cfg.scene, cfg.pnp, cfg.detector)
    return run_measurement(spec, out, model, *parts, **run_options(cfg), **job)


def measurement_summary(
    config: dict[str, Any],
    version: str,
    model: Path,
    result: JobResult,
    states: pd.DataFrame,
    metrics: dict[str, Any],
) -> dict[str, Any]:
    """``summary.json`` of a measurement dataset: the options (``config``, a JSON-ready
    dictionary), the model, the job's size, hash and time, the acceptance over the per-state
    statistics ``states`` (:func:`perception.evaluate.per_state`) and the error ``metrics``
    (:func:`perception.evaluate.scene_metrics`)."""
    return {
        "version": version,
        "config": config,
        "model": str(model),
        "rows": result.n_rows,
        "states": int(len(states)),
        "manifest_hash": result.manifest.get("job_hash"),
        "seconds": result.seconds,
        "acceptance_per_state": {
            "min": float(states["acceptance"].min()),
            "median": float(states["acceptance"].median()),
            "states_all_rejected": int((states["acceptance"] == 0).sum()),
        },
        **metrics,
    }
