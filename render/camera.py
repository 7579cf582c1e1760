"""Pinhole camera on the Ego: intrinsics, the look-at pose and keypoint projection.

Frames: the world frame is the target's Hill frame ``H`` (x radial, y along-track, z
cross-track) with the target centre at its origin. The camera frame ``C`` follows OpenCV: x to
the right of the image, y down, z along the optical axis. The camera sits at the Ego position
``p`` and looks at the origin.

Up-vector rule: the image "up" direction (``-y_C``) is the projection of Hill ``+z`` onto the
image plane. When the line of sight is within ``UP_FALLBACK_DEG`` of ``+/-z`` (where that
projection vanishes) Hill ``+y`` is used instead, so the pose is always defined and never flips
sign near the pole.

Pixel convention: OpenCV's, the centre of pixel ``(col, row)`` is at ``(u, v) = (col, row)``;
so for a symmetric OpenGL frustum the principal point is ``((W - 1) / 2, (H - 1) / 2)``.

Notation: ``R_CH: [3, 3]`` rotates Hill vectors into the camera frame,
``X_C = R_CH (X_H - p)``; ``K: [3, 3]`` the intrinsics; pixels ``uv: [N, 2]``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

UP_FALLBACK_DEG = 1.0
MAX_SIDE_PX = 16384
"""Largest image side (pixels) a camera may have (the pixel count has its own, softer limit in
:mod:`render.limits`)."""
FOV_RANGE_DEG = (0.5, 170.0)
"""Allowed vertical field of view: a pinhole needs ``0 < fov < 180``; outside these bounds the
focal length is degenerate (``f = (H / 2) / tan(fov / 2)`` is below 0.1 px or absurdly long)."""


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics with square pixels and a centred principal point.

    ``fov_deg`` is the vertical field of view (PyBullet's convention); near and far are the
    clipping planes in metres.
    """

    width: int = 128
    height: int = 128
    fov_deg: float = 30.0
    near: float = 0.5
    far: float = 200.0

    def __post_init__(self) -> None:
        for name in ("width", "height"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int):
                raise ValueError(f"{name} must be an integer number of pixels, got {value!r}")
            if not 1 <= value <= MAX_SIDE_PX:
                raise ValueError(f"{name} must be in 1..{MAX_SIDE_PX} pixels, got {value}")
        if not FOV_RANGE_DEG[0] <= self.fov_deg <= FOV_RANGE_DEG[1]:
            raise ValueError(
                f"fov_deg must be in [{FOV_RANGE_DEG[0]:g}, {FOV_RANGE_DEG[1]:g}] degrees, "
                f"got {self.fov_deg!r}"
            )
        if not (0 < self.near < self.far and math.isfinite(self.far)):
            raise ValueError(f"need 0 < near < far (finite), got near {self.near}, far {self.far}")

    @property
    def focal_px(self) -> float:
        """Focal length in pixels, ``f = (H / 2) / tan(fov / 2)``."""
        return 0.5 * self.height / math.tan(math.radians(self.fov_deg) / 2.0)

    @property
    def K(self) -> np.ndarray:
        """Intrinsics matrix ``[3, 3]`` in OpenCV pixel convention."""
        f = self.focal_px
        return np.array(
            [[f, 0.0, (self.width - 1) / 2.0], [0.0, f, (self.height - 1) / 2.0], [0.0, 0.0, 1.0]]
        )

    def projection_matrix(self, shift_px: tuple[float, float] = (0.0, 0.0)) -> list[float]:
        """OpenGL projection matrix (column-major, 16 floats) matching :attr:`K`.

        ``shift_px = (du, dv)`` moves the image content by that many pixels (right, down); a
        renderer uses it to cancel its own rasterization offset.
        """
        aspect = self.width / self.height
        t = math.tan(math.radians(self.fov_deg) / 2.0)
        n, f = self.near, self.far
        du, dv = shift_px
        proj = np.array(
            [
                [1.0 / (aspect * t), 0.0, -2.0 * du / self.width, 0.0],
                [0.0, 1.0 / t, 2.0 * dv / self.height, 0.0],
                [0.0, 0.0, (f + n) / (n - f), 2.0 * f * n / (n - f)],
                [0.0, 0.0, -1.0, 0.0],
            ]
        )
        return proj.T.reshape(-1).tolist()


def look_at(p: np.ndarray) -> np.ndarray:
    """Rotation ``R_CH: [3, 3]`` of a camera at Hill position ``p: [3]`` looking at the origin.

    Rows are the camera axes (x right, y down, z forward) expressed in the Hill frame; the up
    vector is Hill ``+z``, or Hill ``+y`` within ``UP_FALLBACK_DEG`` of the z axis.

    Raises
    ------
    ValueError
        If ``p`` is (numerically) the origin: the line of sight is undefined.
    """
    p = np.asarray(p, dtype=float)
    dist = float(np.linalg.norm(p))
    if not dist > 1e-9:
        raise ValueError("camera position is at the target's centre; the view is undefined")
    forward = -p / dist
    up = np.array([0.0, 0.0, 1.0])
    if abs(forward @ up) > math.cos(math.radians(UP_FALLBACK_DEG)):
        up = np.array([0.0, 1.0, 0.0])
    down = -(up - (up @ forward) * forward)
    down /= np.linalg.norm(down)
    right = np.cross(down, forward)
    return np.stack([right, down, forward])


def view_matrix(R_CH: np.ndarray, p: np.ndarray) -> list[float]:
    """OpenGL view matrix (column-major, 16 floats) of the camera pose ``(R_CH, p)``."""
    R_gl = np.diag([1.0, -1.0, -1.0]) @ R_CH  # OpenGL camera: y up, z backward
    view = np.eye(4)
    view[:3, :3] = R_gl
    view[:3, 3] = -R_gl @ np.asarray(p, dtype=float)
    return view.T.reshape(-1).tolist()


def project(
    points_H: np.ndarray,
    R_CH: np.ndarray,
    p: np.ndarray,
    K: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Project Hill-frame points to pixels.

    Parameters
    ----------
    points_H
        Points in the Hill frame, ``[N, 3]``.
    R_CH, p
        Camera rotation ``[3, 3]`` and position ``[3]``.
    K
        Intrinsics ``[3, 3]``.

    Returns
    -------
    uv, depth
        Pixels ``[N, 2]`` (OpenCV convention) and camera-frame depths ``[N]`` (m).
    """
    X_C = (np.asarray(points_H) - np.asarray(p)) @ R_CH.T
    depth = X_C[:, 2]
    uvw = X_C @ K.T
    return uvw[:, :2] / uvw[:, 2:3], depth


def hill_position_from_camera(t_C: np.ndarray, R_CH: np.ndarray) -> np.ndarray:
    """Ego position ``p: [3]`` (Hill) from the target centre ``t_C: [3]`` seen in the camera frame.

    ``t_C = R_CH (0 - p)``, so ``p = -R_CH' t_C``; this is how a PnP estimate of the target's
    position becomes the measured output ``y`` (the camera attitude is known on the Ego).
    """
    return -np.asarray(R_CH).T @ np.asarray(t_C, dtype=float)
