"""Luenberger gains by pole placement, the vectorized observer, and the Monte Carlo."""

from __future__ import annotations

import numpy as np
import pytest

from planner.cw import ClohessyWiltshire
from planner.dubins import DubinsCar
from planner.observer import (
    default_poles,
    monte_carlo,
    observer_gains,
    run_observer,
    sample_measurements,
)
from planner.sensors import LightSourceSensor

CAR = DubinsCar(dt=0.2)
LIGHT = LightSourceSensor(K=0.05, y_s=np.array([1.0, 0.0]), r0=0.01, C=CAR.C)


def _plan(T: int = 30) -> tuple[np.ndarray, np.ndarray]:
    s = np.linspace(0, 4, T)
    U = np.stack([0.3 * np.cos(s), 0.2 * np.sin(s)], axis=1)
    U[10:14, 0] = 0.0  # coasting: heading unobservable from positions at these nodes
    return CAR.rollout(np.array([1.0, 1.0, -np.pi, 0, 0, 0]), U), U


def test_gains_place_the_poles_on_observable_and_unobservable_pairs() -> None:
    X, U = _plan()
    A, B = CAR.jac_f(X[:-1], U)
    C = CAR.jac_h(X)
    poles = default_poles(6)
    K = observer_gains(A, C, poles)
    for t in (0, 2, 20):  # strong thrust: fully observable pair
        eig = np.sort(np.linalg.eigvals(A[t] - K[t] @ C[t]).real)
        np.testing.assert_allclose(eig, poles, atol=1e-6)
    eig = np.sort(np.linalg.eigvals(A[11] - K[11] @ C[11]).real)  # u1 = 0
    np.testing.assert_allclose(eig, np.sort(np.r_[poles[:4], 1.0, 1.0]), atol=1e-6)
    cw = ClohessyWiltshire(dt=10.0)
    Kc = observer_gains(np.broadcast_to(cw.A, (3, 6, 6)), cw.C, poles)
    eig = np.sort(np.linalg.eigvals(cw.A - Kc[0] @ cw.C).real)
    np.testing.assert_allclose(eig, poles, atol=1e-6)
    with pytest.raises(ValueError, match="poles"):
        observer_gains(A, C, np.full(6, 1.5))


def test_observer_matches_loop_and_skips_missing_measurements() -> None:
    X, U = _plan()
    A, _ = CAR.jac_f(X[:-1], U)
    C = CAR.jac_h(X)
    K = observer_gains(A, C, default_poles(6))
    Y = sample_measurements(CAR, LIGHT, X, rollouts=4, seed=1)
    Y[1, 7] = np.nan
    xhat0 = X[0] + np.array([0.1, -0.1, 0.05, 0, 0, 0])
    Xhat = run_observer(X, CAR.h(X), A, C, K, Y, xhat0)
    for i in range(4):
        x = xhat0.copy()
        for t in range(len(U)):
            dx = x - X[t]
            corr = 0.0 if np.isnan(Y[i, t]).any() else K[t] @ (Y[i, t] - X[t, :2] - C[t] @ dx)
            x = X[t + 1] + A[t] @ dx + corr
            np.testing.assert_allclose(Xhat[i, t + 1], x, atol=1e-12)
    # noise-free measurements: the error of the always-observable part (position, velocity)
    # decays fast; heading and turn rate, seen only through the thrust, decay after a transient
    clean = run_observer(X, CAR.h(X), A, C, K, CAR.h(X)[None], xhat0)[0] - X
    pv, hw = [0, 1, 3, 4], [2, 5]
    assert np.linalg.norm(clean[-1, pv]) < 0.05 * np.linalg.norm(clean[0, pv])
    peak = np.linalg.norm(clean[:, hw], axis=1).max()
    assert np.linalg.norm(clean[-1, hw]) < 0.2 * peak
    assert np.linalg.norm(clean[-1]) < np.linalg.norm(clean[0])


def test_monte_carlo_is_seeded_exact_and_scales_with_the_sensor() -> None:
    X, U = _plan()
    Y = sample_measurements(CAR, LIGHT, X, rollouts=1000, seed=3)
    dist = np.linalg.norm(Y - CAR.h(X)[None], axis=-1)
    assert np.all(dist <= LIGHT.size(X)[None] + 1e-12)
    np.testing.assert_array_equal(Y[:100], sample_measurements(CAR, LIGHT, X, 100, seed=3))
    assert not np.allclose(Y[:100], sample_measurements(CAR, LIGHT, X, 100, seed=4))
    a = monte_carlo(CAR, LIGHT, X, U, rollouts=2000, seed=7)
    b = monte_carlo(CAR, LIGHT, X, U, rollouts=2000, seed=7)
    assert a.scalars() == b.scalars()
    assert a.err_mean[0] == 0.0 and a.err_max.max() == a.max_error
    # the error is linear in the noise: doubling the set size doubles every statistic
    double = LightSourceSensor(K=0.1, y_s=LIGHT.y_s, r0=0.02, C=CAR.C)
    c = monte_carlo(CAR, double, X, U, rollouts=2000, seed=7)
    assert c.mean_integrated_error == pytest.approx(2 * a.mean_integrated_error)
    assert c.max_error == pytest.approx(2 * a.max_error)
    assert c.final_cov_trace == pytest.approx(4 * a.final_cov_trace)
    with pytest.raises(ValueError, match="rollouts"):
        monte_carlo(CAR, LIGHT, X, U, rollouts=0)
