"""Unit quaternions ``q = [x, y, z, w]`` (PyBullet's scalar-last order) and rotation matrices."""

from __future__ import annotations

import numpy as np


def quaternion_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrix ``R: [3, 3]`` of the unit quaternion ``q: [4]`` (``v' = R v``)."""
    x, y, z, w = np.asarray(q, dtype=float) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )
