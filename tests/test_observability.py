"""Transition products, s1/s2, the lower bound D_O^l vs the sampled D_O, and the surrogate."""

from __future__ import annotations

import cvxpy as cp
import numpy as np
import pytest

from planner.cw import ClohessyWiltshire
from planner.dubins import DubinsCar
from planner.observability import (
    D_lower,
    linearize,
    observability_factors,
    optimized_D_O,
    surrogate_cvx,
    transition_products,
    tube_distance,
)
from planner.sensors import LightSourceSensor, QuadraticSensor

DUBINS = DubinsCar(dt=0.2)
X0 = np.array([1.0, 1.0, -np.pi, 0.0, 0.0, 0.0])


def _dubins_trajectory(k: int, T: int = 50) -> tuple[np.ndarray, np.ndarray]:
    s = np.linspace(0, 6, T)
    U = np.stack([0.3 * np.sin(s + k), 0.3 * np.cos((k + 1) * s * 2 / 3)], axis=1)
    return DUBINS.rollout(X0, U), U


def _cw_trajectory() -> tuple[ClohessyWiltshire, np.ndarray, np.ndarray]:
    model = ClohessyWiltshire(dt=2.0)
    U = np.random.default_rng(3).normal(size=(20, 3)) * 1e-3
    return model, model.rollout(np.array([7.0, 20.0, 10.0, 0, 0, 0]), U), U


def test_transition_products_and_factors() -> None:
    X, U = _dubins_trajectory(0, T=13)
    A, C = linearize(DUBINS, X, U)
    Phi = transition_products(A)
    P = np.eye(6)
    for t in range(A.shape[0] + 1):
        np.testing.assert_allclose(Phi[t], P, atol=1e-12)
        if t < A.shape[0]:
            P = A[t] @ P
    fac = observability_factors(A, C, "stacked")
    O_T = np.concatenate([C[t] @ Phi[t] for t in range(14)])
    assert fac.s1 == pytest.approx(np.linalg.svd(O_T, compute_uv=False)[-1])
    np.testing.assert_allclose(fac.s2, [np.linalg.norm(Phi[t], 2) for t in range(14)])
    paper = observability_factors(A, C, "paper")
    assert paper.s1.shape == (14,)
    assert paper.s1[3] == pytest.approx(np.linalg.svd(C[3] @ Phi[3], compute_uv=False)[-1])
    with pytest.raises(ValueError, match="bound form"):
        observability_factors(A, C, "other")


def _cases():
    light = LightSourceSensor(K=5e-4, y_s=np.array([1.0, 0.0]), r0=1e-4, C=DUBINS.C)
    for k in range(3):
        X, U = _dubins_trajectory(k)
        for eps in (0.05, 0.2, 0.4):
            yield DUBINS, light, X, U, eps
    model, X, U = _cw_trajectory()
    quad = QuadraticSensor(np.diag([1.0, 1, 1, 0, 0, 0]) * 1e-6, np.zeros(6), 5e-4)
    for eps in (0.1, 1.0, 2.0):
        yield model, quad, X, U, eps


def test_lower_bound_below_sampled_degree_of_observability() -> None:
    positive = 0
    paper_exceeds = 0
    for model, sensor, X, U, eps in _cases():
        A, C = linearize(model, X, U)
        D_O, _ = optimized_D_O(model, sensor, X, U, eps, n_samples=500, starts=0)
        for method in ("ball", "exact"):
            bound = D_lower(sensor, X, A, C, eps, "stacked", method)
            assert 0.0 <= bound <= D_O, (type(model).__name__, eps, method)
            positive += bound > 0
        paper_exceeds += D_lower(sensor, X, A, C, eps, "paper", "exact") > D_O
    assert positive >= 6  # the check is not vacuous
    assert paper_exceeds >= 1  # the erratum: the printed form is not a lower bound


