"""The Dubins-car plans of sec:case1: nominal by LQ tracking, BTR sweep over gamma, Monte Carlo.

Scenario: :class:`planner.dubins_scenario.DubinsScenario`. Nominal (sec:case1): minimize
``J = sum_{t<T} (x_t - x_r)' Q (x_t - x_r) + u_t' R u_t + (x_T - x_r)' Q (x_T - x_r)`` subject
to the nonlinear dynamics and the boxes, with the goal enforced by the exact penalty
``w_goal ||x_T - x_r||_1``. Weights (defaults) ``Q = diag(1, 1, 0.1, 0.1, 0.1, 0.1)`` (PSD),
``R = 0.1 I`` (positive definite). Solved by SCP: a QP around the roll-out of the current
inputs (built once, DPP), a trust region ``||dU||_inf <= rho`` that halves when the true
(nonlinear) cost does not decrease; started from a hand-made turn-thrust-brake-turn input.

Then :func:`planner.btr.btr` (Algorithm 1, alg:BTR) for every ``gamma`` (one compiled
subproblem for the sweep), and the observer Monte Carlo (:func:`planner.observer.monte_carlo`)
on each plan, nominal included.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from typing import Any

import cvxpy as cp
import numpy as np

from planner.btr import BTRResult, TrustRegionSubproblem, btr
from planner.dubins_scenario import OBSERVER_SUBSPACE, DubinsScenario
from planner.ltv import flatten, ltv_dynamics
from planner.observer import MonteCarloResult, monte_carlo
from planner.solve import solve_with_fallback


def initial_inputs(sc: DubinsScenario) -> np.ndarray:
    """Turn towards the goal, thrust, brake, turn back: ``[T, 2]`` (an SCP starting guess)."""
    T, dt = sc.T, sc.dt
    x0, goal = np.asarray(sc.x0), np.asarray(sc.goal)
    d = goal[:2] - x0[:2]
    turn = np.arctan2(d[1], d[0]) - x0[2]
    turn = (turn + np.pi) % (2 * np.pi) - np.pi
    k = max(T // 8, 1)
    a = turn / (k * dt) ** 2
    U = np.zeros((T, 2))
    U[:k, 1], U[k : 2 * k, 1] = a, -a
    U[T - 2 * k : T - k, 1], U[T - k :, 1] = -a, a
    m = (T - 4 * k) // 2
    b = np.linalg.norm(d) / (m * dt) ** 2
    U[2 * k : 2 * k + m, 0], U[2 * k + m : 2 * k + 2 * m, 0] = b, -b
    return np.clip(U, -np.array([sc.u1_max, sc.u2_max]), [sc.u1_max, sc.u2_max])


def nominal(sc: DubinsScenario) -> tuple[np.ndarray, np.ndarray, dict]:
    """LQ-tracking nominal by SCP. Returns ``X: [T+1, 6]``, ``U: [T, 2]`` and solve stats."""
    model, T, bounds = sc.model(), sc.T, sc.bounds()
    n, m = model.n, model.m
    xr = np.asarray(sc.goal)
    w, V = np.linalg.eigh(np.asarray(sc.Q, dtype=float))
    FQ = V * np.sqrt(np.maximum(w, 0.0))  # Q = FQ FQ'
    w, V = np.linalg.eigh(np.asarray(sc.R, dtype=float))
    FR = V * np.sqrt(w)
    A, B = cp.Parameter((T, n * n)), cp.Parameter((T, n * m))
    Xk, Uk = cp.Parameter((T + 1, n)), cp.Parameter((T, m))
    rho = cp.Parameter(nonneg=True)
    dX, dU = cp.Variable((T + 1, n)), cp.Variable((T, m))
    X, U = Xk + dX, Uk + dU
    cost = (
        cp.sum_squares((X - xr[None, :]) @ FQ)
        + cp.sum_squares(U @ FR)
        + sc.w_goal * cp.norm1(X[T] - xr)
    )
    cons = [ltv_dynamics(A, B, dX, dU), dX[0] == 0, cp.abs(dU) <= rho]
    for Z, lo, hi in ((X, bounds.x_lo, bounds.x_hi), (U, bounds.u_lo, bounds.u_hi)):
        cols = np.flatnonzero(np.isfinite(lo))
        cons += [Z[:, cols] >= lo[cols][None, :], Z[:, cols] <= hi[cols][None, :]]
    prob = cp.Problem(cp.Minimize(cost), cons)

    def true_cost(Xv: np.ndarray, Uv: np.ndarray) -> float:
        return float(
            np.sum(((Xv - xr) @ FQ) ** 2)
            + np.sum((Uv @ FR) ** 2)
            + sc.w_goal * np.abs(Xv[T] - xr).sum()
        )

    Uv = initial_inputs(sc)
    Xv = model.rollout(np.asarray(sc.x0), Uv)
    J, trust, iters, compile_s, solve_s = true_cost(Xv, Uv), 0.5, 0, 0.0, 0.0
    start = time.perf_counter()
    for iters in range(1, sc.nominal_iters + 1):
        Aj, Bj = model.jac_f(Xv[:-1], Uv)
        A.value, B.value, Xk.value, Uk.value, rho.value = flatten(Aj), flatten(Bj), Xv, Uv, trust
        _, c_s, s_s = solve_with_fallback(prob, f"nominal SCP iteration {iters}")
        compile_s, solve_s = compile_s + c_s, solve_s + s_s
        U_new = Uv + dU.value
        X_new = model.rollout(Xv[0], U_new)
        J_new = true_cost(X_new, U_new)
        if J_new <= J:
            step = np.abs(U_new - Uv).max()
            Xv, Uv, J = X_new, U_new, J_new
            if step < 1e-5:
                break
        else:
            trust *= 0.5
            if trust < 1e-6:
                break
    stats = {
        "iterations": iters,
        "cost": J,
        "terminal_error": float(np.linalg.norm(Xv[T] - xr)),
        "seconds": time.perf_counter() - start,
        "compile_seconds": compile_s,
        "solve_seconds": solve_s,
    }
    return Xv, Uv, stats


@dataclass(frozen=True)
class SweepRun:
    """One plan of the sweep: the BTR result and its Monte Carlo."""

    btr: BTRResult
    mc: MonteCarloResult

    def summary(self) -> dict[str, Any]:
        """The per-run entry of ``eatraj plan dubins``'s summary.json (docs/planner.md)."""
        res = self.btr
        solves = res.history[1:]
        return {
            "gamma": res.gamma,
            "D_lower": res.D_lower,
            "D_lower_history": res.D_lower_history,
            "iterations": len(solves),
            "accepted": sum(it.accepted for it in solves),
            "max_deviation": res.max_deviation,
            "total_deviation": res.total_deviation,
            "terminal_error": res.terminal_error,
            "converged": res.converged,
            "seconds": res.seconds,
            "solve_seconds": sum(it.solve_seconds for it in solves),
            "compile_seconds": sum(it.compile_seconds for it in solves),
            "history": [dataclasses.asdict(it) for it in res.history],
            "mc": self.mc.scalars(),
        }


def sweep(
    sc: DubinsScenario, gammas: list[float], rollouts: int, seed: int
) -> tuple[np.ndarray, np.ndarray, dict, list[SweepRun], float]:
    """Nominal, BTR for each ``gamma`` and the Monte Carlo of each plan.

    Returns ``Xbar``, ``Ubar``, the nominal stats, one :class:`SweepRun` per ``gamma`` (in the
    given order; ``gamma = 0`` returns the nominal) and the subproblem build seconds.
    """
    model, sensor, bounds = sc.model(), sc.sensor(), sc.bounds()
    Xbar, Ubar, stats = nominal(sc)
    t0 = time.perf_counter()
    sub = TrustRegionSubproblem(model, sensor, sc.T, bounds, sc.btr)
    build_s = time.perf_counter() - t0
    runs = []
    for i, gamma in enumerate(gammas):
        res = btr(model, sensor, Xbar, Ubar, gamma, sc.btr, sub, bounds)
        mc = monte_carlo(
            model, sensor, res.X, res.U, rollouts, seed, run_index=i, subspace=OBSERVER_SUBSPACE
        )
        runs.append(SweepRun(res, mc))
    return Xbar, Ubar, stats, runs, build_s
