"""PnP pose and the rejection rule on synthetic projections (cv2.projectPoints)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from perception.pnp import PnPConfig, estimate_pose
from perception.symmetry import S, alternative_labels
from render.camera import Intrinsics, look_at, project
from render.target import load_target

# A bus with panel tips and an antenna, as in baselines.md (body frame, metres).
BODY = np.array(
    [[sx * 0.5, sy * 0.5, sz * 0.4] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]
    + [[0.0, 2.2, 0.0], [0.0, -2.2, 0.0], [0.0, 0.0, 1.2]]
)
KC = Intrinsics().K


def _project(p: np.ndarray, q_hb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels of the body keypoints ``[K, 2]`` and the camera rotation ``R_CH``."""
    R_CH = look_at(p)
    R_cb = R_CH @ Rotation.from_quat(q_hb).as_matrix()
    uv, _ = cv2.projectPoints(BODY, cv2.Rodrigues(R_cb)[0], R_CH @ (-p), KC, np.zeros(4))
    return uv.reshape(-1, 2), R_CH


@pytest.mark.parametrize("method", ["sqpnp", "epnp"])
def test_exact_projections_recover_position_and_attitude(method: str) -> None:
    rng = np.random.default_rng(0)
    for _ in range(10):
        p = rng.normal(size=3)
        p *= rng.uniform(8, 40) / np.linalg.norm(p)
        q = Rotation.random(random_state=rng).as_quat()
        uv, R_CH = _project(p, q)
        est = estimate_pose(uv, np.ones(len(uv)), BODY, KC, R_CH, PnPConfig(method=method))
        assert est.ok and est.reason == "ok" and est.n_inliers == len(BODY)
        assert np.linalg.norm(est.y - p) < 1e-6 * np.linalg.norm(p)
        assert (Rotation.from_quat(est.q_hb).inv() * Rotation.from_quat(q)).magnitude() < 1e-6
        assert est.reproj_px < 1e-6


def test_outlier_keypoint_is_excluded_and_noise_scales_with_range() -> None:
    rng = np.random.default_rng(1)
    p = np.array([-12.0, 5.0, 3.0])
    q = Rotation.random(random_state=rng).as_quat()
    uv, R_CH = _project(p, q)
    uv[3] += [25.0, -18.0]
    est = estimate_pose(uv, np.ones(len(uv)), BODY, KC, R_CH)
    assert est.ok and est.n_inliers == len(BODY) - 1
    assert np.linalg.norm(est.y - p) < 1e-6 * np.linalg.norm(p)

    def median_rel_error(range_m: float) -> float:
        errs = []
        for _ in range(60):
            d = rng.normal(size=3)
            pp = d / np.linalg.norm(d) * range_m
            uv, R_CH = _project(pp, Rotation.random(random_state=rng).as_quat())
            uv = uv + rng.normal(scale=0.5, size=uv.shape)
            est = estimate_pose(uv, np.ones(len(uv)), BODY, KC, R_CH)
            if est.ok:
                errs.append(np.linalg.norm(est.y - pp) / range_m)
        return float(np.median(errs))

    assert median_rel_error(10.0) < median_rel_error(30.0) < 0.05


