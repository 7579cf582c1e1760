"""Closed-loop guidance: LQR gains, Kalman filter with the envelope, gating, the simulator."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.linalg import solve_discrete_are

from planner.closed_loop import ClosedLoopConfig, EnvelopeMeasure, Flight, fly, stacked
from planner.cw import ClohessyWiltshire
from planner.disturbances import Disturbances, apply_execution_error, execution_covariance
from planner.evaluation import compare_metric, lower_level
from planner.kalman import ball_covariance, gate_threshold
from planner.lqr import bryson_weights, lqr_gains
from planner.rendezvous import default_envelope
from planner.sensors import QuadraticSensor

MODEL = ClohessyWiltshire(2.0)
SENSOR = QuadraticSensor.from_envelope(default_envelope())
X0 = np.array([7.0, 20.0, 10.0, 0.1, -0.05, -0.05])


def _plan(T: int = 60) -> tuple[np.ndarray, np.ndarray]:
    """A dynamically consistent plan: a smooth braking input rolled out through the model."""
    s = np.linspace(0.0, 1.0, T)[:, None]
    U = -2e-3 * np.hstack([np.cos(3 * s), np.sin(2 * s), 0.5 * np.ones_like(s)])
    return MODEL.rollout(X0, U), U


def _flight(cfg: ClosedLoopConfig, rollouts: int = 200, seed: int = 3, **kw) -> Flight:
    X, U = _plan()
    return Flight(MODEL, X, U, SENSOR, cfg, rollouts, seed, 0, 10.0, **kw)


def test_lqr_gains_match_the_discrete_are_for_a_long_horizon() -> None:
    Q, R = bryson_weights(0.1, 0.01, 1e-3)
    K, P = lqr_gains(MODEL.A, MODEL.B, Q, R, Q, 400)
    P_are = solve_discrete_are(MODEL.A, MODEL.B, Q, R)
    K_are = np.linalg.solve(R + MODEL.B.T @ P_are @ MODEL.B, MODEL.B.T @ P_are @ MODEL.A)
    np.testing.assert_allclose(K[0], K_are, rtol=1e-8, atol=1e-12)
    np.testing.assert_allclose(P[0], P_are, rtol=0, atol=1e-9 * np.abs(P_are).max())
    assert np.max(np.abs(np.linalg.eigvals(MODEL.A - MODEL.B @ K[0]))) < 1


def test_time_varying_gains_equal_the_invariant_ones_for_a_stacked_constant_model() -> None:
    Q, R = bryson_weights(0.2, 0.02, 2e-3)
    T = 30
    K_inv, _ = lqr_gains(MODEL.A, MODEL.B, Q, R, 10 * Q, T)
    A = np.broadcast_to(MODEL.A, (T, 6, 6))
    B = np.broadcast_to(MODEL.B, (T, 6, 3))
    K_tv, _ = lqr_gains(A, B, Q, R, 10 * Q, T)
    np.testing.assert_allclose(K_tv, K_inv, rtol=1e-12)
    assert not np.allclose(K_inv[0], K_inv[-1])  # the terminal weight makes them vary


@pytest.mark.parametrize("estimator", ["kalman", "luenberger"])
def test_no_disturbance_and_a_perfect_sensor_fly_the_plan_exactly(estimator: str) -> None:
    cfg = ClosedLoopConfig(estimator=estimator, disturbances=Disturbances.none())
    f = _flight(cfg, rollouts=4)
    fly([f], lambda t, X: X[:, :3].copy())
    # Equal to rounding: the batched product [R, 6] @ A' rounds differently from the plan's.
    np.testing.assert_allclose(f.X_true, np.broadcast_to(f.Xbar, f.X_true.shape), atol=1e-12)
    np.testing.assert_array_equal(f.Xhat, f.X_true)
    np.testing.assert_allclose(f.U_act, np.broadcast_to(f.Ubar, f.U_act.shape), atol=1e-15)
    m = f.metrics()
    assert m["terminal_position_error_m"] < 1e-12 and m["max_estimation_error"] == 0.0
    assert m["delta_v_mps"] == pytest.approx(m["planned_delta_v_mps"], rel=1e-12)


def test_results_are_deterministic_for_a_seed_and_change_with_it() -> None:
    cfg = ClosedLoopConfig()
    runs = []
    for seed in (5, 5, 6):
        f = _flight(cfg, rollouts=50, seed=seed)
        fly([f], EnvelopeMeasure(SENSOR, 50, f.T + 1, seed, 0))
        runs.append((f.X_true, f.metrics()))
    np.testing.assert_array_equal(runs[0][0], runs[1][0])
    assert runs[0][1] == runs[1][1]
    assert not np.allclose(runs[0][0], runs[2][0])


def test_a_rollout_does_not_depend_on_the_number_of_rollouts_or_on_stacking() -> None:
    cfg = ClosedLoopConfig()
    small = _flight(cfg, rollouts=5)
    fly([small], EnvelopeMeasure(SENSOR, 5, small.T + 1, 3, 0))
    big, other = _flight(cfg, rollouts=20), _flight(cfg, rollouts=7)
    both = stacked(
        [EnvelopeMeasure(SENSOR, 20, big.T + 1, 3, 0), EnvelopeMeasure(SENSOR, 7, 61, 3, 0)],
        [20, 7],
    )
    fly([big, other], both)
    np.testing.assert_allclose(big.X_true[:5], small.X_true, rtol=0, atol=1e-12)
    np.testing.assert_allclose(big.Xhat[:5], small.Xhat, rtol=0, atol=1e-12)


def test_nees_with_envelope_measurements_lies_in_its_95_percent_band() -> None:
    f = _flight(ClosedLoopConfig(), rollouts=400, seed=11)
    fly([f], EnvelopeMeasure(SENSOR, 400, f.T + 1, 11, 0))
    m = f.metrics()
    lo, hi = m["nees_band_95"]
    assert lo < 6 < hi
    assert m["nees_in_band"], (m["nees_mean"], lo, hi)
    assert m["inside_share"] == 1.0 and m["gated"] == 0


def test_gating_removes_an_injected_30_m_outlier() -> None:
    base = EnvelopeMeasure(SENSOR, 100, 61, 4, 0)

    def with_outlier(t: int, X: np.ndarray) -> np.ndarray:
        Y = base(t, X)
        if t == 20:
            Y[7] += np.array([30.0, 0.0, 0.0])
        return Y

    gated = _flight(ClosedLoopConfig(), rollouts=100, seed=4, shadow_ungated=True)
    fly([gated], with_outlier)
    m = gated.metrics()
    assert m["gated"] >= 1 and bool(gated.gated[7, 20])
    assert m["max_used_d2"] <= gate_threshold(0.999)
    err = np.linalg.norm(gated.Xhat - gated.X_true, axis=-1)
    err_u = np.linalg.norm(gated.Xhat_ungated - gated.X_true, axis=-1)
    assert err[7].max() < 1.0
    assert err_u[7, 20] > 2.0  # the same measurement, ungated, moves the state by metres
    assert m["ungated_max_estimation_error"] > 5 * m["max_estimation_error"]


def test_keepout_is_checked_between_the_nodes() -> None:
    # Straight pass: both nodes 10.03 m from the target, the midpoint 9.98 m.
    x0 = np.array([9.98, -1.0, 0.0, 0.0, 1.0, 0.0])
    X, U = MODEL.rollout(x0, np.zeros((1, 3))), np.zeros((1, 3))
    assert np.linalg.norm(X[:, :3], axis=1).min() > 10
    depth = {}
    for substeps in (1, 10):
        cfg = ClosedLoopConfig(substeps=substeps, disturbances=Disturbances.none())
        f = Flight(MODEL, X, U, SENSOR, cfg, 2, 0, 0, 10.0)
        fly([f], lambda t, Xt: Xt[:, :3].copy())
        depth[substeps] = f.metrics()
    assert depth[1]["keepout_violations"] == 0
    assert depth[10]["keepout_violations"] == 2
    assert depth[10]["keepout_depth_max_m"] == pytest.approx(0.02, abs=2e-3)


def test_missing_measurements_are_skipped_and_counted() -> None:
    base = EnvelopeMeasure(SENSOR, 10, 61, 2, 0)

    def drop_odd(t: int, X: np.ndarray) -> np.ndarray:
        Y = base(t, X)
        Y[1::2] = np.nan
        return Y

    f = _flight(ClosedLoopConfig(), rollouts=10, seed=2)
    fly([f], drop_odd)
    m = f.metrics()
    assert m["missing"] == 5 * 61 and m["used"] == 5 * 61
    assert np.isfinite(f.Xhat).all()


def test_thruster_error_covariance_matches_the_draws() -> None:
    dist = Disturbances(magnitude_sigma=0.05, pointing_sigma_rad=0.03)
    rng = np.random.default_rng(0)
    u = np.array([[1e-3, -2e-3, 5e-4]])
    N = 200_000
    act = apply_execution_error(
        dist, np.repeat(u, N, 0), rng.standard_normal(N), rng.standard_normal((N, 3))
    )
    cov = np.cov((act - u).T)
    np.testing.assert_allclose(cov, execution_covariance(dist, u)[0], rtol=0.03, atol=1e-12)


def test_ball_covariance_is_that_of_a_uniform_ball() -> None:
    from planner.sets import unit_ball_from_normals

    Z = unit_ball_from_normals(np.random.default_rng(1).standard_normal((200_000, 5)))
    np.testing.assert_allclose(np.var(Z, axis=0), ball_covariance(1.0), rtol=0.02)


@pytest.mark.parametrize(
    ("kwargs", "key"),
    [
        ({"disturbances": {"accel_sigma": -1e-6}}, "accel_sigma"),
        ({"disturbances": {"magnitude_sigma": -0.1}}, "magnitude_sigma"),
        ({"disturbances": {"pointing_sigma_rad": -0.1}}, "pointing_sigma_rad"),
        ({"disturbances": {"P0": (np.diag([1, 1, 1, 1, 1, -1e-3])).tolist()}}, "P0"),
        ({"estimator": "ekf"}, "estimator"),
        ({"gate_probability": 1.0}, "gate_probability"),
        ({"substeps": 0}, "substeps"),
    ],
)
def test_bad_input_names_the_key(kwargs: dict, key: str) -> None:
    with pytest.raises(ValueError, match=key):
        if "disturbances" in kwargs:
            Disturbances(**kwargs["disturbances"])
        else:
            ClosedLoopConfig(**kwargs)


def _rendered_flight(engine: str, workers: int) -> tuple[np.ndarray, np.ndarray]:
    """Two 4-node plans x 2 roll-outs flown with the rendered sensor on ``engine``."""
    from perception.measure import MeasureTask
    from perception.rendered_sensor import RENDERED_COLUMNS, RenderedMeasure
    from perception.shipped import DEFAULT_MODEL
    from render.batch import BatchRunner

    X, U = _plan(T=3)
    flights = [Flight(MODEL, X, U, SENSOR, ClosedLoopConfig(), 2, 7, k, 10.0) for k in range(2)]
    task = MeasureTask(str(DEFAULT_MODEL))
    with BatchRunner(task, engine, workers, None, 3, RENDERED_COLUMNS) as runner:
        fly(flights, RenderedMeasure(runner, 2, 2, 4, seed=7))
    return np.stack([f.Y for f in flights]), np.stack([f.X_true for f in flights])


def test_rendered_loop_is_the_same_in_process_and_on_a_pool() -> None:
    Y0, X0 = _rendered_flight("local", 0)
    Y1, X1 = _rendered_flight("local", 2)
    assert np.isfinite(Y0).any()
    np.testing.assert_array_equal(Y0, Y1)
    np.testing.assert_array_equal(X0, X1)


@pytest.mark.slow
def test_rendered_loop_is_the_same_on_dask_and_local() -> None:
    Y0, X0 = _rendered_flight("local", 2)
    Y1, X1 = _rendered_flight("dask", 2)
    np.testing.assert_array_equal(Y0, Y1)
    np.testing.assert_array_equal(X0, X1)


def test_a_difference_is_significant_only_beyond_1_96_standard_errors() -> None:
    base = {"m": 1.0, "m_se": 0.03}
    levels = []
    for better in (0.9, 0.95, 1.0, 1.05):  # 2.36, 1.18, 0 and -1.18 standard errors lower
        c = compare_metric({"m": better, "m_se": 0.03}, base, "m")
        levels.append(lower_level(c))
        assert c["lower_significantly"] == (levels[-1] == "significant")
    assert levels == ["significant", "one_se", "not_lower", "not_lower"]
