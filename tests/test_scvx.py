"""Tests of the general SCvx solver (planner/scvx.py) on small linear and nonlinear problems."""

from __future__ import annotations

import math
from dataclasses import replace

import cvxpy as cp
import numpy as np
import pytest

from planner.model import LinearModel, Model
from planner.scvx import NodeConstraint, SCvx, SCvxSettings
from planner.scvx_rules import StopReason, accept_step, certified, geometric_tail

GOAL = np.array([2.0, 0.0])
RADIUS = 0.5


class DragPointMass(Model):
    """Planar point mass with quadratic drag: nonlinear, Jacobians by finite differences."""

    n, m, p = 4, 2, 2

    def __init__(self, dt: float = 0.1, k: float = 0.5) -> None:
        self.dt, self.k = dt, k

    def f(self, X: np.ndarray, U: np.ndarray) -> np.ndarray:
        X, U = np.asarray(X, dtype=float), np.asarray(U, dtype=float)
        v = X[..., 2:]
        speed = np.linalg.norm(v, axis=-1, keepdims=True)
        return np.concatenate(
            [X[..., :2] + self.dt * v, v + self.dt * (U - self.k * speed * v)], axis=-1
        )

    def h(self, X: np.ndarray) -> np.ndarray:
        return np.asarray(X)[..., :2]


def double_integrator(dt: float = 0.1) -> LinearModel:
    A = np.eye(4)
    A[:2, 2:] = dt * np.eye(2)
    B = np.vstack([0.5 * dt**2 * np.eye(2), dt * np.eye(2)])
    return LinearModel(A, B, np.hstack([np.eye(2), np.zeros((2, 2))]), dt)


def disc(centre: np.ndarray, radius: float) -> NodeConstraint:
    """Keep out of a disc in the position plane: ``r^2 - ||p - c||^2 <= 0``."""

    def g(X: np.ndarray) -> np.ndarray:
        return (radius**2 - np.sum((X[..., :2] - centre) ** 2, axis=-1))[..., None]

    def jac(X: np.ndarray) -> np.ndarray:
        J = np.zeros(X.shape[:-1] + (1, X.shape[-1]))
        J[..., 0, :2] = -2.0 * (X[..., :2] - centre)
        return J

    return NodeConstraint(g=g, jac=jac, q=1, name="disc", columns=(0, 1), concave=True)


def cost(X: cp.Expression, U: cp.Expression) -> tuple[cp.Expression, list]:
    return cp.sum_squares(X[:, :2] - GOAL[None]) + 0.1 * cp.sum_squares(U), []


def cost_value(X: np.ndarray, U: np.ndarray) -> float:
    return float(np.sum((X[:, :2] - GOAL) ** 2) + 0.1 * np.sum(U**2))


SETTINGS = SCvxSettings(penalty=100.0, trust_region=1.0, trust_region_max=10.0)
X0 = np.array([-2.0, 0.1, 0.0, 0.0])
T = 40


def run(model: Model, settings: SCvxSettings = SETTINGS, centre=(0.0, 0.0), radius=RADIUS):
    solver = SCvx(model, T, cost, cost_value, [disc(np.asarray(centre), radius)], settings)
    U0 = np.zeros((T, 2))
    return solver, solver.solve(X0, model.rollout(X0, U0), U0)


def test_nonlinear_problem_converges_feasible_and_dynamically_exact() -> None:
    model = DragPointMass()
    solver, res = run(model)
    assert res.converged, res.reason
    assert res.max_virtual_control < 1e-6 and res.max_slack < 1e-6
    assert np.linalg.norm(res.X[:, :2], axis=1).min() >= RADIUS - 1e-6  # every node outside
    assert res.max_dynamics_defect < 1e-6
    assert np.abs(model.rollout(X0, res.U) - res.X).max() < 1e-6
    accepted = [h["merit"] for h in res.history if h["accepted"]]
    assert all(b <= a + 1e-9 for a, b in zip(accepted, accepted[1:], strict=False))
    assert res.X[-1, 0] > 1.5  # it went around the disc towards the goal
    # time-varying linearization: A_t and B_t are parameters of the compiled problem
    assert len(solver.A_cols) == model.n and len(solver.B_cols) == model.m


def test_subproblem_is_dpp_and_compiled_once() -> None:
    solver, res = run(DragPointMass())
    assert list(solver._problems) == ["CLARABEL"]
    problem = solver._problems["CLARABEL"]
    assert problem.is_dpp()
    param_prog = problem._cache.param_prog
    solver.solve(X0, res.X, res.U)  # a second solve re-uses the compiled parameter map
    assert problem._cache.param_prog is param_prog
    assert res.compile_seconds > 0 and res.solve_seconds > 0
    for h in res.history:
        assert h["overhead_seconds"] == pytest.approx(h["seconds"] - h["solve_seconds"])


