"""The target's near-symmetry and the alternative keypoint labels it implies.

The target (``data/target/target.json``) is almost symmetric under the rotation ``S`` of 180
degrees about its body ``z`` axis: the bus corners map onto each other, the solar arrays onto
each other; only the radiator on the ``+x`` face and the antenna's small ``(+0.2, +0.2)`` m
offset tell the two poses apart. Seen from the well-lit ``-x`` side (Sun along ``-x``) the
radiator is hidden, so at 128 x 128 the image often cannot tell the pose ``R`` from ``R S``.

Training therefore scores each image against both labelings (the true keypoints ``P_B`` and the
rotated ones ``S P_B``, projected with the same pose) and keeps the better one (a
symmetry-aware, "min over hypotheses" loss). The network may then answer with either labeling,
but consistently for all keypoints. Because ``S`` is a proper rotation about the body origin
(the target's centre), PnP on keypoints labelled by the rotated hypothesis still finds a rigid
pose, ``(R S, t)``: the position ``t`` (the measurement) is unaffected, the attitude may be off
by exactly ``S``.
"""

from __future__ import annotations

import numpy as np

from render.camera import look_at, project
from render.rotations import quaternion_matrix

S = np.diag([-1.0, -1.0, 1.0])


def twin_indices(body_points: np.ndarray) -> np.ndarray:
    """Index of each keypoint's symmetric twin: the keypoint nearest to ``S P_B[k]``, ``[K]``."""
    rotated = np.asarray(body_points, dtype=float) @ S.T
    return np.argmin(np.linalg.norm(rotated[:, None] - body_points[None], axis=-1), axis=1)


def alternative_labels(
    body_points: np.ndarray,
    q_target: np.ndarray,
    p: np.ndarray,
    camera_matrix: np.ndarray,
    image_size: tuple[int, int],
    visible: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Pixels and visibility of the rotated keypoints ``S P_B`` for each sample.

    Parameters
    ----------
    body_points
        ``P_B: [K, 3]``.
    q_target
        Target attitudes ``[N, 4]`` (``[x, y, z, w]``, body to Hill).
    p
        Camera positions ``[N, 3]`` (Hill).
    camera_matrix
        Intrinsics ``[3, 3]``.
    image_size
        ``(height, width)``.
    visible
        Visibility of the true keypoints ``[N, K]``; a rotated keypoint takes the visibility
        of the true keypoint nearest to it on the body (its symmetric twin), and must be in
        the frame.

    Returns
    -------
    uv_alt, visible_alt
        ``[N, K, 2]`` and ``[N, K]``.
    """
    rotated = body_points @ S.T
    twin = twin_indices(body_points)
    h, w = image_size
    n = len(q_target)
    uv_alt = np.empty((n, len(body_points), 2))
    in_front = np.empty((n, len(body_points)), dtype=bool)
    for i in range(n):
        P_H = rotated @ quaternion_matrix(q_target[i]).T
        uv_alt[i], depth = project(P_H, look_at(p[i]), p[i], camera_matrix)
        in_front[i] = depth > 0
    in_frame = (uv_alt >= -0.5).all(-1) & (uv_alt[..., 0] <= w - 0.5) & (uv_alt[..., 1] <= h - 0.5)
    return uv_alt.astype(np.float32), visible[:, twin] & in_frame & in_front


def better_labeling_errors(
    uv_hat: np.ndarray,
    labels: tuple[np.ndarray, np.ndarray],
    twin_labels: tuple[np.ndarray, np.ndarray],
) -> tuple[np.ndarray, np.ndarray]:
    """Pixel errors of keypoints ``uv_hat: [N, K, 2]`` against the better of two labelings.

    ``labels`` are the true pixels and visibility ``(uv: [N, K, 2], visible: [N, K])``,
    ``twin_labels`` the rotated ones of :func:`alternative_labels`. Each image is scored against
    the labeling with the smaller mean error over its visible keypoints (module docstring: the
    network may answer with either).

    Returns
    -------
    err, visible
        ``[N, K]``: the errors against the chosen labeling and its visibility.
    """
    (uv, visible), (uv_alt, visible_alt) = labels, twin_labels
    err = np.linalg.norm(uv_hat - uv, axis=-1)
    err_alt = np.linalg.norm(uv_hat - uv_alt, axis=-1)

    def mean(e: np.ndarray, v: np.ndarray) -> np.ndarray:
        return np.where(v, e, 0).sum(1) / np.maximum(v.sum(1), 1)

    use_alt = (mean(err_alt, visible_alt) < mean(err, visible))[:, None]
    return np.where(use_alt, err_alt, err), np.where(use_alt, visible_alt, visible)
