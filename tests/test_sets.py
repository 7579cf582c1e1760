"""Ellipsoid size (sqrt erratum), set-distance lower bound, separability, exact ball sampling."""

from __future__ import annotations

import numpy as np
import pytest

from planner.sets import (
    Lambda,
    sample_ellipsoid,
    separable,
    set_distance_lower_bound,
    unit_ball_from_normals,
)


def test_Lambda_is_largest_semi_axis() -> None:
    Q = np.diag([4.0, 1.0])
    assert Lambda(Q) == pytest.approx(2.0)  # sqrt(lambda_max), not lambda_max
    rng = np.random.default_rng(0)
    pts = sample_ellipsoid(rng, np.zeros((20000, 2)), Q)
    assert np.max(np.linalg.norm(pts, axis=1)) <= 2.0 + 1e-12
    assert np.max(np.linalg.norm(pts, axis=1)) > 1.95
    with pytest.raises(ValueError, match="positive semidefinite"):
        Lambda(np.diag([1.0, -1.0]))


def test_set_distance_bound_below_sampled_distance() -> None:
    rng = np.random.default_rng(1)
    for _ in range(10):
        y1, y2 = rng.normal(size=2), rng.normal(size=2) * 2
        M1, M2 = rng.normal(size=(2, 2)), rng.normal(size=(2, 2))
        Q1, Q2 = 0.3 * M1 @ M1.T + 0.01 * np.eye(2), 0.3 * M2 @ M2.T + 0.01 * np.eye(2)
        P1 = sample_ellipsoid(rng, np.broadcast_to(y1, (1500, 2)), Q1)
        P2 = sample_ellipsoid(rng, np.broadcast_to(y2, (1500, 2)), Q2)
        sampled = np.min(np.linalg.norm(P1[:, None] - P2[None], axis=-1))
        bound = set_distance_lower_bound(y1, Lambda(Q1), y2, Lambda(Q2))
        assert bound <= sampled + 1e-12
        assert separable(y1, Lambda(Q1), y2, Lambda(Q2)) == (bound > 0)
    # balls: the bound is the exact distance
    assert set_distance_lower_bound(np.zeros(2), 1.0, np.array([3.0, 0]), 0.5) == pytest.approx(1.5)
    assert not separable(np.zeros(2), 1.0, np.array([1.0, 0]), 0.5)


def test_unit_ball_sampling_is_uniform() -> None:
    rng = np.random.default_rng(2)
    for p in (2, 3):
        Z = unit_ball_from_normals(rng.standard_normal((200_000, p + 2)))
        radius = np.linalg.norm(Z, axis=1)
        assert radius.max() <= 1.0
        for q in (0.3, 0.6, 0.9):  # P(|z| <= q) = q^p for the uniform ball
            assert np.mean(radius <= q) == pytest.approx(q**p, abs=4e-3)
        assert np.abs(Z.mean(axis=0)).max() < 5e-3
        # uniform direction: the first coordinate's sign is balanced
        assert np.mean(Z[:, 0] > 0) == pytest.approx(0.5, abs=5e-3)
