"""The Sun: a fixed direction in the Hill frame and the TinyRenderer lighting coefficients.

``s: [3]`` is the unit vector from the target towards the Sun (conventions.md; default
``[-1, 0, 0]``, so the best-lit view is from the ``-x`` side). The Sun angle of a camera at
``p`` is the angle between ``p / ||p||`` and ``s``: 0 means the Sun is behind the camera.

PyBullet's TinyRenderer takes ``lightDirection`` as the light's position (light shines from it
towards the origin), so ``s`` is passed as is. A low ambient coefficient leaves unlit faces dark,
which is what makes the perception error grow with the Sun angle.

TinyRenderer adds its specular term without testing that the face is turned towards the light,
so with a specular coefficient faces turned away from the Sun still get highlights. The default
therefore has no specular term and ambient 0.05. The target 15 m away seen from the anti-Sun
side (mean over its pixels and 40 random attitudes) reads 6.9 DN with it, against 62 DN seen
from the Sun side; 14.1 DN (69 DN) with ambient 0.08 and specular 0.25, the scene of the first
five training phases of the shipped keypoint model; 4.5 DN (60 DN) with ambient 0.03 and no
specular term, the dark scene of ``data/configs/perception_dark.toml``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def sun_angle(p: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Sun angle (rad) of camera positions ``p: [..., 3]`` for the unit Sun direction ``s: [3]``:
    ``arccos(p_hat . s)``. The envelope and planner layers use their copy,
    :func:`envelope.sun.sun_angle` (``tests/test_sun_angle.py`` pins the two)."""
    p = np.asarray(p, dtype=float)
    cos = (p @ s) / np.linalg.norm(p, axis=-1)
    return np.arccos(np.clip(cos, -1.0, 1.0))


@dataclass(frozen=True)
class Sun:
    """Directional light: ``direction`` (target to Sun, Hill frame) and shading coefficients."""

    direction: tuple[float, float, float] = (-1.0, 0.0, 0.0)
    ambient: float = 0.05
    diffuse: float = 0.9
    specular: float = 0.0
    shadows: bool = True

    def __post_init__(self) -> None:
        if len(self.direction) != 3 or not np.linalg.norm(self.direction) > 0:
            raise ValueError("sun.direction must be a non-zero 3-vector")
        for key in ("ambient", "diffuse", "specular"):
            if not 0.0 <= getattr(self, key) <= 1.0:
                raise ValueError(f"sun.{key} must be in [0, 1]")

    @property
    def s(self) -> np.ndarray:
        """Unit Sun direction ``[3]`` in the Hill frame."""
        d = np.asarray(self.direction, dtype=float)
        return d / np.linalg.norm(d)

    def sun_angle(self, p: np.ndarray) -> np.ndarray:
        """Sun angle (rad) of camera positions ``p: [..., 3]``: :func:`sun_angle`."""
        return sun_angle(p, self.s)

    def tiny_renderer_args(self) -> dict:
        """Keyword arguments of ``pybullet.getCameraImage`` for this light."""
        return {
            "lightDirection": self.s.tolist(),
            "lightColor": [1.0, 1.0, 1.0],
            "lightDistance": 10.0,
            "lightAmbientCoeff": self.ambient,
            "lightDiffuseCoeff": self.diffuse,
            "lightSpecularCoeff": self.specular,
            "shadow": int(self.shadows),
        }
