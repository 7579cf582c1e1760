"""Sensor sizes: numeric vs cvxpy forms, ball maximization, Lipschitz bounds, envelope loading."""

from __future__ import annotations

import cvxpy as cp
import numpy as np
import pytest

from envelope.envelope_file import QuadraticEnvelope
from planner.sensors import LightSourceSensor, QuadraticSensor, Sensor

C = np.hstack([np.eye(2), np.zeros((2, 4))])


def _sensors() -> list[Sensor]:
    rng = np.random.default_rng(0)
    M = rng.normal(size=(6, 6))
    return [
        LightSourceSensor(K=0.3, y_s=np.array([1.0, 0.0]), r0=0.02, C=C),
        QuadraticSensor(Q=0.05 * M @ M.T, b=rng.normal(size=6) * 0.1, c=0.5),
    ]


@pytest.mark.parametrize("sensor", _sensors(), ids=["light", "quadratic"])
def test_cvx_forms_match_numeric(sensor: Sensor) -> None:
    rng = np.random.default_rng(1)
    X = rng.normal(size=(7, 6))
    r = rng.uniform(0.01, 0.5, size=7)
    np.testing.assert_allclose(sensor.size_cvx(cp.Constant(X)).value, sensor.size(X), rtol=1e-9)
    for method in ("ball", "exact"):
        numeric = sensor.lipschitz_term(X, r, method)
        expr, extra = sensor.lipschitz_term_cvx(cp.Constant(X), r, method)
        assert extra == []
        np.testing.assert_allclose(expr.value, numeric, rtol=1e-9)
        # DPP in a problem around a parametrized point, with a radius parameter; its optimum
        # value is the numeric bound (dX is pinned to 0)
        dX, Xk, rp = cp.Variable((7, 6)), cp.Parameter((7, 6)), cp.Parameter(7, nonneg=True)
        term, extra = sensor.lipschitz_term_cvx(Xk + dX, rp, method)
        prob = cp.Problem(cp.Minimize(cp.sum(term)), [dX == 0, *extra])
        assert prob.is_dpp()
        Xk.value, rp.value = X, r
        prob.solve()
        assert prob.value == pytest.approx(numeric.sum(), rel=1e-6)


@pytest.mark.parametrize("sensor", _sensors(), ids=["light", "quadratic"])
def test_ball_maximum_and_lipschitz_bounds(sensor: Sensor) -> None:
    rng = np.random.default_rng(2)
    X = rng.normal(size=(5, 6))
    r = np.array([0.05, 0.1, 0.3, 0.5, 1.0])
    closed = sensor.max_on_ball(X, r)
    numeric = Sensor.max_on_ball(sensor, X, r)  # generic sphere search
    D = rng.normal(size=(4000, 6))
    D /= np.linalg.norm(D, axis=1, keepdims=True)
    U = rng.uniform(size=(4000, 1)) ** (1 / 6)
    pts = X[:, None] + r[:, None, None] * D[None] * U[None]  # uniform in each ball
    sampled = sensor.size(pts).max(axis=1)
    assert np.all(numeric >= sampled - 1e-9)  # the search beats random points
    assert np.all(closed >= numeric - 1e-6)  # closed forms are exact or over-estimates
    if isinstance(sensor, LightSourceSensor):
        np.testing.assert_allclose(closed, numeric, rtol=1e-6)  # exact here
    dist = np.linalg.norm(pts - X[:, None], axis=-1)
    change = np.abs(sensor.size(pts) - sensor.size(X)[:, None])
    for method in ("ball", "exact"):
        L = sensor.lipschitz(X, r, method)
        assert np.all(change <= L[:, None] * dist + 1e-12), method  # Eq:Lbound on the ball
    assert np.all(sensor.lipschitz(X, r, "exact") <= sensor.lipschitz(X, r, "ball"))


def test_light_source_values_and_validation() -> None:
    s = LightSourceSensor(K=0.5, y_s=np.array([1.0, 0.0]), r0=0.1, C=C)
    x = np.array([1.0, 2.0, 0, 0, 0, 0])
    assert s.size(x) == pytest.approx(0.5 * 2.0 + 0.1)
    assert s.lipschitz(x, 0.2, "exact") == pytest.approx(0.5)
    assert s.lipschitz(x, 0.2, "ball") == pytest.approx(2 * (1.1 + 0.1) / 0.2)
    with pytest.raises(ValueError, match="K and r0"):
        LightSourceSensor(K=-1.0, y_s=np.zeros(2), r0=0.1, C=C)
    with pytest.raises(ValueError, match="unknown Lipschitz method"):
        s.lipschitz(x, 0.2, "nope")


def test_quadratic_from_envelope_and_psd_check() -> None:
    env = QuadraticEnvelope(Q=np.diag([1.0, 2, 3, 0, 0, 0]), b=np.ones(6), c=0.2)
    s = QuadraticSensor.from_envelope(env)
    x = np.arange(6.0)
    assert s.size(x) == pytest.approx(env(x))
    g = 2 * env.Q @ x + env.b
    assert s.lipschitz(x, 0.5, "exact") == pytest.approx(np.linalg.norm(g) + 3 * 0.5)
    with pytest.raises(ValueError, match="not positive semidefinite"):
        QuadraticSensor(Q=-np.eye(6), b=np.zeros(6), c=0.0)
    with pytest.raises(ValueError, match="finite"):
        QuadraticSensor(Q=np.eye(6) * np.nan, b=np.zeros(6), c=0.0)
