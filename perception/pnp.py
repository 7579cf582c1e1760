"""Pose from keypoints: RANSAC PnP, refinement, and the outlier-rejection rule.

Notation. ``P_b: [K, 3]`` body-frame keypoints of the target, ``uv: [K, 2]`` their detected pixel
coordinates, ``c: [K]`` confidences in 0..1, ``Kc: [3, 3]`` the pinhole intrinsics, and
``R_CH: [3, 3]`` the camera attitude (it rotates Hill vectors into the camera frame, OpenCV axes:
``x`` right, ``y`` down, ``z`` along the line of sight; ``render.camera.look_at``). PnP finds ``(R_cb, t_c)`` with
``X_c = R_cb X_b + t_c``; the target centre is at ``t_c`` in the camera, so the Ego's position
relative to the target in the Hill frame (the measurement ``y = p(x)`` of sec:experiment) is

    ``y = -R_CH' t_c``,   and the target attitude is   ``R_hb = R_CH' R_cb``.

The Ego's own attitude ``R_CH`` is taken as known (the camera points at the target by the
render's look-at rule); the estimate comes from the image only through ``R_cb, t_c``.

Procedure: keep keypoints with ``c >= conf_min``; ``cv2.solvePnPRansac`` (SQPnP by default,
EPnP selectable) with a pixel threshold; Levenberg-Marquardt refinement
(``cv2.solvePnPRefineLM``) on the RANSAC inliers; then (``refine = "weighted"``, the default)
a confidence-weighted robust refinement on the same inliers (:func:`refine_weighted`); then the
reprojection check.

Why the weighted refinement: the network's confidence tracks its keypoint error (on the
validation renders of the phase-2 model, median error 0.42 px at ``c >= 0.9``, 0.65 px at
``0.5 <= c < 0.7``, 1.1 px at ``0.1 <= c < 0.3``), and errors have a heavy tail inside the RANSAC
threshold. Weighting residuals by ``c`` (standard deviation taken as proportional to ``1 / c``)
under a Cauchy loss took the well-lit median ``||z|| / range`` from 2.20% to 1.83% there
(docs/perception.md).

Outlier rule (the boundedness assumption of sec:experiment needs failed or implausible
estimates removed). An estimate is rejected (``ok = False``, with ``reason``) when

1. fewer than ``min_points`` keypoints are confident (``too_few_keypoints``),
2. RANSAC finds no model (``pnp_failed``) or fewer than ``min_points`` inliers
   (``too_few_inliers``; with the weighted refinement the inliers are counted again for the
   refined pose: confident keypoints within ``ransac_px`` of their reprojection),
3. the RMS reprojection error over the inliers after refinement exceeds ``max_reproj_px``
   (``reprojection``),
4. the target is not in front of the camera or the estimated range is outside
   ``[range_min_m, range_max_m]`` (``implausible_range``).

There is no clipping and no fallback: a rejected sample carries NaN estimates and is excluded
from the error statistics downstream, which report the rejection rate per state.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from perception.options import PnPConfig
from render.camera import hill_position_from_camera

METHODS = {"sqpnp": cv2.SOLVEPNP_SQPNP, "epnp": cv2.SOLVEPNP_EPNP}


@dataclass(frozen=True)
class PoseEstimate:
    """Result of one pose estimate.

    Attributes
    ----------
    ok
        Accepted by the rejection rule.
    reason
        ``"ok"`` or the rule that rejected it.
    y
        Estimated Ego position relative to the target, Hill frame, ``[3]`` (NaN when rejected
        before a pose existed).
    q_hb
        Estimated target attitude (body-to-Hill) quaternion ``[qx, qy, qz, qw]``.
    n_confident, n_inliers
        Keypoints above the confidence threshold; RANSAC inliers.
    reproj_px
        RMS reprojection error over the inliers after refinement (NaN if none).
    """

    ok: bool
    reason: str
    y: np.ndarray
    q_hb: np.ndarray
    n_confident: int
    n_inliers: int
    reproj_px: float


def refine_weighted(
    obj: np.ndarray,
    img: np.ndarray,
    weights: np.ndarray,
    camera_matrix: np.ndarray,
    rvec: np.ndarray,
    tvec: np.ndarray,
    scale_px: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Refine a pose by weighted robust least squares on the reprojection residuals.

    Minimises ``sum_{k, a} rho((w_k r_ka / s)^2)`` over the pose, where ``r_k = pi(R_cb P_k +
    t_c) - uv_k: [2]`` is keypoint ``k``'s reprojection residual (``a`` its two pixel axes) and
    ``rho(z) = log(1 + z)`` the Cauchy loss (``scipy.optimize.least_squares``, trust-region
    reflective, with the analytic Jacobian of ``cv2.projectPoints``), from ``(rvec, tvec)``.

    Parameters
    ----------
    obj
        Body points ``[N, 1, 3]``.
    img
        Their pixels ``[N, 1, 2]``.
    weights
        ``w: [N]``, inverse relative standard deviations (here the keypoint confidences).
    camera_matrix
        Intrinsics ``[3, 3]``.
    rvec, tvec
        Initial pose ``[3, 1]`` each (Rodrigues vector, translation).
    scale_px
        ``s``, the residual (pixels, weighted) where the loss turns from quadratic to log.

    Returns
    -------
    rvec, tvec
        Refined pose, ``[3, 1]`` each.
    """
    dist = np.zeros(4)
    w2 = np.repeat(np.asarray(weights, dtype=np.float64), 2)
    target = img.reshape(-1)

    def residuals(x: np.ndarray) -> np.ndarray:
        proj, _ = cv2.projectPoints(obj, x[:3], x[3:], camera_matrix, dist)
        return w2 * (proj.reshape(-1) - target)

    def jacobian(x: np.ndarray) -> np.ndarray:
        _, jac = cv2.projectPoints(obj, x[:3], x[3:], camera_matrix, dist)
        return w2[:, None] * jac[:, :6]

    x0 = np.concatenate([np.ravel(rvec), np.ravel(tvec)])
    sol = least_squares(
        residuals, x0, jac=jacobian, loss="cauchy", f_scale=scale_px, method="trf", x_scale="jac"
    )
    return sol.x[:3].reshape(3, 1), sol.x[3:].reshape(3, 1)


