"""Successive convexification (SCvx) for nonlinear dynamics and nonconvex path constraints.

Problem (Eq:obs_aug / Eq:sat_obs of the paper, solved as in sec:scvx_imp, eq:svxsat2)::

    min_{x, u}   J0(x, u)                                  (convex: task cost - lambda_obs D_O^l)
    s.t.         x_{t+1} = f(x_t, u_t),      t = 0, ..., T-1
                 g(x_t) <= 0,                t = 0, ..., T     (nonconvex, q per node)
                 x_0 = x_init

with ``x: [T+1, n]``, ``u: [T, m]``. Around the reference ``(xbar, ubar)`` of iteration ``k`` the
convex subproblem is::

    min   J0(x, u) + penalty * ( sum_t ||E v_t||_1 + sum_t 1' s_t )
    s.t.  x_{t+1} = A_t x_t + B_t u_t + c_t + E v_t
          c_t = f(xbar_t, ubar_t) - A_t xbar_t - B_t ubar_t
          g(xbar_t) + G_t (x_t - xbar_t) <= s_t,    s_t >= 0
          ||u_t - ubar_t||_inf <= Delta,            x_0 = x_init

``A_t = df/dx``, ``B_t = df/du``, ``G_t = dg/dx`` at the reference; ``v: [T, n_v]`` is the virtual
control with ``E: [n, n_v]`` of full row rank (so any dynamics defect is reachable), ``s: [T+1, q]``
the constraint slack. Both penalties are exact 1-norm penalties; the slack is non-negative, so
the penalty acts on the violation only, never on ``|g|``. The objective ``J0`` enters exactly
(it is convex), only the dynamics and ``g`` are linearized. The subproblem is built ONCE with
``cp.Parameter``s for ``A_t, B_t, c_t``, the used columns of ``G_t``, the constraint offset,
``ubar``, ``x_init`` and ``Delta`` (DPP, so cvxpy compiles it once per solver and each
iteration only re-applies the parameters); the time axis is vectorized (the only Python loops
run over state/input columns). For a :class:`~planner.model.LinearModel` the linearization is
the model itself (``c_t = 0``), so ``A`` and ``B`` are compiled in as constants: cvxpy's compile
time grows with (variables) x (parameter entries), and the rendezvous compiled in 4.3 s with
``A_t``, ``B_t`` as parameters against 0.3 s without.

Scaling: the subproblem's variables are ``x / x_scale`` and ``u / u_scale`` (diagonal scalings
given by the caller, e.g. derived from the problem as :func:`planner.rendezvous_scenario.scales`
does), which keeps the interior-point solver well conditioned. Everything else is in scaled
units too, so that it means the same at any problem scale: the trust region ``Delta`` (scaled
inputs), the virtual-control penalty and ``tol_feasibility`` (the defect over ``x_scale``);
constraints should be dimensionless (the keep-out is ``1 - ||p|| / d``). A linear model gets no
virtual control by default (its subproblem dynamics are exact).

A node constraint may carry a margin ``tighten(X, U) >= 0`` (``g + tighten <= 0`` is imposed),
evaluated at the reference, never shrinking during a solve, and held fixed in the ratio test;
``tighten_free`` adds a margin recomputed at every reference that may shrink.

Step acceptance (Mao, Szmuk & Acikmese, "Successive convexification of non-convex optimal
control problems", the SCvx of the paper's reference; :func:`planner.scvx_rules.accept_step`):
the nonlinear merit

    phi(x, u) = J0 + penalty * ( sum_t ||(x_{t+1} - f(x_t, u_t)) / x_scale||_1
                                 + sum_t 1' max(g(x_t) + tighten_t, 0) )

is compared with the subproblem's optimal value ``L`` (its prediction) through
``rho = (phi(ref) - phi(new) + eta) / (phi(ref) - L(new) + eta)``, ``eta`` the round-off of the
subproblem solution (``penalty`` times its own residual in the dynamics and constraint rows):

- ``rho < rho0``: reject the step, ``Delta /= shrink``;
- ``rho0 <= rho < rho1``: accept, ``Delta /= shrink``;
- ``rho1 <= rho < rho2``: accept, keep ``Delta``;
- ``rho >= rho2``: accept, ``Delta *= grow``;

with ``Delta`` clipped to ``[trust_region_min, trust_region_max]``. Stopping
(:func:`planner.scvx_rules.certified`): converged after an accepted step whose virtual control
and slack are below ``tol_feasibility`` and whose geometric-tail estimates of the remaining
change (``tol_step``, scaled variables) and merit decrease (``tol_cost``, relative) are within
their tolerances; otherwise :class:`~planner.scvx_rules.StopReason` says why (iteration cap,
trust region below its minimum).

Concave constraints (``NodeConstraint.concave``, e.g. a keep-out sphere) are conservative
wherever they are linearized; when the iterates slide along them at a steady linear rate they
are linearized at the Anderson (minimal-polynomial) extrapolation of the last
``extrapolate_window`` plain steps (:meth:`SCvx._extrapolated`).

Solver: the structured interior-point method ``RICCATI`` (:mod:`planner.riccati_ipm`) where it
is on the path and takes the subproblem (a linear model without virtual control, with the
cost given stage-wise as a :class:`~planner.stage_cost.StageCost`); then the one cvxpy solver
path (:func:`convex.solve.solve_path`): ``qp_solver`` when the subproblem is a QP (no cones),
``solver``, then the ``fallback_solvers`` in order, each on its own compiled copy of the
subproblem, status ``optimal`` only (``accept_inaccurate`` also takes ``optimal_inaccurate``);
the solver used and the failures before it are logged and kept in the history. When every
solver fails, ``RuntimeError`` names the iteration and each solver's status.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import cvxpy as cp
import numpy as np

from convex.solve import (
    SolvePathError,
    SolveReport,
    StatusPolicy,
    check_solvers,
    solve_path,
    solver_options,
)
from planner.model import LinearModel, Model
from planner.scvx_rules import StopReason, accept_step, certified
from planner.scvx_settings import SCvxSettings
from planner.stage_cost import RICCATI, StageCost

log = logging.getLogger(__name__)

ConvexCost = Callable[[cp.Expression, cp.Expression], tuple[cp.Expression, list[cp.Constraint]]]
"""``J0`` as a convex (DPP) cvxpy expression of ``X: [T+1, n]`` and ``U: [T, m]``, with the
auxiliary constraints its epigraph form needs (often none)."""

CostValue = Callable[[np.ndarray, np.ndarray], float]
"""``J0`` evaluated on arrays ``X: [T+1, n]``, ``U: [T, m]`` (must agree with the expression)."""


@dataclass(frozen=True)
class Solution:
    """A subproblem's solution in scaled variables: ``Xh: [T+1, n]``, ``Uh: [T, m]``,
    ``V: [T, n_v]``, ``S: [T+1, q]`` (``None`` without node constraints) and its objective
    ``value``, with the :class:`~convex.solve.SolveReport` of the solver that produced it."""

    Xh: np.ndarray
    Uh: np.ndarray
    V: np.ndarray
    S: np.ndarray | None
    value: float
    report: SolveReport


@dataclass(frozen=True)
class NativeProblem:
    """What ``RICCATI`` takes besides the reference (:func:`planner.riccati.solve`), scaled:
    ``A: [n, n]``, ``B: [n, m]``, the stage cost ``Q: [n, n]``, ``q: [n]``, ``R: [m, m]``, the
    epigraph's presence and weight, the cones ``(node, e, top, M, m0)`` and the cost's constant."""

    A: np.ndarray
    B: np.ndarray
    Q: np.ndarray
    q: np.ndarray
    R: np.ndarray
    has_mu: bool
    c_mu: float
    cones: tuple[np.ndarray, ...]
    constant: float


@dataclass(frozen=True)
class NodeConstraint:
    """A nonconvex inequality ``g(x_t) <= 0`` imposed at every node ``t = 0..T``.

    Attributes
    ----------
    g : ``X: [..., n]`` -> ``[..., q]``.
    jac : ``X: [..., n]`` -> ``dg/dx: [..., q, n]``.
    q : number of scalar constraints per node.
    name : used in logs and error messages.
    columns : the state indices ``g`` depends on (``None``: all); only these columns of the
        Jacobian become subproblem parameters.
    tighten : optional ``(X: [T+1, n], U: [T, m]) -> [T+1, q]`` non-negative margin added to
        ``g`` (``g + tighten <= 0`` is imposed), evaluated at the reference and held fixed in
        the subproblem, e.g. a conservative inter-sample margin.
    tighten_free : optional margin of the same form added to ``tighten`` but recomputed at
        every reference without the ratchet (it may shrink), for a margin that should follow
        the plan both ways, e.g. the chance margin of :mod:`planner.margin`.
    concave : ``g`` is concave, so its linearization at ANY point over-estimates it and the
        subproblem stays conservative wherever it is linearized; SCvx may then linearize it at
        an extrapolated point (``SCvxSettings.extrapolate``).
    """

    g: Callable[[np.ndarray], np.ndarray]
    jac: Callable[[np.ndarray], np.ndarray]
    q: int
    name: str
    columns: tuple[int, ...] | None = None
    tighten: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None
    tighten_free: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None
    concave: bool = False


def free_start(con: NodeConstraint) -> NodeConstraint:
    """``con`` imposed at nodes ``1..T`` only: node 0 is ``x_init``, a datum, not a decision (a
    replan from an estimate that may lie within the constraint's margin, where the row of node 0
    would keep a slack the subproblem cannot remove). Its row becomes ``-1`` with a zero Jacobian
    and no margin; the node axis is the first axis of ``X: [T+1, n]``."""

    def first_free(values: np.ndarray, fill: float) -> np.ndarray:
        out = np.array(values, dtype=float)
        out[0] = fill
        return out

    def wrap(fn: Callable[[np.ndarray, np.ndarray], np.ndarray] | None):
        return None if fn is None else (lambda X, U: first_free(fn(X, U), 0.0))

    return dataclasses.replace(
        con,
        g=lambda X: first_free(con.g(X), -1.0),
        jac=lambda X: first_free(con.jac(X), 0.0),
        tighten=wrap(con.tighten),
        tighten_free=wrap(con.tighten_free),
        name=f"{con.name} (from node 1)",
    )


@dataclass
class SCvxResult:
    """Outcome of :meth:`SCvx.solve`.

    Attributes
    ----------
    X : ``[T+1, n]`` states of the last accepted iterate (the subproblem solution).
    U : ``[T, m]`` inputs of the last accepted iterate.
    V : ``[T, n_v]`` its virtual control; ``S``: ``[T+1, q]`` its slack.
    converged, stop : whether the stopping rule was met, and why the loop ended
        (:class:`~planner.scvx_rules.StopReason`); ``reason`` says it in words.
    step_tail, cost_tail : the stopping rule's estimates of the remaining change (scaled
        variables) and merit decrease at the returned iterate (``inf``: not estimable).
    iterations : subproblems solved (accepted and rejected).
    max_virtual_control : ``max |E v|`` of the returned iterate.
    max_slack : ``max s`` of the returned iterate.
    max_dynamics_defect : ``max |x_{t+1} - f(x_t, u_t)|`` of the returned ``X, U``.
    max_violation : ``max(g(x_t), 0)`` over all nodes of the returned ``X``.
    cost : ``J0`` of the returned iterate.
    compile_seconds, solve_seconds, seconds : subproblem compilation (once), time inside the
        solvers (their own reported solve time, summed) and the wall time of :meth:`solve`.
    history : one dict per iteration (see :meth:`SCvx.solve`).
    """

    X: np.ndarray
    U: np.ndarray
    V: np.ndarray
    S: np.ndarray
    converged: bool
    reason: str
    stop: StopReason
    step_tail: float
    cost_tail: float
    iterations: int
    max_virtual_control: float
    max_slack: float
    max_dynamics_defect: float
    max_violation: float
    cost: float
    compile_seconds: float
    solve_seconds: float
    seconds: float
    history: list[dict[str, Any]] = field(default_factory=list)


def solver_options_for(settings: SCvxSettings, solver: str) -> dict[str, Any]:
    """The options of ``solver`` on the SCvx path: the settings' iteration cap, and Clarabel's
    equilibration switch, its presolve off with warm starts (Clarabel updates its data in place
    only without presolve: 122 vs 164 ms per rendezvous subproblem in the same run)
    (:func:`convex.solve.solver_options` holds the one option table)."""
    extra: dict[str, Any] = {}
    if solver == "CLARABEL":
        extra = {"equilibrate_enable": settings.equilibrate}
        if settings.warm_start:
            extra["presolve_enable"] = False
    return solver_options(solver, max_iter=settings.solver_max_iterations, **extra)


def _cvxpy_names(names: Sequence[str]) -> tuple[str, ...]:
    """``names`` without the structured solver ``RICCATI`` (not a cvxpy solver)."""
    return tuple(name for name in names if name != RICCATI)


def linearize_dynamics(
    model: Model, Xbar: np.ndarray, Ubar: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``A: [T, n, n]``, ``B: [T, n, m]`` and offset ``c: [T, n]`` of the affine model.

    ``x_{t+1} ~= A_t x_t + B_t u_t + c_t`` around ``Xbar: [T+1, n]``, ``Ubar: [T, m]``.
    """
    A, B = model.jac_f(Xbar[:-1], Ubar)
    c = (
        model.f(Xbar[:-1], Ubar)
        - np.einsum("tij,tj->ti", A, Xbar[:-1])
        - np.einsum("tij,tj->ti", B, Ubar)
    )
    return np.asarray(A), np.asarray(B), c