def test_linear_model_compiles_its_dynamics_in() -> None:
    solver, res = run(double_integrator())
    assert res.converged and solver.A_cols == [] and solver.c is None
    assert res.max_dynamics_defect < 1e-6
    assert np.linalg.norm(res.X[:, :2], axis=1).min() >= RADIUS - 1e-6


def test_penalty_acts_on_violation_only() -> None:
    """A disc far from the path: SCvx returns the convex optimum without it, slack zero."""
    model = double_integrator()
    _, res = run(model, centre=(0.0, 50.0), radius=1.0)
    X, U = cp.Variable((T + 1, 4)), cp.Variable((T, 2))
    direct = cp.Problem(
        cp.Minimize(cost(X, U)[0]),
        [X[0] == X0, X[1:] == X[:-1] @ model.A.T + U @ model.B.T],
    )
    direct.solve(solver="CLARABEL")
    assert res.converged and res.max_slack == pytest.approx(0.0, abs=1e-9)
    assert np.abs(res.X - X.value).max() < 1e-5
    assert res.cost == pytest.approx(direct.value, rel=1e-7)


def test_inexact_penalty_is_not_reported_as_converged() -> None:
    """With a penalty below the multiplier, virtual control cuts through the disc."""
    _, res = run(DragPointMass(), replace(SETTINGS, penalty=10.0, max_iterations=15))
    assert not res.converged
    assert res.max_virtual_control > 1e-3
    assert res.reason == "iteration cap (15) reached" and res.stop is StopReason.ITERATION_CAP


def test_ratio_test_rejects_steps_and_shrinks_the_trust_region() -> None:
    settings = replace(SETTINGS, penalty=1e3, max_iterations=12, extrapolate=False)
    _, res = run(DragPointMass(), settings)
    h = res.history
    rejected = [k for k, e in enumerate(h[:-1]) if not e["accepted"]]
    assert rejected, "the large penalty makes early steps fail the ratio test"
    for k in rejected:
        assert h[k]["rho"] < settings.rho0
        assert h[k + 1]["trust_region"] == pytest.approx(h[k]["trust_region"] / settings.shrink)
    for k, e in enumerate(h[:-1]):
        if e["rho"] >= settings.rho2:
            grown = min(e["trust_region"] * settings.grow, settings.trust_region_max)
            assert h[k + 1]["trust_region"] == pytest.approx(grown)
    accepted = [e["merit"] for e in h if e["accepted"]]
    assert res.history[0]["merit"] >= min(accepted)
    assert all(b <= a + 1e-9 for a, b in zip(accepted, accepted[1:], strict=False))


def test_stopping_rule_needs_the_cost_change() -> None:
    _, res = run(double_integrator(), replace(SETTINGS, tol_cost=1e-300, max_iterations=4))
    assert not res.converged and res.reason == "iteration cap (4) reached"
    assert res.max_virtual_control < 1e-6 and res.max_slack < 1e-6  # feasible, still running


def test_fallback_solver_takes_over() -> None:
    settings = replace(SETTINGS, solver="SCIPY", fallback_solvers=("CLARABEL",))
    _, res = run(double_integrator(), settings)
    assert res.converged
    assert {h["solver"] for h in res.history} == {"CLARABEL"}
    assert all(h["solver_failures"][0].startswith("SCIPY: solver error") for h in res.history)


def test_every_solver_failing_raises_with_statuses() -> None:
    with pytest.raises(
        RuntimeError, match=r"SCvx iteration 0: subproblem: not solved by any solver .*CLARABEL"
    ):
        run(double_integrator(), replace(SETTINGS, solver_max_iterations=1))


def test_bad_settings_and_arguments() -> None:
    for kwargs, message in [
        ({"rho0": 0.5}, "rho0 < rho1 < rho2"),
        ({"shrink": 1.0}, "shrink and grow"),
        ({"trust_region": 1e3}, "trust region"),
        ({"tol_cost": 0.0}, "^tol_cost must be a positive number"),
        ({"tol_step": -1e-5}, "^tol_step must be a positive number"),
        ({"tol_feasibility": float("nan")}, "^tol_feasibility must be a positive number"),
        ({"penalty": 0}, "^penalty must be a positive number"),
        ({"max_iterations": 0}, "max_iterations"),
        ({"extrapolate_window": 1}, "^extrapolate_window must be an integer >= 2"),
        ({"extrapolate_window": 2.5}, "^extrapolate_window must be an integer >= 2"),
        ({"extrapolate_window": True}, "^extrapolate_window must be an integer >= 2"),
    ]:
        with pytest.raises(ValueError, match=message):
            replace(SETTINGS, **kwargs)
    model = double_integrator()
    with pytest.raises(ValueError, match="^solver: solver 'NO_SUCH_SOLVER' is not installed"):
        SCvx(model, T, cost, cost_value, [], replace(SETTINGS, solver="NO_SUCH_SOLVER"))
    with pytest.raises(ValueError, match="^fallback_solvers: solver 'NOPE' is not installed"):
        SCvx(model, T, cost, cost_value, [], replace(SETTINGS, fallback_solvers=("NOPE",)))
    with pytest.raises(ValueError, match="full row rank"):
        SCvx(model, T, cost, cost_value, [], SETTINGS, E=np.zeros((4, 4)))
    with pytest.raises(ValueError, match="x_scale"):
        SCvx(model, T, cost, cost_value, [], SETTINGS, x_scale=np.array([1.0, -1.0, 1.0, 1.0]))


