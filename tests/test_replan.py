"""Receding-horizon replanning (planner/replan.py) in the closed loop of planner/closed_loop.py."""

from __future__ import annotations

from functools import cache

import numpy as np
import pytest

from eatraj.pipeline_config import EvaluateStageConfig
from planner.closed_loop import (
    ClosedLoopConfig,
    EnvelopeMeasure,
    Flight,
    check_replan_interval,
    fly,
)
from planner.disturbances import Disturbances
from planner.lqr import bryson_weights, lqr_gains
from planner.margin import MarginLoop, loop_start, margin_terms
from planner.rendezvous import Rendezvous, RendezvousPlan, default_envelope
from planner.rendezvous_scenario import RendezvousScenario
from planner.replan import Replanner
from planner.sensor_error import RadialError

SCENARIO = RendezvousScenario(nodes=41)
SAFE = RendezvousScenario(nodes=41, keepout_delta=0.01)
"""With the chance margin of planner.margin (the default loop, the envelope's ball noise)."""
ENVELOPE = default_envelope()


@cache
def _problem() -> tuple[Rendezvous, Replanner]:
    return Rendezvous(SCENARIO, ENVELOPE), Replanner(SCENARIO, ENVELOPE)


@cache
def _safe() -> tuple[Rendezvous, Replanner, RendezvousPlan]:
    rz, replanner = Rendezvous(SAFE, ENVELOPE), Replanner(SAFE, ENVELOPE)
    plan = rz.plan(0.0)
    assert plan.converged
    return rz, replanner, plan


@cache
def _plan(lambda_obs: float) -> RendezvousPlan:
    plan = _problem()[0].plan(lambda_obs)
    assert plan.converged
    return plan


def _flight(plan: RendezvousPlan, cfg: ClosedLoopConfig, rollouts: int, seed: int, **kw) -> Flight:
    rv = _problem()[0]
    return Flight(rv.model, plan.X, plan.U, rv.sensor, cfg, rollouts, seed, 0, 10.0, **kw)


def test_remaining_horizon_gains_are_the_tail_of_the_original_recursion() -> None:
    model = _problem()[0].model
    Q, R = bryson_weights(0.1, 0.01, 1e-3)
    T = 40
    K, P = lqr_gains(model.A, model.B, Q, R, 10 * Q, T)
    for t in (1, 10, 25, 38):
        K_rest, P_rest = lqr_gains(model.A, model.B, Q, R, 10 * Q, T - t)
        np.testing.assert_allclose(K_rest, K[t:], rtol=1e-12, atol=0)
        np.testing.assert_allclose(P_rest, P[t:], rtol=1e-12, atol=0)


def test_replanning_without_disturbance_and_a_perfect_sensor_flies_the_plan() -> None:
    plan = _plan(0.0)
    cfg = ClosedLoopConfig(disturbances=Disturbances.none())
    policy = _problem()[1].policy(0.0, 10)
    f = _flight(plan, cfg, 2, 0, replan=policy)
    fly([f], lambda t, X: X[:, :3].copy())
    assert [r["t"] for r in f.replans] == [10, 10, 20, 20, 30, 30]
    assert all(r["converged"] and r["adopted"] for r in f.replans)
    # The task cost is a sum over nodes, so the rest of the plan is the replan's optimum: the
    # re-solved nominal and the flight agree with the plan to SCvx's tolerance (tol_step 1e-6
    # scales: 23 um of position).
    assert np.abs(f.X_true - plan.X).max() < 2e-4
    assert np.abs(f.Unom - plan.U).max() < 1e-6
    metrics = f.metrics()
    assert metrics["replans"] == 6 and metrics["replan_converged_share"] == 1.0
    assert metrics["terminal_position_error_m"] < 2e-4