def _failure(reason: str, n_confident: int, n_inliers: int = 0) -> PoseEstimate:
    nan3 = np.full(3, np.nan)
    return PoseEstimate(False, reason, nan3, np.full(4, np.nan), n_confident, n_inliers, np.nan)


def estimate_pose(
    uv: np.ndarray,
    confidence: np.ndarray,
    body_points: np.ndarray,
    camera_matrix: np.ndarray,
    R_CH: np.ndarray,
    config: PnPConfig | None = None,
) -> PoseEstimate:
    """Estimate the relative position and attitude from detected keypoints.

    Parameters
    ----------
    uv
        Detected pixel coordinates ``[K, 2]`` (OpenCV convention).
    confidence
        ``[K]`` in 0..1.
    body_points
        Body-frame keypoints ``P_b: [K, 3]`` in metres.
    camera_matrix
        Intrinsics ``[3, 3]``.
    R_CH
        Hill-to-camera rotation ``[3, 3]`` (OpenCV camera axes).
    config
        Solver and rejection settings.

    Returns
    -------
    PoseEstimate
        Always returned; ``ok`` is False with a ``reason`` when the rejection rule fires.
    """
    cfg = config or PnPConfig()
    uv = np.asarray(uv, dtype=np.float64)
    body_points = np.asarray(body_points, dtype=np.float64)
    confident = np.isfinite(uv).all(axis=1) & (np.asarray(confidence) >= cfg.conf_min)
    n_conf = int(confident.sum())
    if n_conf < cfg.min_points:
        return _failure("too_few_keypoints", n_conf)
    obj = np.ascontiguousarray(body_points[confident]).reshape(-1, 1, 3)
    img = np.ascontiguousarray(uv[confident]).reshape(-1, 1, 2)
    Kc = np.asarray(camera_matrix, dtype=np.float64)
    dist = np.zeros(4)
    try:
        found, rvec, tvec, inliers = cv2.solvePnPRansac(
            obj,
            img,
            Kc,
            dist,
            iterationsCount=cfg.ransac_iterations,
            reprojectionError=cfg.ransac_px,
            confidence=0.999,
            flags=METHODS[cfg.method],
        )
    except cv2.error:  # degenerate input, e.g. SQPnP's assertion on collapsed image points
        return _failure("pnp_failed", n_conf)
    if not found or inliers is None:
        return _failure("pnp_failed", n_conf)
    idx = inliers.ravel()
    if idx.size < cfg.min_points:
        return _failure("too_few_inliers", n_conf, int(idx.size))
    rvec, tvec = cv2.solvePnPRefineLM(obj[idx], img[idx], Kc, dist, rvec, tvec)
    if cfg.refine == "weighted":
        w = np.asarray(confidence, dtype=np.float64)[confident][idx]
        rvec, tvec = refine_weighted(obj[idx], img[idx], w, Kc, rvec, tvec, cfg.robust_px)
    proj, _ = cv2.projectPoints(obj, rvec, tvec, Kc, dist)
    sq_err = np.sum((proj - img) ** 2, axis=-1).ravel()  # [N] squared reprojection errors
    if cfg.refine == "weighted":
        # The robust loss may leave some RANSAC inliers far off: the final pose's inliers
        # are the confident keypoints within the RANSAC threshold of it.
        idx = np.flatnonzero(np.sqrt(sq_err) < cfg.ransac_px)
        if idx.size < cfg.min_points:
            return _failure("too_few_inliers", n_conf, int(idx.size))
    reproj = float(np.sqrt(np.mean(sq_err[idx])))
    t_c = tvec.ravel()
    R_cb, _ = cv2.Rodrigues(rvec)
    R_CH = np.asarray(R_CH, dtype=np.float64)
    y = hill_position_from_camera(t_c, R_CH)
    q_hb = Rotation.from_matrix(R_CH.T @ R_cb).as_quat()
    rng = float(np.linalg.norm(t_c))
    if reproj > cfg.max_reproj_px:
        reason = "reprojection"
    elif t_c[2] <= 0 or not cfg.range_min_m <= rng <= cfg.range_max_m:
        reason = "implausible_range"
    else:
        reason = "ok"
    return PoseEstimate(reason == "ok", reason, y, q_hb, n_conf, int(idx.size), reproj)