def test_step_acceptance_rule() -> None:
    st = SETTINGS  # rho0, rho1, rho2 = 0, 0.25, 0.7; shrink 2, grow 3.2; max 10
    assert accept_step(-0.1, 1.0, st) == (False, 0.5)
    assert accept_step(0.1, 1.0, st) == (True, 0.5)
    assert accept_step(0.5, 1.0, st) == (True, 1.0)
    assert accept_step(0.9, 1.0, st) == (True, pytest.approx(3.2))
    assert accept_step(0.9, 5.0, st) == (True, 10.0)  # clipped at trust_region_max


def test_geometric_tail_and_certificate() -> None:
    steps = [0.5**k for k in range(6)]
    assert geometric_tail(steps) == pytest.approx(sum(0.5**k for k in range(6, 200)))
    assert geometric_tail([1.0, 0.5]) == math.inf  # too few steps to estimate a rate
    assert geometric_tail([1.0, 0.9, 0.95]) == math.inf  # not contracting
    st = replace(SETTINGS, tol_step=1e-3, tol_cost=1e-6)
    done, step_tail, _ = certified([1e-2, 5e-3, 2.5e-3], [1e-3, 1e-4, 1e-5], 1.0, True, st)
    assert not done and step_tail == pytest.approx(2.5e-3)
    done, _, _ = certified([1e-2, 5e-3, 2.5e-3, 1e-9], [1e-3, 1e-4, 1e-5, 1e-14], 1.0, True, st)
    assert done  # a step at round-off level
    assert not certified([1e-2, 1e-3, 1e-9], [1e-3, 1e-4, 1e-14], 1.0, False, st)[0]


def test_stopping_rule_certifies_its_tolerance() -> None:
    """The returned cost and states are within the tolerances of a much longer run's."""
    solver, res = run(double_integrator())
    assert res.converged and res.stop is StopReason.CONVERGED
    assert res.step_tail <= SETTINGS.tol_step and res.cost_tail <= SETTINGS.tol_cost * res.cost
    tight = replace(SETTINGS, tol_step=1e-10, tol_cost=1e-13, max_iterations=300)
    _, ref = run(double_integrator(), tight)
    assert ref.converged and ref.iterations > res.iterations
    assert abs(res.cost - ref.cost) <= SETTINGS.tol_cost * abs(ref.cost)
    assert np.abs(res.X - ref.X).max() <= SETTINGS.tol_step  # x_scale = 1 here


def test_anderson_extrapolation_is_exact_for_a_linear_slide() -> None:
    """Plain iterates of a linear map with 3 modes (rates 0.98, 0.9, 0.5, the slow slide along
    the sphere): the extrapolated linearization point is the map's fixed point in the columns
    the keep-out uses (positions), the velocities stay at the reference; too short a run, or
    a jump beyond ``extrapolate_max`` times the last step, gives none."""
    from planner.rendezvous import Rendezvous, default_envelope
    from planner.rendezvous_scenario import RendezvousScenario

    solver = Rendezvous(RendezvousScenario(nodes=20), default_envelope()).solver
    rng = np.random.default_rng(0)
    x_star = rng.normal(size=(20, 6)) * 10.0
    modes = rng.normal(size=(3, 20, 6))
    rates = np.array([0.98, 0.9, 0.5])
    run = [x_star + np.einsum("k,ktj->tj", rates**i, modes) for i in range(9)]
    z = solver._extrapolated(run)
    np.testing.assert_allclose(z[:, :3], x_star[:, :3], atol=1e-6)
    np.testing.assert_array_equal(z[:, 3:], run[-1][:, 3:])
    assert solver._extrapolated(run[:8]) is None  # fewer than extrapolate_window + 1 iterates
    solver.settings = replace(solver.settings, extrapolate_max=5.0)
    assert solver._extrapolated(run) is None