@pytest.mark.parametrize("method", ["ball", "exact"])
def test_surrogate_is_concave_and_matches_the_bound(method: str) -> None:
    rng = np.random.default_rng(5)
    M = rng.normal(size=(6, 6))
    sensors = [
        LightSourceSensor(K=0.2, y_s=np.array([1.0, 0.0]), r0=0.01, C=DUBINS.C),
        QuadraticSensor(0.05 * M @ M.T, rng.normal(size=6) * 0.1, 0.3),
    ]
    X, U = _dubins_trajectory(1, T=20)
    A, C = linearize(DUBINS, X, U)
    eps = 0.1
    fac = observability_factors(A, C, "stacked")
    r = fac.s2 * eps
    for sensor in sensors:
        expr, extra = surrogate_cvx(sensor, cp.Constant(X), fac.s1 * eps, r, method)
        assert extra == [] and expr.is_concave()
        assert expr.value == pytest.approx(D_lower(sensor, X, A, C, eps, "stacked", method, False))

        def value(Z: np.ndarray, sensor=sensor) -> float:
            return surrogate_cvx(sensor, cp.Constant(Z), fac.s1 * eps, r, method)[0].value

        for _ in range(20):
            X1, X2 = X + rng.normal(size=X.shape), X + 2 * rng.normal(size=X.shape)
            assert value((X1 + X2) / 2) >= (value(X1) + value(X2)) / 2 - 1e-10


def test_surrogate_is_dpp_in_a_trust_region_problem() -> None:
    X, U = _dubins_trajectory(2, T=20)
    A, C = linearize(DUBINS, X, U)
    fac = observability_factors(A, C, "stacked")
    rng = np.random.default_rng(6)
    M = rng.normal(size=(6, 6))
    for sensor in (
        LightSourceSensor(K=0.2, y_s=np.array([1.0, 0.0]), r0=0.01, C=DUBINS.C),
        QuadraticSensor(0.05 * M @ M.T, np.zeros(6), 0.3),
    ):
        Xk = cp.Parameter(X.shape)
        s1_eps, r = cp.Parameter(nonneg=True), cp.Parameter(X.shape[0], nonneg=True)
        dX = cp.Variable(X.shape)
        expr, extra = surrogate_cvx(sensor, Xk + dX, s1_eps, r, "ball")
        prob = cp.Problem(cp.Maximize(expr), [cp.abs(dX) <= 0.05, *extra])
        assert prob.is_dpp()
        Xk.value, s1_eps.value, r.value = X, fac.s1 * 0.1, fac.s2 * 0.1
        prob.solve()
        assert prob.status == "optimal"
        base = surrogate_cvx(sensor, cp.Constant(X), fac.s1 * 0.1, fac.s2 * 0.1, "ball")[0]
        assert prob.value >= base.value - 1e-7  # the trust region contains dX = 0


def test_optimized_D_O_improves_on_sampling_and_stays_on_the_sphere() -> None:
    light = LightSourceSensor(K=5e-4, y_s=np.array([1.0, 0.0]), r0=1e-4, C=DUBINS.C)
    model, X, U = _cw_trajectory()
    quad = QuadraticSensor(np.diag([1.0, 1, 1, 0, 0, 0]) * 1e-4, np.zeros(6), 0.02)
    improved = 0
    for m, sensor, (Xc, Uc), eps in (
        (DUBINS, light, _dubins_trajectory(0, T=30), 0.05),
        (model, quad, (X, U), 0.5),
        (model, quad, (X, U), 2.0),
    ):
        sampled, _ = optimized_D_O(m, sensor, Xc, Uc, eps, n_samples=300, starts=0)
        value, d = optimized_D_O(m, sensor, Xc, Uc, eps, n_samples=300, starts=3)
        assert np.linalg.norm(d) == pytest.approx(eps)
        assert value <= sampled + 1e-12
        Xd = m.rollout(Xc[0] + d, Uc)
        assert float(tube_distance(sensor, m, Xc, Xd)) == pytest.approx(value, abs=1e-9)
        improved += value < sampled - 1e-9
    assert improved >= 1