@pytest.mark.parametrize("lambda_obs", [0.0, 1.0])
def test_a_replan_from_a_perturbed_estimate_is_warm_started_and_converges(
    lambda_obs: float,
) -> None:
    plan = _plan(lambda_obs)
    replanner = _problem()[1]
    t = 15
    x0 = plan.X[t] + np.array([0.15, -0.1, 0.2, 0.002, -0.003, 0.001])
    X, U, rec = replanner.resolve(t, lambda_obs, x0, plan.X[t:], plan.U[t:])
    assert rec["converged"] and rec["adopted"]
    np.testing.assert_array_equal(X[0], x0)
    assert X.shape == plan.X[t:].shape and U.shape == plan.U[t:].shape
    problem = replanner.problem(t)
    # The keep-out holds from node 1 on (node 0 is the estimate), and the new inputs stay close
    # to the old ones (a perturbation of centimetres needs a small correction).
    assert np.linalg.norm(X[1:, :3], axis=1).min() >= SCENARIO.keepout_radius - 1e-6
    assert np.abs(U - plan.U[t:]).max() < 0.1 * np.abs(plan.U).max() + 1e-3
    # Warm start: fewer SCvx iterations than from the cold "hold" reference of a fresh plan.
    problem.lambda_obs.value = lambda_obs
    cold = problem.solver_for(lambda_obs).solve(
        x0, np.tile(x0, (problem.T + 1, 1)), np.zeros_like(U)
    )
    assert cold.converged and rec["iterations"] < cold.iterations
    np.testing.assert_allclose(cold.U, U, atol=1e-5)


def _fly_disturbed(seed: int) -> Flight:
    plan = _plan(0.0)
    f = _flight(plan, ClosedLoopConfig(), 3, seed, replan=_problem()[1].policy(0.0, 20))
    fly([f], EnvelopeMeasure(_problem()[0].sensor, 3, plan.X.shape[0], seed, 0))
    return f


def test_replanning_is_deterministic_for_a_seed() -> None:
    a, b, c = _fly_disturbed(5), _fly_disturbed(5), _fly_disturbed(6)
    np.testing.assert_array_equal(a.X_true, b.X_true)
    np.testing.assert_array_equal(a.Xnom, b.Xnom)
    strip = [{k: v for k, v in r.items() if k != "seconds"} for r in a.replans]
    assert strip == [{k: v for k, v in r.items() if k != "seconds"} for r in b.replans]
    assert len(a.replans) == 3 and all(r["adopted"] for r in a.replans)
    # The replanned nominals start at each roll-out's estimate and differ from the plan.
    np.testing.assert_array_equal(a.Xnom[:, 20], a.Xhat[:, 20])
    assert np.abs(a.Xnom[:, 21:] - _plan(0.0).X[21:]).max() > 1e-3
    assert not np.array_equal(a.X_true, c.X_true)


@pytest.mark.parametrize("value", [0, -3, 2.5, True, "10"])
def test_a_bad_replanning_interval_names_the_key(value: object) -> None:
    with pytest.raises(ValueError, match="replan_interval"):
        check_replan_interval(value)
    with pytest.raises(ValueError, match="replan_interval"):
        EvaluateStageConfig(replan_interval=value)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="replan_interval"):
        _problem()[1].policy(0.0, value)  # type: ignore[arg-type]


def test_replanning_is_off_by_default() -> None:
    assert EvaluateStageConfig().replan_interval is None
    f = _flight(_plan(0.0), ClosedLoopConfig(disturbances=Disturbances.none()), 2, 0)
    fly([f], lambda t, X: X[:, :3].copy())
    assert f.replan is None and not f.replans and "replans" not in f.metrics()


