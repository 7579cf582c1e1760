"""The Sun angle of positions in the Hill frame (conventions.md), for the envelope and planner.

The Sun angle of a camera at ``p`` is the angle between ``p / ||p||`` (target to camera) and
the Sun direction ``s`` (target to Sun): 0 means the Sun is behind the camera and the visible
faces are lit. ``render`` has its own copy (:func:`render.lights.sun_angle`: the layers do not
import each other); ``tests/test_sun_angle.py`` pins the two to each other.
"""

from __future__ import annotations

import numpy as np

SUN = np.array([-1.0, 0.0, 0.0])
"""Default Sun direction in the Hill frame (conventions.md)."""


def sun_angle(P: np.ndarray, sun: np.ndarray = SUN) -> np.ndarray:
    """Sun angle in radians of positions ``P: [..., 3]`` -> ``[...]``; ``sun: [3]`` is the Sun
    direction (normalized here)."""
    P = np.asarray(P, dtype=float)
    s = np.asarray(sun, dtype=float) / np.linalg.norm(sun)
    cos = (P @ s) / np.linalg.norm(P, axis=-1)
    return np.arccos(np.clip(cos, -1.0, 1.0))
