"""The certified lower bound (planner.certificate) against the optimized D_O, and its parts."""

from __future__ import annotations

import cvxpy as cp
import numpy as np
import pytest
from scipy.optimize import minimize

from planner.certificate import (
    CertificateSurrogate,
    certified_D_lower,
    envelope_terms,
    output_remainder_bound,
    project_multipliers,
    separation_matrix,
    separation_multipliers,
    sphere_quadratic_bound,
)
from planner.certificate_sdp import NodeTerms, weighted_separation_sdp
from planner.cw import ClohessyWiltshire
from planner.dubins import DubinsCar
from planner.observability import (
    D_lower,
    linearize,
    optimized_D_O,
    transition_products,
)
from planner.rendezvous import default_envelope
from planner.sensors import LightSourceSensor, QuadraticSensor

CW = ClohessyWiltshire(dt=5.0)
DUBINS = DubinsCar(dt=0.2)


def _cw_case(rng: np.random.Generator, full_state: bool) -> tuple[np.ndarray, np.ndarray, object]:
    """A random 40-node CW trajectory from 12-30 m and a random convex quadratic envelope."""
    direction = rng.normal(size=3)
    p0 = rng.uniform(12, 30) * direction / np.linalg.norm(direction)
    x0 = np.concatenate([p0, rng.uniform(-0.05, 0.05, 3)])
    U = rng.normal(size=(39, 3)) * 2e-4
    X = CW.rollout(x0, U)
    if full_state:  # velocity-dependent: only the quadratic form (step 3a) applies
        M = rng.normal(size=(6, 6))
        Q = 1e-4 * (M @ M.T) / 6 + np.diag([0, 0, 0, 1, 1, 1]) * rng.uniform(0, 0.5)
        sensor = QuadraticSensor(Q, rng.normal(size=6) * 1e-3, rng.uniform(0.02, 0.1))
        if np.min(sensor.size(X)) <= 0:
            sensor = QuadraticSensor(Q, np.zeros(6), rng.uniform(0.02, 0.1))
    else:  # the default envelope's family, with a random Sun side and size
        s = rng.normal(size=3)
        env = default_envelope(
            tuple(s), rng.uniform(1e-4, 5e-4), rng.uniform(8, 16), rng.uniform(0.01, 0.08)
        )
        sensor = QuadraticSensor.from_envelope(env)
    return X, U, sensor


def test_cw_certificate_never_exceeds_the_optimized_degree_of_observability() -> None:
    rng = np.random.default_rng(20)
    positive, gaps, stacked_positive = 0, [], 0
    cases = 0
    for k in range(6):
        X, U, sensor = _cw_case(rng, full_state=k % 3 == 2)
        for eps in ((0.3, 1.0), (1.0, 3.0), (0.3, 3.0))[k % 3]:
            cert = certified_D_lower(CW, sensor, X, U, eps)
            D_O, _ = optimized_D_O(
                CW, sensor, X, U, eps, n_samples=400, starts=6, seed=k, extra=cert.d[None]
            )
            assert 0.0 <= cert.value <= D_O + 1e-9 * max(1.0, D_O), (k, eps, cert.value, D_O)
            cases += 1
            if cert.value > 0:
                positive += 1
                gaps.append(cert.value / D_O)
            A, C = linearize(CW, X, U)
            stacked_positive += D_lower(sensor, X, A, C, eps, "stacked", "exact") > 0
    # Not vacuous: the bound is positive in a good share of the cases, within a measured factor
    # of D_O where it is, and well above the stacked bound of Eq:Obs_lb2 (positive nowhere).
    assert positive >= cases // 3, positive
    assert np.median(gaps) > 0.5, gaps
    assert stacked_positive == 0