def test_the_margin_from_a_replan_start_continues_the_plans_margin() -> None:
    rz, _, plan = _safe()
    cfg, t = rz.loop, 15
    error = RadialError(0.05, 0.3, 0.15)  # a bias, so that the bias part counts too
    loop = MarginLoop(rz.model, rz.sensor, cfg, error)
    whole = margin_terms(loop, plan.X, plan.U, 0.01)
    start = loop_start(loop, plan.X, plan.U, t)
    rest = margin_terms(loop, plan.X[t:], plan.U[t:], 0.01, start)
    fresh = margin_terms(loop, plan.X[t:], plan.U[t:], 0.01)
    for part, part_rest, part_fresh in zip(whole, rest, fresh, strict=True):
        # From node t + 1 on (node 0 of a replan is its datum, free of the keep-out) the
        # replan's margin is the plan's; restarted from P0 at t it is not.
        assert part[-1] > 1e-3
        np.testing.assert_allclose(part_rest[1:], part[t + 1 :], rtol=1e-12, atol=1e-15)
        assert np.abs(part_fresh[1:] - part[t + 1 :]).max() > 1e-3


def test_a_replan_from_the_plans_own_node_without_error_returns_the_rest_of_the_plan() -> None:
    _, replanner, plan = _safe()
    t = 15
    # The margin holds the plan off the sphere (the keep-out row binds at the end).
    margin = plan.chance_margin
    assert margin[-1] > 0.05
    assert np.linalg.norm(plan.X[-1, :3]) - SAFE.keepout_radius - margin[-1] < 1e-6
    start = replanner.start(t, plan.X, plan.U)
    X, U, rec = replanner.resolve(t, 0.0, plan.X[t].copy(), plan.X[t:], plan.U[t:], start)
    assert rec["converged"] and rec["adopted"]
    np.testing.assert_allclose(
        replanner.problem(t).chance_margin(plan.X[t:], plan.U[t:])[1:], margin[t + 1 :], rtol=1e-12
    )
    # To SCvx's tolerance (tol_step 1e-6 scales) the replan is the rest of the plan.
    kept = np.abs(U - plan.U[t:]).max()
    assert kept < 1e-6
    assert np.abs(X - plan.X[t:]).max() < 2e-4
    # Its margin restarted from P0 at node t (no start) moves the inputs by far more.
    _, U_fresh, _ = replanner.resolve(t, 0.0, plan.X[t].copy(), plan.X[t:], plan.U[t:])
    assert np.abs(U_fresh - plan.U[t:]).max() > 10 * max(kept, 1e-6)


def test_the_replanner_passes_the_sensor_error_to_its_margin() -> None:
    error = RadialError(0.05, 0.3, 0.15)
    replanner = Replanner(SAFE, ENVELOPE, sensor_error=error)
    assert replanner.problem(20).sensor_error is error
    _, _, plan = _safe()
    rz = replanner.problem(20)
    start = replanner.start(20, plan.X, plan.U)
    expected = loop_start(MarginLoop(rz.model, rz.sensor, rz.loop, error), plan.X, plan.U, 20)
    np.testing.assert_array_equal(start.J, expected.J)
    np.testing.assert_array_equal(start.mean, expected.mean)
    assert Replanner(SCENARIO, ENVELOPE).start(20, plan.X, plan.U) is None


def test_a_flight_replans_with_the_margin_from_its_nominal() -> None:
    rz, replanner, plan = _safe()
    f = Flight(
        rz.model,
        plan.X,
        plan.U,
        rz.sensor,
        rz.loop,
        2,
        3,
        0,
        10.0,
        replan=replanner.policy(0.0, 20),
    )
    fly([f], EnvelopeMeasure(rz.sensor, 2, plan.X.shape[0], 3, 0))
    assert [r["t"] for r in f.replans] == [20, 20] and all(r["adopted"] for r in f.replans)
    # Each adopted nominal holds the margin of its start (the roll-out's nominal up to 20).
    problem = replanner.problem(20)
    for r in range(2):
        problem.loop_start = replanner.start(20, f.Xnom[r], f.Unom[r])
        m = problem.chance_margin(f.Xnom[r, 20:], f.Unom[r, 20:])
        gap = np.linalg.norm(f.Xnom[r, 21:, :3], axis=1) - SAFE.keepout_radius - m[1:]
        assert gap.min() > -1e-6