def dynamics_defect(model: Model, X: np.ndarray, U: np.ndarray) -> np.ndarray:
    """``x_{t+1} - f(x_t, u_t)``: ``[T, n]`` for ``X: [T+1, n]``, ``U: [T, m]``."""
    return X[1:] - model.f(X[:-1], U)


class SCvx:
    """The SCvx solver with its subproblem compiled once.

    Parameters
    ----------
    model : dynamics ``f`` and its Jacobians.
    T : number of steps (``T+1`` nodes).
    cost : ``J0`` as a cvxpy expression of ``(X, U)`` (convex, parameter-free or DPP).
    cost_value : ``J0`` on arrays (used in the merit; must agree with ``cost``).
    constraints : nonconvex node constraints ``g(x_t) <= 0``.
    settings : :class:`SCvxSettings`.
    E : ``[n, n_v]`` virtual-control matrix of full row rank (default identity; for a
        :class:`~planner.model.LinearModel` the default is no virtual control at all: its
        subproblem dynamics are exact, so any inputs give consistent states).
    x_scale : ``[n]`` positive state scaling of the subproblem variables (default ones).
    u_scale : ``[m]`` positive input scaling (default ones).
    stage_cost : ``J0`` written stage-wise (:class:`planner.stage_cost.StageCost`, read at the
        start of every :meth:`solve`, so it may follow a parameter such as ``lambda_obs``): it
        lets the solver ``"RICCATI"`` (:mod:`planner.riccati_ipm`) take the subproblem of a
        linear model without virtual control; without it that solver is skipped on the path.

    Attributes
    ----------
    compile_seconds : time to build the subproblem and compile it for the first cvxpy solver
        (with ``RICCATI`` on the path nothing is compiled here: a fallback compiles its copy
        when first needed, counted in that iteration's ``cvxpy_seconds``).
    is_qp : the subproblem is a QP (quadratic objective, linear constraints).
    """

    def __init__(
        self,
        model: Model,
        T: int,
        cost: ConvexCost,
        cost_value: CostValue,
        constraints: Sequence[NodeConstraint] = (),
        settings: SCvxSettings | None = None,
        E: np.ndarray | None = None,
        x_scale: np.ndarray | None = None,
        u_scale: np.ndarray | None = None,
        stage_cost: Callable[[], StageCost] | None = None,
    ) -> None:
        self.model = model
        self.T = int(T)
        self.settings = settings or SCvxSettings()
        st = self.settings
        qp = () if st.qp_solver is None else (st.qp_solver,)
        for key, names in (
            ("solver", (st.solver,)),
            ("fallback_solvers", st.fallback_solvers),
            ("qp_solver", qp),
        ):
            if names:
                check_solvers(names, key, also=(RICCATI,))
        self.cost_value = cost_value
        self.constraints = tuple(constraints)
        n, m = model.n, model.m
        # A linear model's subproblem dynamics are exact and always satisfiable (X follows
        # from U), so it needs no virtual control unless the caller asks for one with E.
        self._virtual = E is not None or not isinstance(model, LinearModel)
        self.E = np.eye(n) if E is None else np.asarray(E, dtype=float)
        if self.E.ndim != 2 or self.E.shape[0] != n or np.linalg.matrix_rank(self.E) < n:
            raise ValueError(f"E must be [n={n}, n_v] with full row rank, got shape {self.E.shape}")
        self.x_scale = np.ones(n) if x_scale is None else np.asarray(x_scale, dtype=float)
        self.u_scale = np.ones(m) if u_scale is None else np.asarray(u_scale, dtype=float)
        for name, scale, size in (("x_scale", self.x_scale, n), ("u_scale", self.u_scale, m)):
            if scale.shape != (size,) or not np.all(np.isfinite(scale) & (scale > 0)):
                raise ValueError(f"{name} must be {size} positive finite numbers")
        start = time.perf_counter()
        self._build(cost)
        self.is_qp = cp.Problem(self._objective, self._constraints).is_qp()
        names = self._names()
        # The structured solver takes a linear model's subproblem without virtual control when
        # the cost comes stage-wise; wherever it is on the path, it is tried first.
        self._stage_cost = stage_cost if not self._virtual else None
        self._native = RICCATI in names and self._stage_cost is not None
        self._path = [
            (name, solver_options_for(self.settings, name)) for name in _cvxpy_names(names)
        ]
        self._problems: dict[str, cp.Problem] = {}
        self._set_reference(np.zeros((self.T + 1, n)), np.zeros((self.T, m)), np.zeros(n), 1.0)
        if not (self._path or self._native):
            raise ValueError(
                f"solver: {RICCATI} takes only a linear model's subproblem with a stage-wise "
                "cost (SCvx's stage_cost) and no virtual control; add a cvxpy solver to the path"
            )
        # With RICCATI, the cvxpy solvers compile on the first fallback, if one is needed.
        if self._path and not self._native:
            first = self._path[0][0]
            try:
                self._problem(first)
            except cp.error.SolverError as exc:  # the fallbacks get their turn in each iteration
                log.warning("SCvx: %s cannot take the subproblem (%s)", first, exc)
        self.compile_seconds = time.perf_counter() - start

    # ------------------------------------------------------------------ subproblem
    def _build(self, cost: ConvexCost) -> None:
        """Variables, parameters, objective and constraints of eq:svxsat2 (vectorized, scaled)."""
        T, n, m, nv = self.T, self.model.n, self.model.m, self.E.shape[1]
        q = sum(c.q for c in self.constraints)
        self.Xh = cp.Variable((T + 1, n), name="X_scaled")
        self.Uh = cp.Variable((T, m), name="U_scaled")
        self.V = cp.Variable((T, nv), name="V") if self._virtual else None
        self.X = cp.multiply(self.Xh, np.broadcast_to(self.x_scale, (T + 1, n)))
        self.U = cp.multiply(self.Uh, np.broadcast_to(self.u_scale, (T, m)))
        self.x_init = cp.Parameter(n, name="x_init_scaled")
        self.Ubar = cp.Parameter((T, m), name="Ubar_scaled")
        self.Delta = cp.Parameter(nonneg=True, name="Delta")
        if isinstance(self.model, LinearModel):
            # LTI: the linearization is the model itself (c_t = 0), compiled in as constants.
            # This also keeps the parameter count low, and cvxpy's compile time grows with
            # (number of variables) x (number of parameter entries).
            Ah, Bh = self._scaled_AB(self.model.A, self.model.B)
            self.A_cols, self.B_cols, self.c = [], [], None
            dynamics = self.Xh[:-1] @ Ah.T + self.Uh @ Bh.T
        else:
            self.c = cp.Parameter((T, n), name="c")
            # Column j of the scaled A_t (B_t) for all t: xh_{t+1} = sum_j A[:, :, j] xh_t[j] + ...
            self.A_cols = [cp.Parameter((T, n), name=f"A{j}") for j in range(n)]
            self.B_cols = [cp.Parameter((T, n), name=f"B{j}") for j in range(m)]
            ones = np.ones((1, n))
            Ax = sum(
                cp.multiply(Aj, self.Xh[:-1, j : j + 1] @ ones) for j, Aj in enumerate(self.A_cols)
            )
            Bu = sum(
                cp.multiply(Bj, self.Uh[:, j : j + 1] @ ones) for j, Bj in enumerate(self.B_cols)
            )
            dynamics = Ax + Bu + self.c
        Ev = self.V @ self.E.T if self._virtual else np.zeros((T, n))  # scaled state units
        cons = [
            self.Xh[0] == self.x_init,
            self.Xh[1:] == dynamics + Ev,
            self.Uh - self.Ubar <= self.Delta,
            self.Ubar - self.Uh <= self.Delta,
        ]
        penalty = cp.sum(cp.abs(Ev)) if self._virtual else 0.0  # 1-norm of defect / x_scale
        if q:
            self.S = cp.Variable((T + 1, q), nonneg=True, name="S")
            self.G_cols = {j: cp.Parameter((T + 1, q), name=f"G{j}") for j in self._g_columns()}
            self.g_offset = cp.Parameter((T + 1, q), name="g_offset")
            qones = np.ones((1, q))
            Gx = sum(
                cp.multiply(Gj, self.Xh[:, j : j + 1] @ qones) for j, Gj in self.G_cols.items()
            )
            cons.append(Gx + self.g_offset <= self.S)
            penalty = penalty + cp.sum(self.S)
        else:
            self.S = None
        J0, aux = cost(self.X, self.U)
        self._objective = cp.Minimize(J0 + self.settings.penalty * penalty)
        self._constraints = cons + list(aux)

    def _g_columns(self) -> list[int]:
        """State columns that any node constraint depends on."""
        cols: set[int] = set()
        for con in self.constraints:
            cols.update(range(self.model.n) if con.columns is None else con.columns)
        return sorted(cols)

    def _scaled_AB(self, A: np.ndarray, B: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``D_x^-1 A D_x`` and ``D_x^-1 B D_u`` (batched over leading axes)."""
        xs, us = self.x_scale, self.u_scale
        return A * (xs[None, :] / xs[:, None]), B * (us[None, :] / xs[:, None])

    def _problem(self, solver: str) -> cp.Problem:
        """The subproblem compiled for ``solver`` (built and compiled on first use)."""
        if solver not in self._problems:
            problem = cp.Problem(self._objective, self._constraints)
            if not problem.is_dpp():
                raise ValueError("SCvx subproblem is not DPP (the cost must be parameter-affine)")
            # Compiles and caches the DPP parameter map (the cache key includes the options).
            problem.get_problem_data(solver, solver_opts=solver_options_for(self.settings, solver))
            self._problems[solver] = problem
        return self._problems[solver]

    def _set_reference(
        self,
        Xbar: np.ndarray,
        Ubar: np.ndarray,
        x_init: np.ndarray,
        Delta: float,
        margin: np.ndarray | None = None,
        X_lin: np.ndarray | None = None,
    ) -> None:
        """Write the (scaled) linearization around ``(Xbar, Ubar)`` into the parameters, the
        constraints tightened by ``margin: [T+1, q]`` (default: none); the concave ones are
        linearized at ``X_lin`` instead where it is given."""
        margin = 0.0 if margin is None else margin
        xs, us = self.x_scale, self.u_scale
        if self.c is not None:  # time-varying linearization (LTI models have it built in)
            A, B, c = linearize_dynamics(self.model, Xbar, Ubar)
            A, B = self._scaled_AB(A, B)
            for j, Aj in enumerate(self.A_cols):
                Aj.value = A[:, :, j]
            for j, Bj in enumerate(self.B_cols):
                Bj.value = B[:, :, j]
            self.c.value = c / xs
            self._linear = (A, B, c / xs)
        else:
            A, B = self._scaled_AB(self.model.A, self.model.B)
            self._linear = (A[None], B[None], np.zeros((1, self.model.n)))
        self.Ubar.value = Ubar / us
        self.x_init.value = x_init / xs
        self.Delta.value = Delta
        if self.S is not None:
            at = [
                X_lin if (X_lin is not None and con.concave) else Xbar for con in self.constraints
            ]
            jacs = [con.jac(Xc) for con, Xc in zip(self.constraints, at, strict=True)]
            gbar = np.concatenate(
                [
                    con.g(Xc) - np.einsum("tqj,tj->tq", J, Xc)
                    for con, Xc, J in zip(self.constraints, at, jacs, strict=True)
                ],
                axis=1,
            )
            G = np.concatenate(jacs, axis=1)  # [T+1, q, n]
            self.g_offset.value = gbar + margin
            for j, Gj in self.G_cols.items():
                Gj.value = G[:, :, j] * xs[j]

    def _node_rows(self) -> np.ndarray:
        """The scaled node-row Jacobians ``[T+1, q, n]`` as the parameters hold them (the one
        source for both solver paths; columns without a parameter are zero)."""
        G = np.zeros((self.T + 1, self.S.shape[1], self.model.n))
        for j, Gj in self.G_cols.items():
            G[:, :, j] = Gj.value
        return G

    def _residual(self, sol: Solution) -> float:
        """``lambda3`` times the solver's own residual in the subproblem's dynamics and
        constraint rows (scaled units): the round-off of the solution, which the ratio test
        allows for (on 150 nodes it is ~1e-9 per row, and ~1e-4 of merit after ``lambda3``)."""
        Xh, Uh, Ev = sol.Xh, sol.Uh, sol.V @ self.E.T
        A, B, c = self._linear
        pred = np.einsum("tij,tj->ti", A, Xh[:-1]) + np.einsum("tij,tj->ti", B, Uh) + c + Ev
        total = float(np.abs(Xh[1:] - pred).sum() + np.abs(Xh[0] - self.x_init.value).sum())
        if self.S is not None:
            lin = np.einsum("tqj,tj->tq", self._node_rows(), Xh) + self.g_offset.value
            total += float(np.maximum(lin - sol.S, 0.0).sum())
        return self.settings.penalty * total

    def _g(self, X: np.ndarray) -> np.ndarray:
        """All node constraints stacked: ``[T+1, q]`` (``q = 0`` without constraints)."""
        if not self.constraints:
            return np.zeros((X.shape[0], 0))
        return np.concatenate([con.g(X) for con in self.constraints], axis=1)

    def margins(self, X: np.ndarray, U: np.ndarray, free: bool = False) -> np.ndarray:
        """The constraints' ``tighten`` (``free``: ``tighten_free``) margins at ``(X, U)``,
        stacked: ``[T+1, q]``."""
        fns = [con.tighten_free if free else con.tighten for con in self.constraints]
        parts = [
            np.zeros((X.shape[0], con.q)) if fn is None else fn(X, U)
            for con, fn in zip(self.constraints, fns, strict=True)
        ]
        return np.concatenate(parts, axis=1) if parts else np.zeros((X.shape[0], 0))

    # ------------------------------------------------------------------ merit
    def merit(self, X: np.ndarray, U: np.ndarray, margin: np.ndarray | float = 0.0) -> float:
        """Nonlinear merit ``phi``: cost plus exact penalties on the scaled defects and the
        violations of ``g + margin <= 0`` (``margin: [T+1, q]``, held at the reference's)."""
        defect = dynamics_defect(self.model, X, U) / self.x_scale
        value = self.cost_value(X, U) + self.settings.penalty * float(np.abs(defect).sum())
        violation = np.maximum(self._g(X) + margin, 0.0)
        return value + self.settings.penalty * float(violation.sum())

    def _names(self) -> tuple[str, ...]:
        """The solver path: ``qp_solver`` when the subproblem is a QP, the primary solver, then
        the fallbacks (each once). ``RICCATI``, where it is on the path and takes the
        subproblem, is tried before the cvxpy solvers."""
        st = self.settings
        first = (st.qp_solver,) if (self.is_qp and st.qp_solver is not None) else ()
        return tuple(dict.fromkeys((*first, st.solver, *st.fallback_solvers)))

    def _solve_subproblem(self, iteration: int, native: NativeProblem | None) -> Solution:
        """Solve with ``RICCATI`` when it takes the subproblem (``native`` given), else or when it
        fails on the one cvxpy solver path (:func:`convex.solve.solve_path`), each solver on its
        own compiled copy; a fallback is logged as a warning.

        Raises
        ------
        RuntimeError
            When no solver ends with a status the settings accept (names every status).
        """
        what = f"SCvx iteration {iteration}: subproblem"
        failed: dict[str, str] = {}
        if native is not None:
            sol, status = self._solve_native(native)
            if sol is not None:
                return sol
            failed[RICCATI] = status
        if not self._path:
            raise SolvePathError(what, failed)
        try:
            report = solve_path(
                self._problem,
                self._path,
                StatusPolicy.INACCURATE
                if self.settings.accept_inaccurate
                else StatusPolicy.OPTIMAL,
                what,
                warm_start=self.settings.warm_start,
            )
        except SolvePathError as exc:
            raise SolvePathError(what, {**failed, **exc.statuses}) from None
        report = dataclasses.replace(
            report, failures=(*(f"{k}: {v}" for k, v in failed.items()), *report.failures)
        )
        if report.failures:
            log.warning(
                "SCvx iteration %d: %s; used %s",
                iteration,
                "; ".join(report.failures),
                report.solver,
            )
        S = np.array(self.S.value, dtype=float) if self.S is not None else None
        return Solution(
            np.array(self.Xh.value, dtype=float),
            np.array(self.Uh.value, dtype=float),
            self._Vvalue(),
            S,
            float(report.problem.value),
            report,
        )

    def _cones(self, cost: StageCost) -> tuple[np.ndarray, ...]:
        """The second-order cones of ``cost`` in :func:`planner.riccati_ipm.solve`'s form (scaled
        states): the epigraph rows ``||M x_t + m0|| <= mu - reach_t`` and the ``norm_bound``
        rows ``||P x_t|| <= radius``, at every node."""
        T1, xs = self.T + 1, self.x_scale
        parts = []
        if cost.M is not None:
            parts.append((np.ones(T1), -np.asarray(cost.reach, float), cost.M * xs, cost.m0))
        if cost.norm_bound is not None:
            P, radius = cost.norm_bound
            parts.append((np.zeros(T1), np.full(T1, float(radius)), P * xs, np.zeros(len(P))))
        if not parts:
            return (np.zeros(0, np.int64), np.zeros(0), np.zeros(0), np.zeros((0, 1, 1)),
                    np.zeros((0, 1)))  # fmt: skip
        k = max(p[2].shape[0] for p in parts)  # shorter rows padded with zeros
        M = np.zeros((len(parts), k, self.model.n))
        m0 = np.zeros((len(parts), k))
        for i, (_, _, Mi, m0i) in enumerate(parts):
            M[i, : len(Mi)], m0[i, : len(Mi)] = Mi, m0i
        node = np.tile(np.arange(T1), len(parts))
        e = np.concatenate([p[0] for p in parts])
        top = np.concatenate([p[1] for p in parts])
        return node, e, top, np.repeat(M, T1, axis=0), np.repeat(m0, T1, axis=0)

    def native_problem(self, cost: StageCost) -> NativeProblem:
        """``cost`` and the dynamics in ``RICCATI``'s scaled form, fixed for a whole solve."""
        xs, us = self.x_scale, self.u_scale
        A, B = self._scaled_AB(self.model.A, self.model.B)
        return NativeProblem(
            A=A,
            B=B,
            Q=cost.Q * np.outer(xs, xs),
            q=cost.q * xs,
            R=cost.R * np.outer(us, us),
            has_mu=cost.M is not None,
            c_mu=float(cost.c_mu),
            cones=self._cones(cost),
            constant=float(cost.constant),
        )

    def _solve_native(self, native: NativeProblem) -> tuple[Solution | None, str]:
        """The subproblem by :func:`planner.riccati.solve` at the current reference:
        ``(solution, "")``, or ``(None, status)`` when it does not converge."""
        from planner import riccati  # the kernel: imported where the solver is used

        n, T = self.model.n, self.T
        Ubar, Delta = self.Ubar.value, float(self.Delta.value)
        if self.S is not None:  # the rows from the parameters (what the cvxpy path solves)
            G, g = self._node_rows(), np.array(self.g_offset.value)
        else:
            G, g = np.zeros((T + 1, 0, n)), np.zeros((T + 1, 0))
        start = time.perf_counter()
        Xh, Uh, S, _, value, status, iterations = riccati.solve(
            native.A,
            native.B,
            np.array(self.x_init.value),
            native.Q,
            native.q,
            native.R,
            Ubar - Delta,
            Ubar + Delta,
            float(self.settings.penalty),
            G,
            g,
            native.has_mu,
            native.c_mu,
            native.cones,
            riccati.TOL,
            self.settings.solver_max_iterations or riccati.MAX_ITER,
        )
        seconds = time.perf_counter() - start
        if status != riccati.OPTIMAL:
            return None, riccati.STATUS[status]
        report = SolveReport(cp.OPTIMAL, RICCATI, 0.0, seconds, int(iterations))
        V = np.zeros((T, self.E.shape[1]))
        return Solution(
            Xh, Uh, V, S if self.S is not None else None, value + native.constant, report
        ), ""

    # ------------------------------------------------------------------ loop
    def solve(self, x_init: np.ndarray, X: np.ndarray, U: np.ndarray) -> SCvxResult:
        """Run SCvx from the reference ``X: [T+1, n]``, ``U: [T, m]`` with ``x_0 = x_init``.

        The initial reference need not be dynamically feasible (its defects are what the
        virtual control absorbs at first). Each ``history`` entry holds ``iteration``,
        ``trust_region`` (the ``Delta`` used), ``cost`` (``J0`` of the candidate), ``merit``
        (``phi`` of the candidate), ``predicted`` (``L``), ``rho``, ``accepted``,
        ``virtual_control`` (``max |E v|``, state units), ``slack`` (``max s``), ``violation``
        (the true ``max(g, 0)`` of the candidate), ``step`` (largest scaled change),
        ``step_tail`` and ``cost_tail`` (the stopping rule's estimates, ``null`` when not
        estimable), ``solver``, ``solver_failures`` (the solvers tried before it, with their
        statuses), ``solver_iterations``, ``solve_seconds`` (the solver call),
        ``cvxpy_seconds`` (applying parameters and unpacking), ``seconds`` (the whole
        iteration) and ``overhead_seconds`` (``seconds`` minus ``solve_seconds``:
        cvxpy, linearization, merit and bookkeeping in Python).

        Raises
        ------
        RuntimeError
            When no solver solves a subproblem (the message names the iteration and statuses).
        """
        st = self.settings
        start = time.perf_counter()
        native = self.native_problem(self._stage_cost()) if self._native else None
        x_init = np.asarray(x_init, dtype=float)
        Xbar, Ubar = np.array(X, dtype=float), np.array(U, dtype=float)
        Xbar[0] = x_init
        # The reference as an iterate: the virtual control and slack that make it consistent.
        V0 = (dynamics_defect(self.model, Xbar, Ubar) / self.x_scale) @ np.linalg.pinv(self.E).T
        # The margins at the reference, recomputed only when a step is accepted (a rejected
        # step keeps the reference, and the margin can be a covariance recursion).
        tight, free_margin = self.margins(Xbar, Ubar), self.margins(Xbar, Ubar, free=True)
        S0 = np.maximum(self._g(Xbar) + tight + free_margin, 0.0)
        best = (Xbar, Ubar, V0, S0)
        ratchet = np.zeros_like(S0)
        run: list[np.ndarray] = []  # the references of the current run of plain steps
        Delta = st.trust_region
        history: list[dict[str, Any]] = []
        steps: list[float] = []
        decreases: list[float] = []
        step_tail = cost_tail = math.inf
        stop = StopReason.ITERATION_CAP
        reason = f"iteration cap ({st.max_iterations}) reached"
        for k in range(st.max_iterations):
            t_iter = time.perf_counter()
            # The margins follow the reference but never shrink (a ratchet: the margin is a
            # function of the inputs, and a free one can make the iterates cycle); both merits
            # of the ratio test use the same margin. The free margins follow the reference.
            if k and history[-1]["accepted"]:
                tight, free_margin = self.margins(Xbar, Ubar), self.margins(Xbar, Ubar, free=True)
            ratchet = np.maximum(ratchet, tight)
            margin = ratchet + free_margin
            phi_ref = self.merit(Xbar, Ubar, margin)
            X_lin = self._extrapolated(run)
            self._set_reference(Xbar, Ubar, x_init, Delta, margin, X_lin)
            sol = self._solve_subproblem(k, native)
            report = sol.report
            Xn, Un = sol.Xh * self.x_scale, sol.Uh * self.u_scale
            Vn = sol.V
            Sn = np.maximum(sol.S, 0.0) if sol.S is not None else S0
            phi_new = self.merit(Xn, Un, margin)
            predicted = sol.value
            actual, expected = phi_ref - phi_new, phi_ref - predicted
            # Decreases are compared beyond the solution's round-off eta (both within it: the
            # reference is already stationary and the step is taken, rho = 1).
            eta = self._residual(sol) + 1e-12 * max(1.0, abs(phi_ref))
            rho = (actual + eta) / (expected + eta) if expected + eta > 0 else 1.0
            v_scaled = float(np.abs(Vn @ self.E.T).max())
            s_max = float(Sn.max()) if Sn.size else 0.0
            if X_lin is None:
                accepted, Delta_next = accept_step(rho, Delta, st)
            else:  # an extrapolated linearization: taken if it does not raise the merit
                accepted, Delta_next = actual >= -eta, Delta
            step = self._step(Xn - Xbar, Un - Ubar)
            entry: dict[str, Any] = {
                "iteration": k,
                "trust_region": Delta,
                "cost": float(self.cost_value(Xn, Un)),
                "merit": phi_new,
                "predicted": predicted,
                "rho": rho,
                "accepted": bool(accepted),
                "extrapolated": X_lin is not None,
                "virtual_control": float(np.abs((Vn @ self.E.T) * self.x_scale).max()),
                "slack": s_max,
                "violation": self._violation(Xn),
                "step": step,
                "solver": report.solver,
                "solver_failures": list(report.failures),
                "solver_iterations": report.iterations,
                "solve_seconds": report.solve_seconds,
                "cvxpy_seconds": report.compile_seconds,
            }
            done = False
            if accepted:
                # A plain step extends the run (kept to the last extrapolate_window + 1
                # references, all _extrapolated reads); an extrapolated one starts a new run.
                window = st.extrapolate_window + 1
                run = [*(run or [Xbar]), Xn][-window:] if X_lin is None else [Xn]
                Xbar, Ubar = Xn, Un
                best = (Xn, Un, Vn, Sn)
                steps.append(step)
                decreases.append(actual)
                feasible = v_scaled <= st.tol_feasibility and s_max <= st.tol_feasibility
                done, step_tail, cost_tail = certified(steps, decreases, phi_new, feasible, st)
            else:
                run = []
            entry["step_tail"] = step_tail if math.isfinite(step_tail) else None
            entry["cost_tail"] = cost_tail if math.isfinite(cost_tail) else None
            Delta = Delta_next
            entry["seconds"] = time.perf_counter() - t_iter
            entry["overhead_seconds"] = entry["seconds"] - report.solve_seconds
            history.append(entry)
            log.debug("SCvx %s", entry)
            if done:
                stop, reason = StopReason.CONVERGED, str(StopReason.CONVERGED)
                break
            if Delta < st.trust_region_min:
                stop = StopReason.TRUST_REGION_MIN
                reason = f"trust region fell below {st.trust_region_min:g} at iteration {k}"
                break
        Xb, Ub, Vb, Sb = best
        return SCvxResult(
            X=Xb,
            U=Ub,
            V=Vb,
            S=Sb,
            converged=stop is StopReason.CONVERGED,
            reason=reason,
            stop=stop,
            step_tail=step_tail,
            cost_tail=cost_tail,
            iterations=len(history),
            max_virtual_control=float(np.abs((Vb @ self.E.T) * self.x_scale).max()),
            max_slack=float(Sb.max()) if Sb.size else 0.0,
            max_dynamics_defect=float(np.abs(dynamics_defect(self.model, Xb, Ub)).max()),
            max_violation=self._violation(Xb),
            cost=float(self.cost_value(Xb, Ub)),
            compile_seconds=self.compile_seconds,
            solve_seconds=float(sum(h["solve_seconds"] for h in history)),
            seconds=time.perf_counter() - start,
            history=history,
        )

    def _extrapolated(self, run: list[np.ndarray]) -> np.ndarray | None:
        """Where to linearize the concave constraints: the minimal-polynomial (Anderson)
        extrapolation of the last plain steps, or ``None`` (at the reference).

        Nodes resting on a concave constraint (the keep-out sphere) slide along it: the plain
        iteration ``x_{i+1} = S(x_i)`` (linearize at ``x_i``, solve) converges linearly, at a
        rate near 1 where the objective is flat along the sphere (0.98 on the default
        ``lambda_obs = 3`` plan), with several modes. With ``w = extrapolate_window`` and the
        last ``w + 1`` plain references ``x_0..x_w`` (the columns the constraints' Jacobians
        use, scaled), residuals ``f_i = x_{i+1} - x_i`` and ``gamma`` the least-squares solution
        of ``[f_{i+1} - f_i] gamma = f_{w-1}``, the estimate of the limit is ``x_w - [x_{i+2} -
        x_{i+1}] gamma`` (Anderson type II, exact for a linear map with at most ``w - 1``
        modes). It is used when it moves at most ``extrapolate_max`` times the last step; the
        other columns stay at the reference (the linearization does not depend on them).
        """
        st = self.settings
        w = st.extrapolate_window
        if not (st.extrapolate and len(run) > w and self.G_cols):
            return None
        if not any(con.concave for con in self.constraints):
            return None
        cols = sorted(self.G_cols)
        P = np.stack([(x / self.x_scale)[:, cols].ravel() for x in run[-(w + 1) :]])
        F = np.diff(P, axis=0)  # [w, N]
        gamma = np.linalg.lstsq(np.diff(F, axis=0).T, F[-1], rcond=1e-12)[0]
        z = P[-1] - F[1:].T @ gamma
        if np.abs(z - P[-1]).max() > st.extrapolate_max * np.abs(F[-1]).max():
            return None
        out = run[-1] / self.x_scale
        out[:, cols] = z.reshape(out.shape[0], len(cols))
        return out * self.x_scale

    def _Vvalue(self) -> np.ndarray:
        """The subproblem's virtual control ``[T, n_v]`` (zeros without one)."""
        if self.V is None:
            return np.zeros((self.T, self.E.shape[1]))
        return np.array(self.V.value, dtype=float)

    def _step(self, dX: np.ndarray, dU: np.ndarray) -> float:
        """Largest change of a scaled variable: ``max(|dX| / x_scale, |dU| / u_scale)``."""
        return float(max(np.abs(dX / self.x_scale).max(), np.abs(dU / self.u_scale).max()))

    def _violation(self, X: np.ndarray) -> float:
        """``max(g(x_t), 0)`` over nodes and constraints (0 without constraints)."""
        return float(np.maximum(self._g(X), 0.0).max()) if self.constraints else 0.0
