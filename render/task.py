"""The render task: one image per work item, with ground truth, for dataset jobs.

Columns it adds to each row (after the job's ``state_index, sample_index, x0..x5, seed``):
``range_m, sun_angle_rad, target_qx, target_qy, target_qz, target_qw`` (body to Hill),
``earth`` (Earth in the background), ``target_px`` (target pixels in the image) and, per
keypoint ``k``, ``kp{k}_u, kp{k}_v`` (ground-truth pixel, OpenCV convention) and ``kp{k}_vis``.
With ``keep_images`` the images go to the shard's image file.

Other tasks reuse it: :meth:`RenderTask.render_items` returns the :class:`~render.scene.Sample`
objects (the measurement task renders, then estimates from the images).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd

from render.job import ShardOutput, Task, WorkItem
from render.lights import sun_angle
from render.renderer import RENDERER_NAME
from render.scene import Sample, Scene, SceneConfig


def sample_columns(samples: Sequence[Sample], sun_s: np.ndarray) -> pd.DataFrame:
    """The ground-truth columns (see the module docstring) of rendered ``samples``."""
    p = np.array([s.p for s in samples])
    q = np.array([s.q_target for s in samples])
    uv = np.array([s.keypoints_px for s in samples])
    vis = np.array([s.visible for s in samples])
    r = np.linalg.norm(p, axis=1)
    columns: dict[str, Any] = {
        "range_m": r,
        "sun_angle_rad": sun_angle(p, sun_s),
        "target_qx": q[:, 0],
        "target_qy": q[:, 1],
        "target_qz": q[:, 2],
        "target_qw": q[:, 3],
        "earth": np.array([s.earth for s in samples]),
        "target_px": np.array([int(s.mask.sum()) for s in samples], dtype=np.int64),
    }
    for k in range(uv.shape[1]):
        columns[f"kp{k}_u"] = uv[:, k, 0]
        columns[f"kp{k}_v"] = uv[:, k, 1]
        columns[f"kp{k}_vis"] = vis[:, k]
    return pd.DataFrame(columns)


@dataclass
class RenderTask(Task):
    """Render every work item with :class:`~render.scene.Scene` (one client per process)."""

    scene_config: SceneConfig = field(default_factory=SceneConfig)
    keep_images: bool = True
    name = "render"

    def __post_init__(self) -> None:
        self._scene: Scene | None = None

    def __getstate__(self) -> dict[str, Any]:
        return {"scene_config": self.scene_config, "keep_images": self.keep_images}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__init__(**state)

    def describe(self) -> dict[str, Any]:
        target = self.scene_config.load_target()
        return {
            "scene": self.scene_config.describe(),
            "keep_images": self.keep_images,
            "target": target.name,
            "target_sha256": target.sha256,
            "keypoints": target.keypoints.tolist(),
        }

    def manifest_info(self) -> dict[str, Any]:
        cam = self.scene_config.camera
        target = self.scene_config.load_target()
        return {
            "renderer": RENDERER_NAME,
            "camera": {
                "width": cam.width,
                "height": cam.height,
                "fov_deg": cam.fov_deg,
                "K": cam.K.tolist(),
            },
            "keypoint_names": list(target.keypoint_names),
        }

    def image_bytes(self) -> int:
        cam = self.scene_config.camera
        return cam.width * cam.height * 3 if self.keep_images else 0

    def check_states(self, states: np.ndarray) -> None:
        """Refuse camera positions inside the target's bounding sphere (or at its centre)."""
        radius = self.scene_config.load_target().bounding_radius
        ranges = np.linalg.norm(np.asarray(states)[:, :3], axis=1)
        inside = np.flatnonzero(~(ranges > radius))
        if inside.size:
            i = int(inside[0])
            raise ValueError(
                f"state {i} has range {ranges[i]:.3g} m, inside the target (bounding radius "
                f"{radius:.3g} m); the camera cannot be at or near the target's centre"
            )

    def setup(self) -> None:
        self._scene = Scene(self.scene_config)

    @property
    def scene(self) -> Scene:
        """This process's scene (created by :meth:`setup`, or on first use)."""
        if self._scene is None:
            self.setup()
        return self._scene

    def render_items(self, items: Sequence[WorkItem]) -> list[Sample]:
        """Rendered samples of ``items``, in order."""
        return [self.scene.render(np.asarray(it.x), it.seed) for it in items]

    def process(self, items: Sequence[WorkItem]) -> ShardOutput:
        samples = self.render_items(items)
        rows = sample_columns(samples, self.scene_config.sun.s)
        images = np.stack([s.image for s in samples]) if self.keep_images else None
        return ShardOutput(rows=rows, images=images)
