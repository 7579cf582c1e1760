"""Chance-constrained keep-out (planner.margin): the margin, its SCvx integration, the closed loop."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from _tiny_data import config_error
from scipy.stats import binomtest

from eatraj.config import ConfigError, build
from eatraj.pipeline_config import SAFE_KEEPOUT_DELTA, PipelineConfig
from planner.closed_loop import ClosedLoopConfig, EnvelopeMeasure, Flight, fly
from planner.disturbances import Disturbances
from planner.margin import (
    MarginLoop,
    chance_margin,
    closed_loop_dispersion,
    closed_loop_response,
    keepout_margin,
    margin_terms,
)
from planner.rendezvous import Rendezvous, default_envelope
from planner.rendezvous_scenario import RendezvousScenario
from planner.sensor_error import BALL, RadialError, calibrate
from planner.sensors import QuadraticSensor

SHORT = {"nodes": 30, "dt": 10.0}
"""A short-horizon scenario (30 nodes, 290 s) that plans in about a second."""


@pytest.fixture(scope="module")
def short_plan():
    """The lambda_obs = 1 plan of the short scenario without a margin: ``(rz, plan)``."""
    rz = Rendezvous(RendezvousScenario(**SHORT), default_envelope())
    return rz, rz.plan(1.0)


def test_zero_uncertainty_gives_zero_margin_and_todays_plan(short_plan) -> None:
    rz0, today = short_plan
    quiet = ClosedLoopConfig(disturbances=Disturbances.none())
    m = keepout_margin(MarginLoop(rz0.model, rz0.sensor, quiet), today.X, today.U, 0.01)
    assert np.array_equal(m, np.zeros_like(m))
    rz = Rendezvous(RendezvousScenario(**SHORT, keepout_delta=0.01), default_envelope(), loop=quiet)
    plan = rz.plan(1.0)
    np.testing.assert_array_equal(plan.chance_margin, 0.0)
    np.testing.assert_allclose(plan.X, today.X, rtol=0, atol=1e-12)
    np.testing.assert_allclose(plan.U, today.U, rtol=0, atol=1e-15)


def test_margin_is_monotone_in_the_covariance() -> None:
    rng = np.random.default_rng(0)
    F = rng.standard_normal((20, 3, 3))
    G = rng.standard_normal((20, 3, 3))
    S1 = F @ np.swapaxes(F, -1, -2)
    S2 = S1 + G @ np.swapaxes(G, -1, -2)  # S2 >= S1 (Loewner)
    n = rng.standard_normal((20, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    m1, m2 = chance_margin(S1, n, 2.5), chance_margin(S2, n, 2.5)
    assert np.all(m1 > 0) and np.all(m2 >= m1)


def test_dispersion_scales_with_every_noise_source(short_plan) -> None:
    """Scaling every noise variance by c (P0, drag, thruster errors, Lambda^2) leaves the
    filter and LQR gains unchanged and scales the dispersion by c, the margin by sqrt(c); a
    larger drag alone enlarges the margin."""
    rz, plan = short_plan
    base = ClosedLoopConfig(min_Lambda=1e-6)
    c = 4.0
    d0 = base.disturbances
    big = dataclasses.replace(
        base,
        min_Lambda=1e-6 * np.sqrt(c),
        disturbances=Disturbances(
            accel_sigma=d0.accel_sigma * np.sqrt(c),
            magnitude_sigma=d0.magnitude_sigma * np.sqrt(c),
            pointing_sigma_rad=d0.pointing_sigma_rad * np.sqrt(c),
            P0=(c * d0.P0_array).tolist(),
        ),
    )
    env = default_envelope()
    k = np.sqrt(c)
    s2 = QuadraticSensor.from_envelope(
        dataclasses.replace(env, Q=env.Q * k, b=env.b * k, c=env.c * k)
    )
    S = closed_loop_dispersion(MarginLoop(rz.model, rz.sensor, base), plan.X, plan.U)
    S_big = closed_loop_dispersion(MarginLoop(rz.model, s2, big), plan.X, plan.U)
    np.testing.assert_allclose(S_big, c * S, rtol=1e-9, atol=1e-15)
    drag = dataclasses.replace(
        base, disturbances=dataclasses.replace(d0, accel_sigma=10 * d0.accel_sigma)
    )
    m = keepout_margin(MarginLoop(rz.model, rz.sensor, base), plan.X, plan.U, 0.01)
    m_drag = keepout_margin(MarginLoop(rz.model, rz.sensor, drag), plan.X, plan.U, 0.01)
    half = m.size // 2  # early on the margin is set by P0, which drag does not change
    assert np.all(m_drag >= m) and np.all(m_drag[half:] > m[half:])


def test_margin_shrinks_as_delta_grows(short_plan) -> None:
    rz, plan = short_plan
    loop = MarginLoop(rz.model, rz.sensor, ClosedLoopConfig())
    margins = [keepout_margin(loop, plan.X, plan.U, d) for d in (1e-4, 0.01, 0.2)]
    assert np.all(margins[0] > margins[1]) and np.all(margins[1] > margins[2])
    assert np.all(margins[2] > 0)


@pytest.mark.parametrize("delta", [0.0, 1.0, -0.1, 1.5, float("nan"), True, "0.01"])
def test_bad_delta_is_one_clear_line(delta) -> None:
    with pytest.raises(ValueError) as info:
        RendezvousScenario(keepout_delta=delta)
    message = str(info.value)
    assert "keepout_delta" in message and "\n" not in message


def test_predicted_dispersion_matches_the_closed_loop(short_plan) -> None:
    """The recursion's along-normal standard deviation matches that of 2,000 roll-outs of the
    simulator (envelope measurements (a), Kalman filter) within sampling error and the
    model's second-order terms (10 %)."""
    rz, plan = short_plan
    cfg = ClosedLoopConfig()
    R = 2000
    f = Flight(rz.model, plan.X, plan.U, rz.sensor, cfg, R, 11, 0, 10.0)
    fly([f], EnvelopeMeasure(rz.sensor, R, plan.X.shape[0], 11, 0))
    S = closed_loop_dispersion(MarginLoop(rz.model, rz.sensor, cfg), plan.X, plan.U)
    n = plan.X[:, :3] / np.linalg.norm(plan.X[:, :3], axis=1, keepdims=True)
    predicted = chance_margin(S, n, 1.0)
    dev = np.einsum("rti,ti->rt", f.X_true[..., :3] - plan.X[:, :3], n)
    measured = dev.std(axis=0, ddof=1)
    np.testing.assert_allclose(measured, predicted, rtol=0.1)