def test_dubins_certificate_never_exceeds_the_optimized_degree_of_observability() -> None:
    # A precise sensor (sizes ~1e-5) at small eps: here the nonlinear remainder (step 2) is a
    # large part of the bound, so the test exercises it rather than the linear parts alone.
    sensor = LightSourceSensor(K=1e-5, y_s=np.array([1.0, 0.0]), r0=1e-6, C=DUBINS.C)
    positive, cases = 0, 0
    x0 = np.array([1.0, 1.0, -np.pi, 0.0, 0.0, 0.0])
    for k in range(3):
        s = np.linspace(0, 6, 40)
        U = np.stack([0.3 * np.sin(s + k), 0.3 * np.cos((k + 1) * s * 2 / 3)], axis=1)
        X = DUBINS.rollout(x0, U)
        for eps in (1e-3, 3e-3, 0.05):
            cert = certified_D_lower(DUBINS, sensor, X, U, eps)
            D_O, _ = optimized_D_O(
                DUBINS,
                sensor,
                X,
                U,
                eps,
                n_samples=300,
                starts=3,
                seed=k,
                extra=cert.d[None],
                max_evaluations=600,
            )
            assert 0.0 <= cert.value <= D_O, (k, eps, cert.value, D_O)
            rho = output_remainder_bound(DUBINS, X, U, eps)
            cases += 1
            positive += cert.value > 0
            if cert.value > 0:
                assert rho.sum() > 0.05 * cert.value  # the remainder term is not negligible
    assert positive >= cases // 3, positive


def test_dubins_remainder_bound_holds_and_is_not_loose_by_orders() -> None:
    rng = np.random.default_rng(3)
    s = np.linspace(0, 6, 40)
    U = np.stack([0.5 * np.sin(s), 0.4 * np.cos(s * 2 / 3)], axis=1)
    X = DUBINS.rollout(np.array([1.0, 1.0, -np.pi, 0.2, 0.0, 0.3]), U)
    A, C = linearize(DUBINS, X, U)
    Phi = transition_products(A)
    for eps in (1e-3, 0.05, 0.4):
        D = rng.normal(size=(2000, 6))
        D = eps * D / np.linalg.norm(D, axis=1, keepdims=True)
        D[:2, :] = 0
        D[0, 2], D[1, 5] = eps, eps  # pure heading and pure turn-rate deviations
        E = DUBINS.rollout(X[0] + D, U) - X[:, None]  # [T+1, k, n]
        W = np.einsum("pn,tkn->tkp", DUBINS.C, E - np.einsum("tij,kj->tki", Phi, D))
        actual = np.linalg.norm(W, axis=-1).max(axis=1)  # [T+1]
        rho = output_remainder_bound(DUBINS, X, U, eps)
        assert np.all(actual <= rho * (1 + 1e-9) + 1e-12)
        assert actual[-1] >= 0.05 * rho[-1]  # a proof with a sharp term, not a blanket


def test_separation_sdp_is_the_infimum_of_the_sum_of_norms() -> None:
    T = 40
    Phi = transition_products(np.broadcast_to(CW.A, (T, 6, 6)))
    B = CW.C @ Phi
    K = separation_matrix(B, separation_multipliers(B))
    lam = np.linalg.eigvalsh(K)[0]
    rng = np.random.default_rng(0)
    Z = rng.normal(size=(20000, 6))
    Z /= np.linalg.norm(Z, axis=1, keepdims=True)
    sampled = np.linalg.norm(np.einsum("tpn,kn->tkp", B, Z), axis=-1).sum(axis=0).min()
    stacked = np.linalg.svd(B.reshape(-1, 6), compute_uv=False)[-1]
    assert lam <= sampled  # a lower bound of the infimum (step 4)
    assert lam > 3 * stacked  # and much tighter than sigma_min(O_T)

    def N(z: np.ndarray) -> float:
        return float(np.linalg.norm(B @ (z / np.linalg.norm(z)), axis=-1).sum())

    best = min(minimize(N, Z[i], method="Powell").fun for i in range(5))
    assert lam == pytest.approx(best, rel=1e-3)


