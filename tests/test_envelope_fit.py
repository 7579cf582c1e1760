"""Envelope fits: recovery of a known convex size, valid envelopes of a non-convex one,
constraint generation against the direct solve, margin, weights, coordinates, infeasibility."""

from __future__ import annotations

import numpy as np
import pytest

from envelope.envelope_file import validate_envelope
from envelope.features import (
    Standardization,
    q_to_quadratic,
    quadratic_features,
    quadratic_to_q,
)
from envelope.fit import FitOptions, fit_envelope
from envelope.synthetic import QuadraticSize, SunRangeSize


def _states(M: int, seed: int) -> np.ndarray:
    """``[M, 6]`` states: positions at 10-30 m in random directions, velocities ~0.05 m/s."""
    rng = np.random.default_rng(seed)
    P = rng.normal(size=(M, 3))
    P *= rng.uniform(10.0, 30.0, (M, 1)) / np.linalg.norm(P, axis=1, keepdims=True)
    return np.hstack([P, rng.normal(0.0, 0.05, (M, 3))])


def _true_quadratic() -> QuadraticSize:
    """A convex quadratic size whose standardized ``Q_u`` is diagonally dominant."""
    Q = np.diag([1e-4, 1.2e-4, 0.8e-4, 0.5, 0.4, 0.6])
    Q[0, 1] = Q[1, 0] = 2e-5
    Q[0, 3] = Q[3, 0] = 2e-4
    Q[4, 5] = Q[5, 4] = 0.05
    return QuadraticSize(Q=Q, b=np.array([2e-3, -1e-3, 0.0, 0.1, 0.0, -0.05]), c=0.05)


def test_features_round_trip() -> None:
    rng = np.random.default_rng(1)
    A = rng.normal(size=(4, 4))
    Q, b, c = A + A.T, rng.normal(size=4), 0.7
    q = quadratic_to_q(Q, b, c)
    Q2, b2, c2 = q_to_quadratic(q, 4)
    np.testing.assert_allclose(Q2, Q)
    np.testing.assert_allclose(b2, b)
    assert c2 == c
    X = rng.normal(size=(10, 4))
    np.testing.assert_allclose(
        quadratic_features(X) @ q, np.einsum("mi,ij,mj->m", X, Q, X) + X @ b + c
    )
    std = Standardization(mu=rng.normal(size=4), s=rng.uniform(0.5, 2.0, 4), ell=3.0)
    Qp, bp, cp_ = std.to_physical(q)
    lam_u = std.ell * (quadratic_features(std.apply(X)) @ q)
    np.testing.assert_allclose(np.einsum("mi,ij,mj->m", X, Qp, X) + X @ bp + cp_, lam_u)


@pytest.mark.parametrize("form", ["lp", "lsq"])
def test_known_convex_quadratic_is_recovered(form: str) -> None:
    X = _states(600, seed=2)
    truth = _true_quadratic()
    fit = fit_envelope(X, truth(X), options=FitOptions(form=form))
    tol = 1e-6 if form == "lp" else 1e-4
    np.testing.assert_allclose(fit.Q, truth.Q, rtol=0, atol=tol * np.abs(truth.Q).max())
    np.testing.assert_allclose(fit.b, truth.b, rtol=0, atol=tol * np.abs(truth.b).max())
    assert abs(fit.c - truth.c) < tol * truth.c * 10
    assert np.all(fit(X) >= truth(X))  # 100% training coverage, no tolerance
    assert fit.info["rank_X"] == 28 and not fit.info["box_active"]


@pytest.mark.parametrize("form", ["lp", "lsq"])
def test_nonconvex_size_gets_a_valid_upper_envelope(form: str) -> None:
    X = _states(1500, seed=3)
    L = SunRangeSize()(X)
    fit = fit_envelope(X, L, options=FitOptions(form=form))
    gap = fit(X) - L
    assert gap.min() >= 0.0  # no training violation at all
    assert gap.mean() > 1e-3 and fit.objective > 0  # a quadratic cannot follow the step: a gap
    env = fit.envelope("max", {}, {})
    validate_envelope(env, state_dim=6)
    assert np.linalg.eigvalsh(fit.Q)[0] >= -1e-12 * np.abs(fit.Q).max()
    assert fit.active.size >= 1


@pytest.mark.parametrize("form", ["lp", "lsq"])
def test_constraint_generation_matches_direct_solve(form: str) -> None:
    M = 5000
    X = _states(M, seed=4)
    rng = np.random.default_rng(5)
    L = SunRangeSize()(X) * (1.0 + 0.2 * rng.uniform(size=M))
    direct = fit_envelope(X, L, options=FitOptions(form=form, method="direct"))
    cg = fit_envelope(X, L, options=FitOptions(form=form, method="cg"))
    assert cg.info["method"] == "cg" and cg.info["working_set"] < M / 5
    assert abs(cg.objective - direct.objective) <= 1e-6 * abs(direct.objective)
    np.testing.assert_array_equal(cg.active, direct.active)
    assert np.max(np.abs(cg(X) - direct(X))) < 1e-5 * L.max()


def test_margin_weights_and_gap_cap() -> None:
    X = _states(800, seed=6)
    L = SunRangeSize()(X)
    fit = fit_envelope(X, L, options=FitOptions(margin=0.02))
    assert np.all(fit(X) >= L + 0.02)
    # Weighting the far states 50x cannot increase their total gap (optimality of both LPs).
    far = np.linalg.norm(X[:, :3], axis=1) > 25.0
    plain = fit_envelope(X, L)
    weighted = fit_envelope(X, L, weights=np.where(far, 50.0, 1.0))
    gap_plain, gap_weighted = (plain(X) - L)[far].sum(), (weighted(X) - L)[far].sum()
    assert gap_weighted < 0.9 * gap_plain
    capped = fit_envelope(X, L, options=FitOptions(max_gap=1.0))
    assert np.all(capped(X) - L <= 1.0 + 1e-9)
    for form in ("lp", "lsq"):
        with pytest.raises(ValueError, match="infeasible"):
            fit_envelope(X, L, options=FitOptions(form=form, max_gap=0.01))
    with pytest.raises(ValueError, match="max_gap"):
        FitOptions(margin=0.1, max_gap=0.05)


def test_coordinates_subset_and_constant_coordinates() -> None:
    X = _states(400, seed=7)
    L = SunRangeSize()(X)
    fit = fit_envelope(X, L, coords=[0, 1, 2])
    assert fit.coords == (0, 1, 2)
    assert np.all(fit.Q[3:] == 0) and np.all(fit.Q[:, 3:] == 0) and np.all(fit.b[3:] == 0)
    X0 = X.copy()
    X0[:, 3:] = 0.0  # a grid without velocities
    fit0 = fit_envelope(X0, L)
    assert fit0.coords == (0, 1, 2) and fit0.dropped == (3, 4, 5)
    assert np.all(fit0(X0) >= L)
    with pytest.raises(ValueError, match="at least 28 training states"):
        fit_envelope(X[:20], L[:20])
    with pytest.raises(ValueError, match="NaN or inf"):
        fit_envelope(X, np.where(np.arange(400) == 3, np.nan, L))