def test_closed_loop_violation_share_is_at_most_delta() -> None:
    """Plans with ``keepout_delta`` flown in closed loop (2,000 roll-outs, envelope measurements
    (a)): the share that enters the sphere (between nodes too) is at most ``delta`` within its
    Clopper-Pearson interval, where the unmargined plans enter it in most roll-outs."""
    delta, R = 0.05, 2000
    for k, lam in enumerate((0.0, 3.0)):
        shares = []
        for d in (None, delta):
            rz = Rendezvous(RendezvousScenario(**SHORT, keepout_delta=d), default_envelope())
            plan = rz.plan(lam)
            assert plan.converged
            f = Flight(rz.model, plan.X, plan.U, rz.sensor, ClosedLoopConfig(), R, 7, k, 10.0)
            fly([f], EnvelopeMeasure(rz.sensor, R, plan.X.shape[0], 7, k))
            v = f.metrics()["keepout_violations"]
            shares.append((v / R, binomtest(v, R).proportion_ci(0.95, method="exact")))
        (share0, _), (share, ci) = shares
        assert share0 > 0.5
        assert ci.low <= delta, (lam, share, ci)


def test_bad_delta_in_a_config_is_one_error_line_and_no_outputs(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    toml = "[scenario]\nkeepout_delta = 1.5\n"
    line = config_error(["plan", "rendezvous"], toml, tmp_path, capsys)
    assert "keepout_delta must lie in (0, 1)" in line


def test_ball_error_model_is_the_default_and_has_no_bias_part(short_plan) -> None:
    rz, plan = short_plan
    cfg = ClosedLoopConfig()
    m = keepout_margin(MarginLoop(rz.model, rz.sensor, cfg), plan.X, plan.U, 0.01)
    ball = MarginLoop(rz.model, rz.sensor, cfg, BALL)
    dispersion, bias = margin_terms(ball, plan.X, plan.U, 0.01)
    np.testing.assert_array_equal(bias, 0.0)
    np.testing.assert_allclose(dispersion, m, rtol=1e-12, atol=0)


def test_margin_is_monotone_in_the_systematic_terms(short_plan) -> None:
    """A larger bias bound c_b or radial variance kappa_r never lowers the margin; the bias
    raises it at every node after the first measurement."""
    rz, plan = short_plan
    cfg = ClosedLoopConfig()
    errors = [RadialError(b, v, 0.001) for b, v in ((0.0, 0.2), (0.1, 0.2), (0.2, 0.2), (0.2, 0.4))]
    margins = [
        keepout_margin(MarginLoop(rz.model, rz.sensor, cfg, e), plan.X, plan.U, 0.01)
        for e in errors
    ]
    for lo, hi in zip(margins, margins[1:], strict=False):
        assert np.all(hi >= lo)
    assert np.all(margins[1][1:] > margins[0][1:]) and np.all(margins[2][1:] > margins[1][1:])
    assert np.all(margins[3][-10:] > margins[2][-10:])


def test_bias_response_matches_the_closed_loop(short_plan) -> None:
    """A radial measurement bias beta Lambda(x) n moves the mean normal deviation of 2,000
    roll-outs (envelope noise (a) plus the bias) by the recursion's sum_s G[t, s] beta Lambda_s,
    within 4 standard errors plus 5 % at every node."""
    rz, plan = short_plan
    cfg = ClosedLoopConfig()
    R, beta = 2000, 0.3
    base = EnvelopeMeasure(rz.sensor, R, plan.X.shape[0], 5, 0)

    def biased(t: int, X: np.ndarray) -> np.ndarray:
        n = X[:, :3] / np.linalg.norm(X[:, :3], axis=1, keepdims=True)
        return base(t, X) + beta * rz.sensor.size(X)[:, None] * n

    n = plan.X[:, :3] / np.linalg.norm(plan.X[:, :3], axis=1, keepdims=True)
    means = []
    for measure in (base, biased):
        f = Flight(rz.model, plan.X, plan.U, rz.sensor, cfg, R, 5, 0, 10.0)
        fly([f], measure)
        means.append(np.einsum("rti,ti->rt", f.X_true[..., :3] - plan.X[:, :3], n))
    shift = (means[1] - means[0]).mean(axis=0)
    se = (means[1] - means[0]).std(axis=0, ddof=1) / np.sqrt(R)
    _, G = closed_loop_response(MarginLoop(rz.model, rz.sensor, cfg), plan.X, plan.U)
    predicted = G @ (beta * np.maximum(rz.sensor.size(plan.X), cfg.min_Lambda))
    assert np.all(np.abs(shift - predicted) <= 4 * se + 0.05 * np.abs(predicted) + 1e-6)
    assert predicted[-1] < -0.5 * beta * rz.sensor.size(plan.X[-1:])[0]  # the truth moves in


def test_calibration_recovers_a_known_error_model() -> None:
    """Samples z = beta(cell) Lambda n + noise (radial sd 0.5 Lambda, lateral 0.03 Lambda): the
    calibration returns kappa_r, kappa_l within 5 % and a bias bound at least the largest
    cell's |beta| (0.15), within a few standard errors of it."""
    rng = np.random.default_rng(3)
    S, N = 400, 16
    P = rng.standard_normal((S, 3))
    P *= rng.uniform(10, 25, (S, 1)) / np.linalg.norm(P, axis=1, keepdims=True)
    Lam_s = rng.uniform(0.3, 1.5, S)
    cell_s = np.arange(S) % 4
    beta = np.array([0.15, -0.1, 0.0, 0.05])[cell_s]
    P, Lam, cell = np.repeat(P, N, 0), np.repeat(Lam_s, N), np.repeat(cell_s, N)
    state = np.repeat(np.arange(S), N)
    n = P / np.linalg.norm(P, axis=1, keepdims=True)
    lateral = 0.03 * rng.standard_normal((S * N, 3))
    lateral -= np.einsum("ni,ni->n", lateral, n)[:, None] * n
    u = np.repeat(beta, N) + 0.5 * rng.standard_normal(S * N)
    Z = Lam[:, None] * (u[:, None] * n + lateral)
    model = calibrate(P, Z, Lam, state, cell)
    assert abs(model.radial_var / 0.25 - 1) < 0.05
    assert abs(model.lateral_var / 0.03**2 - 1) < 0.05
    se = 0.5 / np.sqrt(N * S / 4)
    assert 0.15 <= model.bias <= 0.15 + 4 * se
    assert calibrate(P, Z, Lam, state, cell, level=0.99).bias > model.bias


@pytest.mark.parametrize("terms", [(-0.1, 0.2, 0.2), (0.1, float("nan"), 0.2), (0, 0.2, -1)])
def test_bad_error_terms_are_one_clear_line(terms) -> None:
    with pytest.raises(ValueError) as info:
        RadialError(*terms)
    assert "sensor error terms" in str(info.value) and "\n" not in str(info.value)


def test_pipeline_default_holds_the_safe_keepout() -> None:
    """The pipeline plans with keepout_delta = SAFE_KEEPOUT_DELTA unless told otherwise; a
    scenario value wins; safe_keepout = false with a delta, or a margin without the Kalman
    filter, is one error naming the keys."""
    assert PipelineConfig().scenario.keepout_delta == SAFE_KEEPOUT_DELTA == 0.01
    with_table = build(PipelineConfig, {"plan": {"scenario": {"nodes": 40}}})
    assert with_table.scenario.keepout_delta == 0.01
    given = build(PipelineConfig, {"plan": {"scenario": {"keepout_delta": 0.05}}})
    assert given.scenario.keepout_delta == 0.05
    off = build(PipelineConfig, {"plan": {"safe_keepout": False}})
    assert off.scenario.keepout_delta is None
    bad = [
        {"plan": {"safe_keepout": False, "scenario": {"keepout_delta": 0.05}}},
        {"evaluate": {"loop": {"estimator": "luenberger"}}},
    ]
    for values in bad:
        with pytest.raises(ConfigError) as info:
            build(PipelineConfig, values)
        assert "\n" not in str(info.value) and "safe_keepout" in str(info.value)
    assert (
        build(
            PipelineConfig,
            {"plan": {"safe_keepout": False}, "evaluate": {"loop": {"estimator": "luenberger"}}},
        ).scenario.keepout_delta
        is None
    )
