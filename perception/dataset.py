"""Keypoint training data: images and ground-truth keypoints read from render datasets.

``KeypointData`` holds, for ``N`` samples of ``K`` keypoints,

- ``images: [N, H, W, 3]`` uint8,
- ``uv: [N, K, 2]`` ground-truth pixel coordinates (OpenCV convention),
- ``visible: [N, K]`` bool (in frame and not self-occluded, as the render job reports),
- ``state_index: [N]`` (the held-out split is by state),
- ``uv_alt, visible_alt``: the same for the target's symmetric twin labeling
  (:mod:`perception.symmetry`), which the training loss also accepts,
- the keypoint names, the camera intrinsics ``K: [3, 3]`` and the dataset's manifest hash.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from perception.symmetry import alternative_labels
from render.job import load_images, read_rows
from render.manifest import Dataset
from render.target import load_target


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
    uv_alt: np.ndarray | None = None
    visible_alt: np.ndarray | None = None
    target_sha256: str = ""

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
        if self.uv_alt is None:
            object.__setattr__(self, "uv_alt", self.uv)
            object.__setattr__(self, "visible_alt", self.visible)
        if self.uv_alt.shape != self.uv.shape or self.visible_alt.shape != self.visible.shape:
            raise ValueError("alternative keypoint labels must have the shapes of uv and visible")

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


POSE_COLUMNS = ("target_qx", "target_qy", "target_qz", "target_qw", "x0", "x1", "x2")
"""Columns the symmetric twin labels are computed from (target attitude, camera position)."""


def _camera_matrix(path: Path, manifest: dict) -> np.ndarray:
    """The intrinsics ``K: [3, 3]`` the manifest records; ``ValueError`` when absent or bad."""
    camera = manifest.get("camera")
    try:
        K = np.asarray(camera["K"], dtype=float)
    except (TypeError, KeyError, ValueError) as exc:
        raise ValueError(f"dataset {path}: manifest.json records no camera matrix K") from exc
    if K.shape != (3, 3) or not np.isfinite(K).all():
        raise ValueError(f"dataset {path}: manifest.json camera K must be a finite 3 x 3 matrix")
    return K


def _dataset_target(path: Path, manifest: dict, names: tuple[str, ...]) -> tuple[np.ndarray, str]:
    """Body keypoints ``[K, 3]`` and target hash the dataset was rendered with (its manifest's
    render task settings; the default target for a manifest without them)."""
    task = manifest.get("task_config") or {}
    task = task.get("render", task)  # a measurement dataset nests the render task's settings
    if "keypoints" not in task:
        target = load_target()
        if tuple(target.keypoint_names) != names:
            raise ValueError(f"dataset {path} keypoints {names} are not the target model's")
        return target.keypoints, target.sha256
    body = np.asarray(task["keypoints"], dtype=float)
    if body.shape != (len(names), 3):
        raise ValueError(f"dataset {path}: manifest keypoints do not match keypoint_names")
    return body, str(task.get("target_sha256", ""))


def load_render_dataset(path: Path) -> KeypointData:
    """Read a complete render dataset directory (``eatraj render``) with its images.

    Raises
    ------
    ValueError
        If the directory holds no complete dataset, it has no keypoint labels or no images.
    """
    path = Path(path)
    manifest = Dataset.read_manifest(path)
    names = manifest.get("keypoint_names") or ()
    if not isinstance(names, list | tuple) or not all(isinstance(n, str) for n in names):
        raise ValueError(f"dataset {path}: keypoint_names in manifest.json is not a list of names")
    names = tuple(names)
    if not names:
        raise ValueError(f"dataset {path} has no keypoint labels (no keypoint_names in manifest)")
    rows = read_rows(path)
    uv, visible = keypoint_columns(rows, len(names))
    if "image_file" not in rows.columns:
        raise ValueError(f"dataset {path} kept no images (render it with keep_images = true)")
    body, target_sha256 = _dataset_target(path, manifest, names)
    missing = [c for c in (*POSE_COLUMNS, "image_index") if c not in rows.columns]
    if missing:
        raise ValueError(
            f"dataset {path} has no column {missing[0]!r}; render it with the render task"
        )
    camera_matrix = _camera_matrix(path, manifest)
    images = load_images(path, rows)
    uv_alt, visible_alt = alternative_labels(
        body,
        rows[list(POSE_COLUMNS[:4])].to_numpy(float),
        rows[list(POSE_COLUMNS[4:])].to_numpy(float),
        camera_matrix,
        images.shape[1:3],
        visible,
    )
    return KeypointData(
        images=images,
        uv=uv,
        visible=visible,
        state_index=rows["state_index"].to_numpy(np.int64),
        keypoint_names=names,
        camera_matrix=camera_matrix,
        manifest_hash=str(manifest.get("job_hash", "")),
        uv_alt=uv_alt,
        visible_alt=visible_alt,
        target_sha256=target_sha256,
    )
