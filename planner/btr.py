"""Basic trust-region algorithm for estimation-aware deviations from a nominal (alg:BTR).

Problem 1 (Eq:obs_nom1)::

    max_U  D_O^l(X)   s.t.  x_{t+1} = f(x_t, u_t),  sum_t ||x_t - xbar_t||_2 <= gamma,
                            x_0 = xbar_0,  x_T = xbar_T,  state and input bounds

with the nominal ``Xbar: [T+1, n]``, ``Ubar: [T, m]``. ``gamma`` bounds the *total deviation*
from the nominal (Algorithm 1 and Fig. btr1 speak of the total deviation), measured as the sum
over nodes of the per-node 2-norm, in the state's units (metres, radians, m/s, rad/s mixed as
in ``x``). It implies ``||x_t - xbar_t|| <= gamma`` at every node, the bound of Problem 1.

Problem 2 (Eq:obs_nom2), the convex subproblem at iterate ``(X^k, U^k)`` with the linearization
``A_t, B_t`` there and ``s1``, ``s2`` frozen at ``X^k``::

    max_{dX, dU}  surrogate(X^k + dX) - w_goal ||x^k_T + dx_T - xbar_T||_1     (eq:cost1)
    s.t.  dX_{t+1} = A_t dX_t + B_t dU_t,  dX_0 = 0,
          ||dX_t||_inf <= Delta,  sum_t ||x^k_t + dx_t - xbar_t|| <= gamma,  boxes on X, U

built once (vectorized, DPP; every iterate-dependent number, ``gamma`` included, is a
``cp.Parameter``), so a whole ``gamma`` sweep compiles once. The goal ``x_T = xbar_T`` enters
as an exact penalty rather than the equality ``dx_T = 0`` of Problem 2: a roll-out may miss the
goal by up to ``terminal_tol`` and a later, smaller trust region could not close that gap with
a hard equality (the subproblem would be infeasible); the penalty drives it back to zero.

Algorithm 1 with ``Delta = alpha * l^r``: the candidate is the nonlinear roll-out of
``U^k + dU`` (always dynamically feasible; the terminal constraint is written on ``X^k_T`` so
linearization drift does not accumulate). A candidate is discarded and ``r`` grows when it
breaks the exploration bound (Algorithm 1), leaves the boxes, misses the goal by more than
``terminal_tol`` (the linearization is not accurate in this trust region), or lowers the
unclipped bound value (a
standard trust-region acceptance test; it makes ``D_O^l`` non-decreasing over accepted
iterations, since ``s1``, ``s2`` are re-evaluated at the candidate). Stop when an accepted step
moves the trajectory by less than ``step_tol`` or ``Delta`` falls below ``min_trust``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import cvxpy as cp
import numpy as np

from planner.btr_settings import Bounds, BTRSettings
from planner.ltv import flatten, ltv_dynamics
from planner.model import Model
from planner.observability import (
    D_lower,
    linearize,
    observability_factors,
    surrogate_cvx,
)
from planner.sensors import Sensor
from planner.solve import solve_with_fallback


@dataclass(frozen=True)
class Iteration:
    """One subproblem solve of Algorithm 1."""

    iteration: int
    D_lower: float
    deviation: float
    trust_region: float
    accepted: bool
    solve_seconds: float
    compile_seconds: float
    solver: str


@dataclass(frozen=True)
class BTRResult:
    """Outcome of Algorithm 1 for one ``gamma``.

    Attributes
    ----------
    X : ``[T+1, n]``, U : ``[T, m]`` the returned (last accepted) trajectory.
    D_lower : its ``D_O^l``.
    history : every solve, accepted or not.
    converged : stopped by ``step_tol`` or ``min_trust`` (not by ``max_iter``).
    max_deviation : ``max_t ||x_t - xbar_t||``; total_deviation: ``sum_t ||x_t - xbar_t||``.
    terminal_error : ``||x_T - xbar_T||``.
    seconds : wall time of the run.
    """

    X: np.ndarray
    U: np.ndarray
    gamma: float
    D_lower: float
    history: list[Iteration] = field(default_factory=list)
    converged: bool = False
    max_deviation: float = 0.0
    total_deviation: float = 0.0
    terminal_error: float = 0.0
    seconds: float = 0.0

    @property
    def D_lower_history(self) -> list[float]:
        """``D_O^l`` at the start and after each accepted iteration."""
        return [it.D_lower for it in self.history if it.accepted]


class TrustRegionSubproblem:
    """Problem 2 for a model, sensor, horizon and bounds, built once (DPP).

    Parameters
    ----------
    model, sensor : the dynamics and the output-set size.
    T : number of steps.
    bounds : state and input boxes.
    settings : bound form and Lipschitz method (fixed at build time).
    """

    def __init__(
        self, model: Model, sensor: Sensor, T: int, bounds: Bounds, settings: BTRSettings
    ) -> None:
        n, m = model.n, model.m
        self.A = cp.Parameter((T, n * n), name="A")
        self.B = cp.Parameter((T, n * m), name="B")
        self.Xk = cp.Parameter((T + 1, n), name="Xk")
        self.Uk = cp.Parameter((T, m), name="Uk")
        self.Xbar = cp.Parameter((T + 1, n), name="Xbar")
        self.trust = cp.Parameter(nonneg=True, name="Delta")
        self.gamma = cp.Parameter(nonneg=True, name="gamma")
        s1_shape = () if settings.form == "stacked" else (T + 1,)
        self.s1_eps = cp.Parameter(s1_shape, nonneg=True, name="s1_eps")
        self.r = cp.Parameter(T + 1, nonneg=True, name="r")
        self.dX = cp.Variable((T + 1, n), name="dX")
        self.dU = cp.Variable((T, m), name="dU")
        X, U = self.Xk + self.dX, self.Uk + self.dU
        surrogate, extra = surrogate_cvx(sensor, X, self.s1_eps, self.r, settings.lipschitz)
        objective = surrogate - settings.w_goal * cp.norm1(X[T] - self.Xbar[T])
        cons = [
            ltv_dynamics(self.A, self.B, self.dX, self.dU),
            self.dX[0] == 0,
            cp.abs(self.dX) <= self.trust,
            cp.sum(cp.norm(X - self.Xbar, 2, axis=1)) <= self.gamma,
            *extra,
        ]
        cons += _box(X, bounds.x_lo, bounds.x_hi) + _box(U, bounds.u_lo, bounds.u_hi)
        self.problem = cp.Problem(cp.Maximize(objective), cons)
        if not self.problem.is_dpp():
            raise RuntimeError("BTR subproblem is not DPP")


def _box(Z: cp.Expression, lo: np.ndarray, hi: np.ndarray) -> list[cp.Constraint]:
    """Constraints ``lo <= Z[:, j] <= hi`` for the finite bounds only."""
    cons = []
    for bound, sign in ((np.asarray(lo, float), -1.0), (np.asarray(hi, float), 1.0)):
        cols = np.flatnonzero(np.isfinite(bound))
        if cols.size:
            cons.append(sign * Z[:, cols] <= sign * bound[cols][None, :])
    return cons


def within(X: np.ndarray, U: np.ndarray, bounds: Bounds, tol: float = 1e-6) -> bool:
    """Whether ``X: [T+1, n]`` and ``U: [T, m]`` satisfy the boxes up to ``tol``."""
    return bool(
        np.all(X >= bounds.x_lo - tol)
        and np.all(X <= bounds.x_hi + tol)
        and np.all(U >= bounds.u_lo - tol)
        and np.all(U <= bounds.u_hi + tol)
    )


def btr(
    model: Model,
    sensor: Sensor,
    Xbar: np.ndarray,
    Ubar: np.ndarray,
    gamma: float,
    settings: BTRSettings,
    subproblem: TrustRegionSubproblem,
    bounds: Bounds,
) -> BTRResult:
    """Algorithm 1 (alg:BTR) from the nominal ``Xbar: [T+1, n]``, ``Ubar: [T, m]`` for one
    ``gamma``.

    Raises
    ------
    ValueError
        For a negative or non-finite ``gamma``.
    RuntimeError
        When a subproblem fails with every solver (names the iteration and statuses).
    """
    if not (np.isfinite(gamma) and gamma >= 0):
        raise ValueError(f"gamma must be finite and >= 0, got {gamma}")
    start = time.perf_counter()
    sp = subproblem
    sp.Xbar.value, sp.gamma.value = Xbar, gamma
    Xk, Uk = Xbar.copy(), Ubar.copy()

    def bound_value(X: np.ndarray, U: np.ndarray, clip: bool) -> float:
        A, C = linearize(model, X, U)
        return D_lower(sensor, X, A, C, settings.eps, settings.form, settings.lipschitz, clip)

    value_k = bound_value(Xk, Uk, clip=False)
    history = [Iteration(0, max(value_k, 0.0), 0.0, settings.alpha, True, 0.0, 0.0, "")]
    r_exp, converged = 0, False
    for k in range(1, settings.max_iter + 1):
        trust = settings.alpha * settings.shrink**r_exp
        if trust < settings.min_trust:
            converged = True
            break
        A, B = model.jac_f(Xk[:-1], Uk)
        fac = observability_factors(A, model.jac_h(Xk), settings.form)
        sp.A.value, sp.B.value = flatten(A), flatten(B)
        sp.Xk.value, sp.Uk.value, sp.trust.value = Xk, Uk, trust
        sp.s1_eps.value, sp.r.value = fac.s1 * settings.eps, fac.s2 * settings.eps
        solver, compile_s, solve_s = solve_with_fallback(sp.problem, f"BTR iteration {k}")
        U_new = Uk + sp.dU.value
        X_new = model.rollout(Xk[0], U_new)
        deviation = float(np.linalg.norm(X_new - Xbar, axis=1).sum())
        value_new = bound_value(X_new, U_new, clip=False)
        accepted = (
            deviation <= gamma + 1e-6
            and value_new >= value_k - 1e-12
            and within(X_new, U_new, bounds)
            and np.linalg.norm(X_new[-1] - Xbar[-1]) <= settings.terminal_tol
        )
        history.append(
            Iteration(
                k, max(value_new, 0.0), deviation, trust, accepted, solve_s, compile_s, solver
            )
        )
        if not accepted:
            r_exp += 1
            continue
        step = float(np.linalg.norm(X_new - Xk))
        Xk, Uk, value_k = X_new, U_new, value_new
        if step < settings.step_tol:
            converged = True
            break
    dev = np.linalg.norm(Xk - Xbar, axis=1)
    return BTRResult(
        X=Xk,
        U=Uk,
        gamma=float(gamma),
        D_lower=bound_value(Xk, Uk, clip=True),
        history=history,
        converged=converged,
        max_deviation=float(dev.max()),
        total_deviation=float(dev.sum()),
        terminal_error=float(np.linalg.norm(Xk[-1] - Xbar[-1])),
        seconds=time.perf_counter() - start,
    )
