"""planner.margin.MarginLoop: the LQR gains once per horizon, the margin unchanged by the cache."""

from __future__ import annotations

import numpy as np
import pytest

from planner.closed_loop import ClosedLoopConfig
from planner.cw import ClohessyWiltshire
from planner.margin import MarginLoop, keepout_margin, loop_start, margin_terms
from planner.rendezvous import default_envelope
from planner.sensor_error import RadialError
from planner.sensors import QuadraticSensor

MODEL = ClohessyWiltshire(2.0)
SENSOR = QuadraticSensor.from_envelope(default_envelope())
ERROR = RadialError(0.05, 0.3, 0.15)


def _path(T: int = 30) -> tuple[np.ndarray, np.ndarray]:
    """A short CW roll-out from [7, 20, 10] m: ``X: [T+1, 6]``, ``U: [T, 3]``."""
    U = 1e-3 * np.random.default_rng(4).standard_normal((T, 3))
    return MODEL.rollout(np.array([7.0, 20.0, 10.0, 0.1, -0.05, -0.05]), U), U


def test_gains_are_the_loops_computed_once_per_horizon_and_read_only() -> None:
    cfg = ClosedLoopConfig()
    loop = MarginLoop(MODEL, SENSOR, cfg, ERROR)
    K = loop.gains(30)
    assert loop.gains(30) is K and loop.gains(20) is not K
    np.testing.assert_array_equal(K, cfg.lqr_gains(MODEL, 30))
    np.testing.assert_array_equal(loop.gains(20), cfg.lqr_gains(MODEL, 20))
    with pytest.raises(ValueError):
        K[0, 0, 0] = 1.0


def test_the_margin_from_cached_gains_is_that_of_a_fresh_loop() -> None:
    X, U = _path()
    cfg = ClosedLoopConfig()
    loop = MarginLoop(MODEL, SENSOR, cfg, ERROR)
    first = margin_terms(loop, X, U, 0.01)
    # Another plan of the same horizon in between: the cache holds gains, not plan data.
    X2, U2 = MODEL.rollout(X[0] * 1.1, 2.0 * U), 2.0 * U
    other = keepout_margin(loop, X2, U2, 0.01)
    again = margin_terms(loop, X, U, 0.01)
    fresh = margin_terms(MarginLoop(MODEL, SENSOR, cfg, ERROR), X, U, 0.01)
    for a, b, c in zip(first, again, fresh, strict=True):
        np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(a, c)
    assert np.abs(other - (first[0] + first[1])).max() > 1e-6
    # A replan's tail (horizon T - t) from the whole plan's start reuses the same loop.
    start = loop_start(loop, X, U, 10)
    tail = margin_terms(loop, X[10:], U[10:], 0.01, start)
    tail_fresh = margin_terms(MarginLoop(MODEL, SENSOR, cfg, ERROR), X[10:], U[10:], 0.01, start)
    for a, b in zip(tail, tail_fresh, strict=True):
        np.testing.assert_array_equal(a, b)
