"""The Dubins-car scenario of sec:case1: nominal by LQ tracking, BTR sweep over gamma, Monte Carlo.

Problem and notation. The car (:class:`planner.dubins.DubinsCar`, ``dt``, ``T`` steps) starts
at ``x_0 = (1, 1, -pi, 0, 0, 0)`` and must reach ``x_r = (0, 0, -pi, 0, 0, 0)``. The sensor is
the light source ``Lambda(x) = K ||C x - y_s|| + r0`` at ``y_s = (1, 0)``.

Nominal (sec:case1): minimize ``J = sum_{t<T} (x_t - x_r)' Q (x_t - x_r) + u_t' R u_t +
(x_T - x_r)' Q (x_T - x_r)`` subject to the nonlinear dynamics and the boxes, with the goal
enforced by the exact penalty ``w_goal ||x_T - x_r||_1``. Weights (defaults)
``Q = diag(1, 1, 0.1, 0.1, 0.1, 0.1)`` (PSD), ``R = 0.1 I`` (positive definite). Solved by SCP: a QP around the roll-out of
the current inputs (built once, DPP), a trust region ``||dU||_inf <= rho`` that halves when the
true (nonlinear) cost does not decrease; started from a hand-made turn-thrust-brake-turn input.

Then :func:`planner.btr.btr` for every ``gamma`` (one compiled subproblem for the sweep), and
the observer Monte Carlo (:mod:`planner.observer`) on each plan, nominal included.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import cvxpy as cp
import numpy as np

from planner.btr import Bounds, BTRResult, BTRSettings, TrustRegionSubproblem, btr
from planner.dubins import DubinsCar
from planner.ltv import flatten, ltv_dynamics
from planner.observer import MonteCarloResult, monte_carlo
from planner.sensors import LightSourceSensor
from planner.solve import solve_with_fallback

OBSERVER_SUBSPACE = np.eye(6)[:, [0, 1, 3, 4]]
"""The observer corrects position and velocity (:func:`planner.observer.observer_gains`).

The heading and turn rate reach the position output only through the thrust ``u1``: exact
pole placement on a frozen pair gives heading gains that grow like ``1 / |u1|`` and, at the
nodes where the plan coasts or reverses thrust, amplify the measurement noise into errors
three orders of magnitude above the sensor's size (measured: metres of error for a 0.5 mm
sensor). The observer therefore places poles on the position-velocity subsystem, which the
position output always observes; heading and turn rate are propagated with the model
(their error stays zero because the truth tracks the plan and ``xhat_0 = x_0``)."""


@dataclass(frozen=True)
class DubinsScenario:
    """Scenario constants (all documented defaults; the CLI schema mirrors them)."""

    T: int = 50
    dt: float = 0.2
    x0: tuple[float, ...] = (1.0, 1.0, -np.pi, 0.0, 0.0, 0.0)
    goal: tuple[float, ...] = (0.0, 0.0, -np.pi, 0.0, 0.0, 0.0)
    light: tuple[float, float] = (1.0, 0.0)
    K: float = 5e-4
    r0: float = 1e-4
    pos_limits: tuple[float, float] = (-0.5, 1.5)
    v_max: float = 1.0
    omega_max: float = 1.5
    u1_max: float = 1.0
    u2_max: float = 1.0
    Q: tuple[tuple[float, ...], ...] = tuple(
        tuple(float(v) for v in row) for row in np.diag([1.0, 1.0, 0.1, 0.1, 0.1, 0.1])
    )
    R: tuple[tuple[float, ...], ...] = ((0.1, 0.0), (0.0, 0.1))
    w_goal: float = 1e3
    nominal_iters: int = 30
    btr: BTRSettings = field(default_factory=BTRSettings)

    def __post_init__(self) -> None:
        Q, R = np.asarray(self.Q, dtype=float), np.asarray(self.R, dtype=float)
        if Q.shape != (6, 6) or R.shape != (2, 2):
            raise ValueError(f"Q must be 6x6 and R 2x2, got {Q.shape} and {R.shape}")
        for name, M, strict in (("Q", Q, False), ("R", R, True)):
            if not np.allclose(M, M.T):
                raise ValueError(f"{name} must be symmetric")
            low = np.linalg.eigvalsh(M)[0]
            if low < -1e-12 or (strict and low <= 0):
                kind = "positive definite" if strict else "positive semidefinite"
                raise ValueError(f"{name} must be {kind} (smallest eigenvalue {low:.3g})")
        if self.T < 8 or self.dt <= 0:
            raise ValueError(f"T must be >= 8 and dt > 0, got T={self.T}, dt={self.dt}")

    def model(self) -> DubinsCar:
        return DubinsCar(self.dt)

    def sensor(self) -> LightSourceSensor:
        C = np.hstack([np.eye(2), np.zeros((2, 4))])
        return LightSourceSensor(self.K, np.asarray(self.light), self.r0, C)

    def bounds(self) -> Bounds:
        lo, hi = self.pos_limits
        inf = np.inf
        return Bounds(
            x_lo=np.array([lo, lo, -inf, -self.v_max, -self.v_max, -self.omega_max]),
            x_hi=np.array([hi, hi, inf, self.v_max, self.v_max, self.omega_max]),
            u_lo=-np.array([self.u1_max, self.u2_max]),
            u_hi=np.array([self.u1_max, self.u2_max]),
        )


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
