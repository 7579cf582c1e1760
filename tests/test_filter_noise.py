"""The Kalman filter's measurement covariance from the sensor's calibrated error model
(``[evaluate.loop] filter_noise = "calibrated"``): the update, the loop's consistency, the
margin, the refusals."""

from __future__ import annotations

import numpy as np
import pytest

from eatraj.config import to_dict
from planner import kalman
from planner.closed_loop import ClosedLoopConfig, Flight, fly
from planner.cw import ClohessyWiltshire
from planner.margin import MarginLoop, chance_margin, closed_loop_dispersion
from planner.rendezvous import Rendezvous, default_envelope
from planner.rendezvous_scenario import RendezvousScenario
from planner.sensor_error import BALL, RadialError, line_of_sight
from planner.sensors import QuadraticSensor

MODEL = ClohessyWiltshire(2.0)
SENSOR = QuadraticSensor.from_envelope(default_envelope())
X0 = np.array([7.0, 20.0, 10.0, 0.1, -0.05, -0.05])
LOS_DOMINANT = RadialError(bias=0.0, radial_var=0.2, lateral_var=0.002)
"""Almost all of the error along the line of sight, as the rendered sensor's (kappa_l 100x
smaller than the ball's)."""


def _plan(T: int = 60) -> tuple[np.ndarray, np.ndarray]:
    s = np.linspace(0.0, 1.0, T)[:, None]
    U = -2e-3 * np.hstack([np.cos(3 * s), np.sin(2 * s), 0.5 * np.ones_like(s)])
    return MODEL.rollout(X0, U), U


class GaussianMeasure:
    """``y = p + z``, ``z ~ N(0, cov)`` of an error model at the true state (white in time)."""

    def __init__(self, sensor, error: RadialError, seed: int) -> None:
        self.sensor, self.error = sensor, error
        self.rng = np.random.default_rng(seed)

    def __call__(self, t: int, X: np.ndarray) -> np.ndarray:
        cov = self.error.covariance(self.sensor.size(X), line_of_sight(X[:, :3]))
        z = np.einsum(
            "rij,rj->ri", np.linalg.cholesky(cov), self.rng.standard_normal(X[:, :3].shape)
        )
        return X[:, :3] + z


def test_a_covariance_update_is_the_isotropic_one_for_an_isotropic_covariance() -> None:
    rng = np.random.default_rng(0)
    R, C = 5, MODEL.C
    xhat, Y = rng.normal(size=(R, 6)), rng.normal(size=(R, 3))
    A = rng.normal(size=(R, 6, 6))
    P = A @ np.swapaxes(A, -1, -2) + np.eye(6)
    var = rng.uniform(0.1, 1.0, R)
    a = kalman.update(xhat, P, C, Y, var, None)
    b = kalman.update(xhat, P, C, Y, var[:, None, None] * np.eye(3), None)
    np.testing.assert_allclose(b.xhat, a.xhat, rtol=1e-12)
    np.testing.assert_allclose(b.P, a.P, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(b.d2, a.d2, rtol=1e-12)


def test_the_ball_error_models_filter_covariance_is_the_ball_covariance() -> None:
    Lam, n = np.array([0.3, 2.0]), line_of_sight(np.array([[1.0, 2.0, 2.0], [0.0, -5.0, 0.0]]))
    expected = kalman.ball_covariance(Lam)[:, None, None] * np.eye(3)
    np.testing.assert_allclose(BALL.filter_covariance(Lam, n), expected, atol=1e-15)
    biased = RadialError(bias=0.3, radial_var=0.1, lateral_var=0.01)
    cov = biased.filter_covariance(Lam, n)
    np.testing.assert_allclose(np.einsum("ti,tij,tj->t", n, cov, n), Lam**2 * (0.1 + 0.09))


def test_the_calibrated_filter_is_consistent_with_a_line_of_sight_sensor_the_ball_one_is_not() -> (
    None
):
    """With a sensor whose error lies along the line of sight, the filter that models it has
    its NEES in the 95 % band and a smaller estimation error than the ball filter on the same
    measurements and disturbances; the ball filter overstates the lateral noise (NEES below)."""
    X, U = _plan()
    R = 400
    metrics = {}
    for noise in ("ball", "calibrated"):
        cfg = ClosedLoopConfig(filter_noise=noise)
        f = Flight(MODEL, X, U, SENSOR, cfg, R, 11, 0, 10.0, noise=LOS_DOMINANT)
        fly([f], GaussianMeasure(SENSOR, LOS_DOMINANT, 5))
        metrics[noise] = f.metrics()
    cal, ball = metrics["calibrated"], metrics["ball"]
    lo, hi = cal["nees_band_95"]
    assert lo <= cal["nees_mean"] <= hi, (cal["nees_mean"], lo, hi)
    assert ball["nees_mean"] < lo
    gain = ball["mean_estimation_error"] - cal["mean_estimation_error"]
    assert gain > 3 * np.hypot(ball["mean_estimation_error_se"], cal["mean_estimation_error_se"])


def test_the_margins_dispersion_follows_the_calibrated_filter() -> None:
    """The recursion with the calibrated filter predicts the normal deviation of 2,000
    roll-outs of the simulator with that filter and sensor (10 %), and differs from the ball
    filter's prediction by more than that."""
    rz = Rendezvous(RendezvousScenario(nodes=30, dt=10.0), default_envelope())
    plan = rz.plan(1.0)
    n = line_of_sight(plan.X[:, :3])
    cfg = ClosedLoopConfig(filter_noise="calibrated")
    R = 2000
    f = Flight(rz.model, plan.X, plan.U, rz.sensor, cfg, R, 11, 0, 10.0, noise=LOS_DOMINANT)
    fly([f], GaussianMeasure(rz.sensor, LOS_DOMINANT, 7))
    measured = np.einsum("rti,ti->rt", f.X_true[..., :3] - plan.X[:, :3], n).std(axis=0, ddof=1)
    sd = {}
    for noise in ("ball", "calibrated"):
        loop = MarginLoop(rz.model, rz.sensor, ClosedLoopConfig(filter_noise=noise), LOS_DOMINANT)
        sd[noise] = chance_margin(closed_loop_dispersion(loop, plan.X, plan.U), n, 1.0)
    np.testing.assert_allclose(measured, sd["calibrated"], rtol=0.1)
    assert np.max(np.abs(sd["ball"] / sd["calibrated"] - 1.0)) > 0.1


def test_a_calibrated_filter_without_an_error_model_and_an_unknown_model_are_refused() -> None:
    X, U = _plan(10)
    with pytest.raises(ValueError, match="needs the sensor's calibrated error model"):
        Flight(MODEL, X, U, SENSOR, ClosedLoopConfig(filter_noise="calibrated"), 2, 0, 0, 10.0)
    with pytest.raises(ValueError, match="filter_noise: unknown model 'tiny'"):
        ClosedLoopConfig(filter_noise="tiny")
    with pytest.raises(ValueError, match="filter_noise = 'calibrated' is the Kalman filter's"):
        ClosedLoopConfig(estimator="luenberger", filter_noise="calibrated")


def test_the_default_filter_noise_is_left_out_of_configs_and_hashes() -> None:
    assert "filter_noise" not in to_dict(ClosedLoopConfig())
    assert to_dict(ClosedLoopConfig(filter_noise="calibrated"))["filter_noise"] == "calibrated"
