"""Dubins car model (ap:dubin) and the LQ-tracking nominal of the scenario."""

from __future__ import annotations

import numpy as np
import pytest

from planner.btr import within
from planner.dubins import DubinsCar
from planner.dubins_plan import nominal
from planner.dubins_scenario import DubinsScenario
from planner.model import Model


def test_analytic_jacobians_match_finite_differences() -> None:
    car = DubinsCar(dt=0.2)
    rng = np.random.default_rng(0)
    X, U = rng.normal(size=(20, 6)), rng.normal(size=(20, 2))
    A, B = car.jac_f(X, U)
    A_fd, B_fd = Model.jac_f(car, X, U)
    np.testing.assert_allclose(A, A_fd, atol=1e-8)
    np.testing.assert_allclose(B, B_fd, atol=1e-8)
    np.testing.assert_allclose(car.jac_h(X), Model.jac_h(car, X), atol=1e-8)
    # the appendix's entries at zero turn rate and torque (d theta+/d u2 is dt^2/2, not dt^2/6)
    x = np.array([0, 0, 0.3, 0, 0, 0.0])
    A1, B1 = car.jac_f(x, np.array([0.7, 0.0]))
    dt, s, c = 0.2, np.sin(0.3), np.cos(0.3)
    assert A1[0, 2] == pytest.approx(-(dt**2) * 0.7 * s / 2)
    assert A1[1, 5] == pytest.approx(dt**3 * 0.7 * c / 6)
    assert B1[1, 1] == pytest.approx(dt**4 * 0.7 * c / 24)
    assert B1[2, 1] == pytest.approx(dt**2 / 2)
    with pytest.raises(ValueError, match="time step"):
        DubinsCar(dt=0.0)


def test_model_matches_fine_integration_of_the_ode() -> None:
    car = DubinsCar(dt=0.05)
    x = np.array([1.0, 1.0, -np.pi, 0.1, -0.2, 0.3])
    u = np.array([0.5, 0.4])
    fine, steps = x.copy(), 2000
    h = car.dt / steps
    for _ in range(steps):  # explicit Euler on the continuous dynamics
        px, py, th, vx, vy, om = fine
        fine = fine + h * np.array([vx, vy, om, u[0] * np.cos(th), u[0] * np.sin(th), u[1]])
    np.testing.assert_allclose(car.f(x, u), fine, atol=2e-5)


def test_nominal_reaches_the_goal_within_bounds() -> None:
    sc = DubinsScenario()
    X, U, stats = nominal(sc)
    assert X.shape == (sc.T + 1, 6) and U.shape == (sc.T, 2)
    np.testing.assert_allclose(X[0], sc.x0)
    assert stats["terminal_error"] < 1e-3
    assert within(X, U, sc.bounds())
    np.testing.assert_allclose(X, sc.model().rollout(X[0], U), atol=1e-12)
    with pytest.raises(ValueError, match="positive semidefinite"):
        DubinsScenario(Q=tuple(map(tuple, -np.eye(6))))