def test_rejection_rule_reasons() -> None:
    p = np.array([-10.0, 2.0, 1.0])
    uv, R_CH = _project(p, np.array([0.0, 0.0, 0.0, 1.0]))
    conf = np.ones(len(uv))
    conf[:7] = 0.05
    est = estimate_pose(uv, conf, BODY, KC, R_CH)
    assert not est.ok and est.reason == "too_few_keypoints" and est.n_confident == 4
    assert np.isnan(est.y).all()

    scrambled = np.random.default_rng(2).uniform(0, 128, size=uv.shape)
    est = estimate_pose(scrambled, np.ones(len(uv)), BODY, KC, R_CH)
    assert not est.ok and est.reason in {"pnp_failed", "too_few_inliers", "reprojection"}

    noisy = uv + np.random.default_rng(3).normal(scale=2.0, size=uv.shape)
    strict = PnPConfig(max_reproj_px=0.2, ransac_px=20.0)
    est = estimate_pose(noisy, np.ones(len(uv)), BODY, KC, R_CH, strict)
    assert not est.ok and est.reason == "reprojection" and est.reproj_px > 0.2

    collapsed = np.full(uv.shape, 64.0) + 1e-4 * np.arange(len(uv))[:, None]
    est = estimate_pose(collapsed, np.ones(len(uv)), BODY, KC, R_CH)
    assert not est.ok and est.reason == "pnp_failed"  # OpenCV raises on it; not an exception

    narrow = PnPConfig(range_min_m=20.0, range_max_m=50.0)
    est = estimate_pose(uv, np.ones(len(uv)), BODY, KC, R_CH, narrow)
    assert not est.ok and est.reason == "implausible_range"
    assert np.linalg.norm(est.y - p) < 1e-6 * np.linalg.norm(p)


def test_weighted_refinement_trusts_confident_keypoints() -> None:
    # Four keypoints 2 px off at confidence 0.2, the rest 0.2 px off at confidence 1: the
    # confidence-weighted refinement is more accurate than OpenCV's unweighted LM.
    rng = np.random.default_rng(4)
    errors: dict[str, list[float]] = {"weighted": [], "lm": []}
    for _ in range(40):
        d = rng.normal(size=3)
        p = d / np.linalg.norm(d) * 20.0
        uv, R_CH = _project(p, Rotation.random(random_state=rng).as_quat())
        conf = np.ones(len(uv))
        bad = rng.choice(len(uv), size=4, replace=False)
        conf[bad] = 0.2
        noise = rng.normal(scale=0.2, size=uv.shape)
        noise[bad] = 2.0 * rng.normal(size=(4, 2)) / np.sqrt(2)
        for refine in errors:
            est = estimate_pose(uv + noise, conf, BODY, KC, R_CH, PnPConfig(refine=refine))
            if est.ok:
                errors[refine].append(np.linalg.norm(est.y - p) / 20.0)
    assert len(errors["weighted"]) >= 36 and len(errors["lm"]) >= 36
    assert np.median(errors["weighted"]) < 0.75 * np.median(errors["lm"])


def test_config_validation_names_the_key() -> None:
    with pytest.raises(ValueError, match="method"):
        PnPConfig(method="p3p")
    with pytest.raises(ValueError, match="refine"):
        PnPConfig(refine="gauss")
    with pytest.raises(ValueError, match="robust_px"):
        PnPConfig(robust_px=0.0)
    with pytest.raises(ValueError, match="min_points"):
        PnPConfig(min_points=3)


def test_symmetric_twin_labels_give_the_same_position() -> None:
    target = load_target()
    p = np.array([-14.0, 3.0, 2.0])
    q = Rotation.from_euler("xyz", [20, -30, 50], degrees=True).as_quat()
    R_CH = look_at(p)
    uv, _ = project(target.keypoints @ Rotation.from_quat(q).as_matrix().T, R_CH, p, KC)
    visible = np.ones((1, len(uv)), bool)
    uv_alt, vis_alt = alternative_labels(
        target.keypoints, q[None], p[None], KC, (128, 128), visible
    )
    assert vis_alt.all() and not np.allclose(uv_alt[0], uv)
    # Corners swap with their twins: the alternative labels are the same image points.
    np.testing.assert_allclose(uv_alt[0, [0, 1, 2, 3]], uv[[2, 3, 0, 1]], atol=1e-6)
    est = estimate_pose(uv_alt[0], np.ones(len(uv)), target.keypoints, KC, R_CH)
    assert est.ok and np.linalg.norm(est.y - p) < 1e-6 * np.linalg.norm(p)
    flipped = Rotation.from_quat(q) * Rotation.from_matrix(S)
    assert (Rotation.from_quat(est.q_hb).inv() * flipped).magnitude() < 1e-6
