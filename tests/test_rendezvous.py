"""Tests of the rendezvous scenario (planner/rendezvous.py): the issue's must-shows."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from envelope.envelope_file import QuadraticEnvelope, load_envelope
from envelope.sun import sun_angle
from planner.cw import MEAN_MOTION
from planner.model import fd_jacobian
from planner.observer import monte_carlo
from planner.rendezvous import (
    Rendezvous,
    RendezvousScenario,
    default_envelope,
    keepout_constraint,
)
from planner.rendezvous_scenario import RENDEZVOUS_SCVX, random_starts, scales
from planner.scvx_rules import StopReason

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
        # none inside the sphere anywhere on a 100-point-per-step propagation
        assert plan.min_intersample_margin >= -1e-6, (x0.tolist(), plan.min_intersample_margin)
    assert len(failed) <= 1, failed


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


# ------------------------------------------------------------------ scale, keep-out between nodes
def lengths_scaled(k: float, q_position: tuple[float, ...]) -> RendezvousScenario:
    """The default task with every length times ``k`` (weights rescaled: same optimum x k)."""
    base = RendezvousScenario(q_position=q_position)
    return replace(
        base,
        x0=tuple(np.asarray(base.x0) * k),
        keepout_radius=base.keepout_radius * k,
        q_position=tuple(np.asarray(q_position) / k**2),
        q_velocity=base.q_velocity / k**2,
        r_input=base.r_input / k**2,
        keepout_between_nodes=False,
    )


def times_scaled(s: float, q_position: tuple[float, ...]) -> RendezvousScenario:
    """The default task run ``s`` times faster: velocities x s, inputs x s^2."""
    base = RendezvousScenario(q_position=q_position)
    x0 = np.asarray(base.x0) * np.array([1, 1, 1, s, s, s])
    return replace(
        base,
        x0=tuple(x0),
        dt=base.dt / s,
        mean_motion=base.mean_motion * s,
        q_velocity=base.q_velocity / s**2,
        r_input=base.r_input / s**4,
        keepout_between_nodes=False,
    )


def independent_optimum(sc: RendezvousScenario, input_unit: float) -> tuple[float, np.ndarray]:
    """``lambda1`` times the task cost and the end point of the keep-out task, by SLSQP on the
    inputs alone (``X = F x0 + G U`` exactly, ``||p_t||^2 >= d^2`` at the nodes), from zero
    inputs, run until it cannot improve (machine precision): no SCvx, no cvxpy."""
    from scipy.optimize import minimize

    from planner.cw import ClohessyWiltshire

    model = ClohessyWiltshire(sc.dt, sc.mean_motion)
    T = sc.nodes - 1
    F = np.zeros((T + 1, 6, 6))
    G = np.zeros((T + 1, 6, T, 3))
    F[0] = np.eye(6)
    for t in range(T):
        F[t + 1] = model.A @ F[t]
        G[t + 1] = np.einsum("ij,jsk->isk", model.A, G[t])
        G[t + 1][:, t, :] += model.B
    x0 = np.asarray(sc.x0)
    c0 = F @ x0
    Gm = G.reshape(T + 1, 6, T * 3) * input_unit
    W = np.diag([*sc.q_position, sc.q_velocity, sc.q_velocity, sc.q_velocity])
    H = (
        2
        * sc.lambda1
        * (np.einsum("tia,ij,tjb->ab", Gm, W, Gm) + sc.r_input * input_unit**2 * np.eye(T * 3))
    )
    g0 = 2 * sc.lambda1 * np.einsum("ti,ij,tjb->b", c0, W, Gm)
    f0 = sc.lambda1 * float(np.einsum("ti,ij,tj->", c0, W, c0))
    d, Gp = sc.keepout_radius, Gm[:, :3, :]

    def con(z):
        return np.sum((c0[:, :3] + Gp @ z) ** 2, axis=1) / d**2 - 1.0

    def dcon(z):
        return 2 * np.einsum("ti,tib->tb", c0[:, :3] + Gp @ z, Gp) / d**2

    res = minimize(
        lambda z: 0.5 * z @ H @ z + g0 @ z + f0,
        np.zeros(T * 3),
        jac=lambda z: H @ z + g0,
        method="SLSQP",
        constraints=[{"type": "ineq", "fun": con, "jac": dcon}],
        options={"ftol": 1e-15, "maxiter": 2000},
    )
    assert con(res.x).min() > -1e-8
    U = res.x.reshape(T, 3) * input_unit
    return float(res.fun), model.rollout(x0, U)[-1, :3]


ISOTROPIC = (1e-3, 1e-3, 1e-3)


@pytest.mark.parametrize(
    ("scenario", "input_unit"),
    [
        (lengths_scaled(100.0, RendezvousScenario().q_position), 4.0),
        (lengths_scaled(0.01, RendezvousScenario().q_position), 4e-4),
        (times_scaled(100.0, RendezvousScenario().q_position), 400.0),
    ],
    ids=["lengths x100", "lengths x0.01", "velocities x100"],
)
def test_default_settings_converge_at_any_scale(scenario, input_unit) -> None:
    """No hand-set scales: cost within 1e-6 of an independent optimum, end point within 1 cm."""
    plan = Rendezvous(scenario, default_envelope()).plan(0.0)
    assert plan.converged, plan.scvx.reason
    J, end = independent_optimum(scenario, input_unit)
    assert abs(plan.scvx.cost - J) <= 1e-6 * abs(J), (plan.scvx.cost, J)
    assert np.linalg.norm(plan.final_position - end) <= 0.01
    assert plan.scvx.stop is StopReason.CONVERGED and plan.scvx.step_tail <= 1e-6


def test_keepout_holds_between_the_nodes() -> None:
    rz = Rendezvous(RendezvousScenario(), default_envelope())
    node_only = Rendezvous(RendezvousScenario(keepout_between_nodes=False), default_envelope())
    for lam in (2.0, 3.0):  # the plans that slide along the sphere
        plan = rz.plan(lam)
        fine = rz.model.between(plan.X, plan.U, 100)
        assert np.linalg.norm(fine[..., :3], axis=-1).min() - 10.0 >= -1e-6
        assert plan.min_intersample_margin >= -1e-6 and plan.converged
        assert plan.summary()["min_intersample_margin"] == plan.min_intersample_margin
        # at the nodes only, the ZOH trajectory dips into the sphere between them
        loose = node_only.plan(lam)
        assert loose.min_keepout_margin >= -1e-6 and loose.min_intersample_margin < -1e-5
        assert abs(plan.final_sun_angle_deg - loose.final_sun_angle_deg) < 0.1


def test_fine_propagation_matches_the_nodes() -> None:
    rz = Rendezvous(RendezvousScenario(nodes=20, dt=15.0), default_envelope())
    plan = rz.plan(1.0)
    fine = rz.model.between(plan.X, plan.U, 100)
    np.testing.assert_allclose(fine[:, 0], plan.X[:-1], atol=1e-12)
    np.testing.assert_allclose(fine[:, -1], plan.X[1:], atol=1e-9)


def test_scales_follow_the_problem_and_can_be_set() -> None:
    assert scales(RendezvousScenario()) == pytest.approx((23.43, 0.975, 0.0406), rel=1e-3)
    big = scales(lengths_scaled(100.0, RendezvousScenario().q_position))
    assert np.allclose(big, 100 * np.array(scales(RendezvousScenario())))
    assert scales(RendezvousScenario(position_scale=5.0, input_scale=1.0))[::2] == (5.0, 1.0)
    for key in ("position_scale", "velocity_scale", "input_scale"):
        for bad in (0.0, -1.0, float("nan")):
            with pytest.raises(ValueError, match=f"^{key} must be positive"):
                RendezvousScenario(**{key: bad})


def test_extrapolated_linearization_ends_the_slide_along_the_sphere() -> None:
    """Isotropic weights: the optimum slides slowly along the sphere (every point of it costs
    about the same); the extrapolated keep-out linearization converges, the plain one does not
    within the cap, and both head for the same answer."""
    sc = RendezvousScenario(nodes=50, dt=6.0, q_position=ISOTROPIC)
    fast = Rendezvous(sc, default_envelope()).plan(0.0)
    slow = Rendezvous(sc, default_envelope(), replace(RENDEZVOUS_SCVX, extrapolate=False)).plan(0.0)
    assert fast.converged and any(h["extrapolated"] for h in fast.scvx.history)
    assert not slow.converged and slow.scvx.stop is StopReason.ITERATION_CAP
    assert fast.scvx.cost <= slow.scvx.cost
    assert fast.scvx.cost == pytest.approx(slow.scvx.cost, rel=1e-5)
