"""Keypoint training data: images and ground-truth keypoints read from render datasets.

``KeypointData`` holds, for ``N`` samples of ``K`` keypoints,

- ``images: [N, H, W, 3]`` uint8,
- ``uv: [N, K, 2]`` ground-truth pixel coordinates (OpenCV convention),
- ``visible: [N, K]`` bool (in frame and not self-occluded, as the render job reports),
- ``state_index: [N]`` (the held-out split is by state),
- the keypoint names, the camera intrinsics ``K: [3, 3]`` and the dataset's manifest hash.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from render.job import load_images, read_rows
from render.manifest import Dataset


@dataclass(frozen=True)
class KeypointData:
    """Images with keypoint labels (shapes in the module docstring)."""

    images: np.ndarray
    uv: np.ndarray
    visible: np.ndarray
    state_index: np.ndarray
    keypoint_names: tuple[str, ...]
    camera_matrix: np.ndarray
    manifest_hash: str = ""

    def __post_init__(self) -> None:
        n = len(self.images)
        k = len(self.keypoint_names)
        if self.images.ndim != 4 or self.images.shape[-1] != 3 or self.images.dtype != np.uint8:
            raise ValueError(f"images must be uint8 [N, H, W, 3], got {self.images.shape}")
        if self.uv.shape != (n, k, 2) or self.visible.shape != (n, k):
            raise ValueError(
                f"keypoint labels have shapes {self.uv.shape} and {self.visible.shape}, "
                f"expected ({n}, {k}, 2) and ({n}, {k})"
            )
        if self.state_index.shape != (n,):
            raise ValueError("state_index must have one entry per image")

    @property
    def image_size(self) -> tuple[int, int]:
        """``(height, width)`` of the images."""
        return int(self.images.shape[1]), int(self.images.shape[2])


def keypoint_columns(rows: pd.DataFrame, n_keypoints: int) -> tuple[np.ndarray, np.ndarray]:
    """Ground-truth ``uv: [N, K, 2]`` and ``visible: [N, K]`` from the render task's columns
    ``kp{k}_u, kp{k}_v, kp{k}_vis``.

    Raises
    ------
    ValueError
        If any of these columns is missing (a dataset without keypoint labels).
    """
    names = [f"kp{k}_{c}" for k in range(n_keypoints) for c in ("u", "v", "vis")]
    missing = [n for n in names if n not in rows.columns]
    if missing:
        raise ValueError(
            f"dataset has no keypoint labels (column {missing[0]!r} missing); "
            "render it with the render task"
        )
    uv = np.stack(
        [rows[[f"kp{k}_u", f"kp{k}_v"]].to_numpy(np.float32) for k in range(n_keypoints)], axis=1
    )
    visible = np.stack([rows[f"kp{k}_vis"].to_numpy(bool) for k in range(n_keypoints)], axis=1)
    return uv, visible


def load_render_dataset(path: Path) -> KeypointData:
    """Read a complete render dataset directory (``eatraj render``) with its images.

    Raises
    ------
    ValueError
        If the directory holds no complete dataset, it has no keypoint labels or no images.
    """
    path = Path(path)
    manifest = Dataset.read_manifest(path)
    names = tuple(manifest.get("keypoint_names") or ())
    if not names:
        raise ValueError(f"dataset {path} has no keypoint labels (no keypoint_names in manifest)")
    rows = read_rows(path)
    uv, visible = keypoint_columns(rows, len(names))
    if "image_file" not in rows.columns:
        raise ValueError(f"dataset {path} kept no images (render it with keep_images = true)")
    return KeypointData(
        images=load_images(path, rows),
        uv=uv,
        visible=visible,
        state_index=rows["state_index"].to_numpy(np.int64),
        keypoint_names=names,
        camera_matrix=np.asarray(manifest["camera"]["K"], dtype=float),
        manifest_hash=str(manifest["job_hash"]),
    )