def test_node_weights_only_raise_the_bound() -> None:
    # The weighted SDP (step 1) contains theta = 1: its bound is at least the every-node one,
    # and on these cases strictly higher somewhere (the weights are not idle).
    rng = np.random.default_rng(5)
    gains = []
    for k in range(4):
        X, U, sensor = _cw_case(rng, full_state=False)
        eps = (0.5, 1.0, 2.0, 3.0)[k]
        Phi = transition_products(np.broadcast_to(CW.A, (U.shape[0], 6, 6)))
        B = CW.C @ Phi
        G, H = envelope_terms(sensor, X, Phi)
        costs = 2.0 * sensor.size(X)
        ones = np.ones(X.shape[0])
        _, R, _ = weighted_separation_sdp(NodeTerms(B, ones, costs, G, H), eps, lower=ones)
        K = separation_matrix(B, project_multipliers(R, ones))
        M = K / eps - H.sum(axis=0)
        every = sphere_quadratic_bound(M, G.sum(axis=0), eps).value - costs.sum()
        cert = certified_D_lower(CW, sensor, X, U, eps)
        assert cert.bound >= every - 1e-6 * max(1.0, abs(every)), (k, cert.bound, every)
        assert np.all((cert.weights >= 0) & (cert.weights <= 1))
        gains.append(cert.bound - every)
    assert max(gains) > 0.1, gains


def test_sphere_quadratic_bound_is_below_and_near_the_minimum() -> None:
    rng = np.random.default_rng(1)
    for _ in range(5):
        M0 = rng.normal(size=(4, 4))
        M, G, eps = (M0 + M0.T) / 2, rng.normal(size=4), rng.uniform(0.3, 2)
        sb = sphere_quadratic_bound(M, G, eps)
        Z = rng.normal(size=(200000, 4))
        Z = eps * Z / np.linalg.norm(Z, axis=1, keepdims=True)
        sampled = np.min(np.einsum("ki,ij,kj->k", Z, M, Z) - Z @ G)
        assert sb.value <= sampled + 1e-9
        assert sb.value >= sampled - 0.02 * (1 + abs(sampled))
        assert np.linalg.norm(sb.d) == pytest.approx(eps)


def test_surrogate_is_concave_valid_and_below_the_certificate() -> None:
    rng = np.random.default_rng(7)
    X, U, sensor = _cw_case(rng, full_state=False)
    eps = 1.0
    sur = CertificateSurrogate(CW, sensor, U.shape[0], eps)
    expr = sur.cvx(cp.Constant(X))
    assert expr.is_concave()
    assert expr.value == pytest.approx(sur.value(X))
    cert = certified_D_lower(CW, sensor, X, U, eps)
    assert sur.kappa(X) > 0 and sur.value(X) <= cert.bound + 1e-9
    D_O, _ = optimized_D_O(CW, sensor, X, U, eps, n_samples=400, starts=4)
    assert max(sur.value(X), 0.0) <= D_O
    for _ in range(10):
        X1, X2 = X + rng.normal(size=X.shape), X + 3 * rng.normal(size=X.shape)
        mid = sur.cvx(cp.Constant((X1 + X2) / 2)).value
        assert mid >= (sur.cvx(cp.Constant(X1)).value + sur.cvx(cp.Constant(X2)).value) / 2 - 1e-9


def test_bad_inputs_name_the_problem() -> None:
    rng = np.random.default_rng(2)
    X, U, sensor = _cw_case(rng, full_state=True)
    with pytest.raises(ValueError, match="epsilon"):
        certified_D_lower(CW, sensor, X, U, 0.0)
    with pytest.raises(ValueError, match="unmeasured|does not"):
        CertificateSurrogate(CW, sensor, U.shape[0], 1.0)
    s = np.linspace(0, 6, 20)
    Ud = np.stack([0.3 * np.sin(s), 0.3 * np.cos(s)], axis=1)
    Xd = DUBINS.rollout(np.array([1.0, 1.0, -np.pi, 0, 0, 0]), Ud)
    quad = QuadraticSensor(np.eye(6) * 1e-3, np.zeros(6), 0.01)
    with pytest.raises(ValueError, match="no proven bound"):
        certified_D_lower(DUBINS, quad, Xd, Ud, 0.01)
