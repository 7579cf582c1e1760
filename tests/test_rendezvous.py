"""Tests of the rendezvous scenario (planner/rendezvous.py): the issue's must-shows."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from envelope.envelope_file import QuadraticEnvelope, load_envelope
from planner.cw import MEAN_MOTION
from planner.model import fd_jacobian
from planner.observer import monte_carlo
from planner.rendezvous import (
    Rendezvous,
    RendezvousScenario,
    default_envelope,
    keepout_constraint,
    sun_angle,
)

ROOT = Path(__file__).resolve().parents[1]
LAMBDAS = (0.0, 1.0, 2.0, 3.0)


@pytest.fixture(scope="module")
def sweep():
    """The default scenario (150 nodes) and its lambda_obs sweep with 1,000 MC roll-outs."""
    rz = Rendezvous(RendezvousScenario(), default_envelope())
    plans = []
    for i, lam in enumerate(LAMBDAS):
        plan = rz.plan(lam)
        rz.evaluate(plan, rollouts=1000, seed=0, run_index=i)
        plans.append(plan)
    return rz, plans


def test_every_run_converges_feasible_and_exact(sweep) -> None:
    rz, plans = sweep
    d = rz.scenario.keepout_radius
    x0 = np.asarray(rz.scenario.x0)
    for plan in plans:
        r = plan.scvx
        assert plan.converged and r.converged, r.reason
        assert r.max_virtual_control < 1e-6 and r.max_slack < 1e-6
        assert np.all(np.linalg.norm(plan.X[:, :3], axis=1) >= d - 1e-9)  # every node
        assert plan.min_keepout_margin >= -1e-9
        # the trajectory is the exact discrete rollout; the SCvx iterate agrees with it
        step = plan.X[1:] - plan.X[:-1] @ rz.model.A.T - plan.U @ rz.model.B.T
        assert np.abs(step).max() < 1e-9 and np.allclose(plan.X[0], x0)
        assert plan.rollout_gap < 1e-6 and r.max_dynamics_defect < 1e-6


def test_observability_weight_moves_to_the_sunlit_side_and_helps_estimation(sweep) -> None:
    _, plans = sweep
    angles = [p.final_sun_angle_deg for p in plans]
    errors = [p.mc.mean_integrated_error for p in plans]
    traces = [p.mc.final_cov_trace for p in plans]
    mean_traces = [float(np.mean(p.mc.cov_trace)) for p in plans]
    surrogate = [p.D_lower_surrogate for p in plans]
    assert all(b < a for a, b in zip(angles, angles[1:], strict=False)), angles
    assert angles[0] > 60 and angles[-1] < 3.0, angles
    assert all(b < a for a, b in zip(errors, errors[1:], strict=False)), errors
    assert all(b < a for a, b in zip(traces, traces[1:], strict=False)), traces
    assert all(b < a for a, b in zip(mean_traces, mean_traces[1:], strict=False))
    assert all(b > a for a, b in zip(surrogate, surrogate[1:], strict=False)), surrogate
    assert all(p.mc.rollouts == 1000 for p in plans)
    assert all(p.D_lower >= 0 for p in plans)


def test_initial_reference_does_not_change_the_answer(sweep) -> None:
    _, plans = sweep
    rz = Rendezvous(RendezvousScenario(initial_reference="drift"), default_envelope())
    plan = rz.plan(1.0)
    assert plan.converged
    assert plan.final_sun_angle_deg == pytest.approx(plans[1].final_sun_angle_deg, abs=0.2)
    assert np.abs(plan.X - plans[1].X).max() < 0.05


def test_summary_entry_has_the_issue_keys(sweep) -> None:
    _, plans = sweep
    entry = plans[1].summary()
    for key in (
        "converged",
        "iterations",
        "seconds",
        "solve_seconds",
        "compile_seconds",
        "max_virtual_control",
        "min_keepout_margin",
        "final_position",
        "final_sun_angle_deg",
        "D_lower",
        "history",
        "mc",
    ):
        assert key in entry
    assert set(entry["mc"]) == {"rollouts", "mean_integrated_error", "max_error", "final_cov_trace"}
    assert len(entry["history"]) == entry["iterations"]
    assert {"trust_region", "cost", "virtual_control", "violation"} <= set(entry["history"][0])


def random_starts(count: int, seed: int) -> np.ndarray:
    """Initial states outside the sphere: range 12-30 m, velocity components within 0.1 m/s."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0]))
    direction = rng.standard_normal((count, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    position = direction * rng.uniform(12.0, 30.0, (count, 1))
    return np.hstack([position, rng.uniform(-0.1, 0.1, (count, 3))])


def check_random_starts(scenario: RendezvousScenario) -> None:
    rz = Rendezvous(scenario, default_envelope())
    failed = []
    for x0 in random_starts(50, seed=7):
        plan = rz.plan(1.0, x0)
        if not plan.converged:
            assert plan.scvx.reason  # a non-converged run says why
            failed.append((x0.tolist(), plan.scvx.reason))
        else:
            assert plan.min_keepout_margin >= -1e-9 and plan.scvx.max_virtual_control < 1e-6
    assert len(failed) <= 2, failed


def test_fifty_random_starts_converge() -> None:
    """50 seeded starts on the same 290 s horizon with 30 nodes (10 s steps) to stay fast."""
    check_random_starts(RendezvousScenario(nodes=30, dt=10.0))


@pytest.mark.slow
def test_fifty_random_starts_converge_on_the_reference_horizon() -> None:
    check_random_starts(RendezvousScenario())


def test_default_envelope_file_and_its_sun_side_minimum() -> None:
    shipped = load_envelope(ROOT / "data" / "envelope_default.json", state_dim=6)
    env = default_envelope()
    assert np.allclose(shipped.Q, env.Q) and np.allclose(shipped.b, env.b)
    assert shipped.c == pytest.approx(env.c)
    assert np.min(np.linalg.eigvalsh(shipped.Q)) >= 0
    # on the keep-out sphere Lambda grows with the Sun angle; its minimum is at angle 0
    rng = np.random.default_rng(0)
    P = rng.standard_normal((20000, 3))
    P = 10.0 * P / np.linalg.norm(P, axis=1, keepdims=True)
    X = np.hstack([P, np.zeros_like(P)])
    angle = sun_angle(P, np.array([-1.0, 0.0, 0.0]))
    sizes = shipped(X)
    assert np.degrees(angle[np.argmin(sizes)]) < 3.0
    order = np.argsort(angle)
    assert np.all(np.diff(sizes[order]) > -1e-12)
    # the unconstrained minimizer is on the Sun side, at 12 m
    p_star = -0.5 * np.linalg.lstsq(shipped.Q[:3, :3], shipped.b[:3], rcond=None)[0]
    assert np.allclose(p_star, [-12.0, 0.0, 0.0])


def test_keepout_linearization_is_exact_derivative_and_conservative() -> None:
    con = keepout_constraint(10.0)
    rng = np.random.default_rng(1)
    Xbar = rng.normal(scale=10.0, size=(50, 6))
    assert np.allclose(con.jac(Xbar)[:, 0], fd_jacobian(lambda Z: con.g(Z), Xbar)[:, 0], atol=1e-5)
    X = rng.normal(scale=10.0, size=(50, 6))
    linear = con.g(Xbar)[:, 0] + np.einsum("tj,tj->t", con.jac(Xbar)[:, 0], X - Xbar)
    assert np.all(con.g(X)[:, 0] <= linear + 1e-9)  # s is concave: the tangent over-estimates


def test_evaluate_matches_the_planner_monte_carlo() -> None:
    rz = Rendezvous(RendezvousScenario(nodes=20, dt=15.0), default_envelope())
    plan = rz.plan(1.0)
    rz.evaluate(plan, rollouts=300, seed=5, run_index=2)
    ref = monte_carlo(rz.model, rz.sensor, plan.X, plan.U, rollouts=300, seed=5, run_index=2)
    assert np.allclose(plan.mc.err_mean, ref.err_mean) and np.allclose(
        plan.mc.cov_trace, ref.cov_trace
    )
    assert plan.mc.scalars() == ref.scalars()


def test_bad_inputs() -> None:
    rz = Rendezvous(RendezvousScenario(nodes=20, dt=15.0), default_envelope())
    with pytest.raises(ValueError, match="inside the keep-out sphere"):
        rz.plan(1.0, np.array([3.0, 4.0, 5.0, 0.0, 0.0, 0.0]))
    with pytest.raises(ValueError, match="6 finite numbers"):
        rz.plan(1.0, np.array([np.nan, 20.0, 10.0, 0.0, 0.0, 0.0]))
    with pytest.raises(ValueError, match="lambda_obs"):
        rz.plan(-1.0)
    small = QuadraticEnvelope(Q=np.eye(3), b=np.zeros(3), c=0.0)
    with pytest.raises(ValueError, match="state_dim"):
        Rendezvous(RendezvousScenario(nodes=20, dt=15.0), small)
    negative = default_envelope()
    negative = QuadraticEnvelope(Q=negative.Q, b=negative.b, c=negative.c - 1.0)
    rz = Rendezvous(RendezvousScenario(nodes=20, dt=15.0), negative)
    with pytest.raises(ValueError, match="envelope is negative"):
        rz.evaluate(rz.plan(0.0), rollouts=10, seed=0, run_index=0)
    with pytest.raises(ValueError, match="x0 must have 6"):
        RendezvousScenario(x0=(1.0, 2.0))
    assert RendezvousScenario().mean_motion == MEAN_MOTION


def test_max_range_keeps_every_node_where_the_envelope_was_measured() -> None:
    # Lambda = 1e-2 ||p - p*||^2 + 0.05 with its minimum at 35 m on the Sun side lures the plan
    # outwards; max_range = 25 m (a measure grid's largest range) holds it.
    centre = np.array([-35.0, 0.0, 0.0])
    Q = np.zeros((6, 6))
    Q[:3, :3] = 1e-2 * np.eye(3)
    b = np.zeros(6)
    b[:3] = -2 * 1e-2 * centre
    lure = QuadraticEnvelope(Q=Q, b=b, c=1e-2 * centre @ centre + 0.05)
    free = Rendezvous(RendezvousScenario(nodes=30, dt=10.0), lure).plan(3.0)
    bounded = Rendezvous(RendezvousScenario(nodes=30, dt=10.0, max_range=25.0), lure).plan(3.0)
    assert free.converged and bounded.converged
    assert np.linalg.norm(free.X[:, :3], axis=1).max() > 26.0
    assert np.linalg.norm(bounded.X[:, :3], axis=1).max() <= 25.0 + 1e-6
    rz = Rendezvous(RendezvousScenario(nodes=20, dt=15.0, max_range=15.0), lure)
    with pytest.raises(ValueError, match="beyond max_range"):
        rz.plan(1.0)
    with pytest.raises(ValueError, match="must exceed keepout_radius"):
        RendezvousScenario(max_range=5.0)
