"""The ``lsq`` envelope fit: constrained least squares with the exact PSD cone (eq:envqp).

Problem, in standardized coordinates (:mod:`envelope.features`), for ``M`` points with feature
rows ``X: [M, p]``, sizes ``L: [M]``, weights ``w: [M] >= 0`` and targets ``lo <= X q <= hi``
(``lo = L + margin``, ``hi = L + max_gap`` or ``+inf``)::

    minimize    sum_i w_i (x_i' q - L_i)^2
    subject to  lo_i <= x_i' q <= hi_i               i = 1..M
                Q >= 0                               (PSD cone, exact)

The objective only depends on the data through the Gram matrix ``G = X' W X: [p, p]`` and
``h = X' W L: [p]``: ``sum w (Xq - L)^2 = ||R q - r||^2 + const`` with ``R' R = G`` and
``R' r = h`` (``R`` from the eigendecomposition of ``G``, so a rank-deficient ``X`` is fine). The
data rows enter only as constraints, which is what constraint generation needs.

The cvxpy problem is built once, with the working set as parameters ``X_ws: [K, p]``,
``lo_ws, hi_ws: [K]`` (DPP; unused rows are ``-1 <= 0 <= 1``, strictly feasible), and re-solved
as points are added; it is rebuilt with twice the capacity ``K`` only when the working set
outgrows it. Coefficients that a declared symmetry forbids (:mod:`envelope.symmetry`) are
fixed at zero by equality constraints.

Solver robustness: the solve goes through the project's one solver path
(:func:`convex.solve.solve_path`): the requested solver, then the next ones of :data:`FALLBACK`
(the conic solvers installed with cvxpy that take the PSD cone); if none reports optimal, the
objective is rescaled (a DPP parameter, ``1 / ||R||_2^2``: the same minimizer) and the path is
tried again, before the fit fails.
"""

from __future__ import annotations

import cvxpy as cp
import numpy as np
import scipy.sparse as sp

from convex.solve import SolvePathError, solve_path, solver_options
from envelope.features import monomial_pairs, n_features

SOLVER_OPTIONS: dict[str, dict[str, float | int]] = {
    "CLARABEL": {"tol_gap_abs": 1e-10, "tol_gap_rel": 1e-10, "tol_feas": 1e-10, "max_iter": 500},
    "SCS": {"eps_abs": 1e-9, "eps_rel": 1e-9, "max_iters": 200_000},
}

FALLBACK: tuple[str, ...] = ("CLARABEL", "SCS")
"""Order in which the solvers are tried after the requested one fails."""


def gram_factor(X: np.ndarray, L: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``R: [p, p]`` and ``r: [p]`` with ``||R q - r||^2 = sum w (X q - L)^2 + const``.

    ``X: [M, p]``, ``L, w: [M]``.
    """
    Xw = X * w[:, None]
    G = X.T @ Xw
    h = Xw.T @ L
    eig, V = np.linalg.eigh(0.5 * (G + G.T))
    keep = eig > eig.max() * 1e-13
    R = np.sqrt(eig[keep])[:, None] * V[:, keep].T
    r = (V[:, keep].T @ h) / np.sqrt(eig[keep])
    return R, r


def vec_to_q_quad(d: int) -> sp.csr_matrix:
    """Sparse ``T: [d (d + 1) / 2, d^2]`` with ``q_quad = T vec(Q)`` (column-major vec)."""
    iu, ju = monomial_pairs(d)
    rows = np.concatenate([np.arange(iu.size), np.arange(iu.size)])
    cols = np.concatenate([iu + d * ju, ju + d * iu])
    vals = np.where(iu == ju, 0.5, 1.0)
    return sp.csr_matrix((np.concatenate([vals, vals]), (rows, cols)), shape=(iu.size, d * d))


class LsqEnvelopeModel:
    """The ``lsq`` problem above; data rows are added with :meth:`add_points`.

    Parameters
    ----------
    d : number of state coordinates.
    R, r : objective factor from :func:`gram_factor` over *all* points of the fit.
    upper : whether the rows have finite upper targets ``hi`` (a gap cap).
    solver : ``"CLARABEL"`` or ``"SCS"``, tried first (then the others of :data:`FALLBACK`).
    capacity : initial number of working-set rows.
    zero : ``[p]`` mask of coefficients fixed at zero (a declared symmetry), or ``None``.

    After :meth:`solve`, ``solver_used`` names the solver that returned the solution and
    ``failures`` lists the attempts that did not.
    """

    name = "lsq"

    def __init__(
        self,
        d: int,
        R: np.ndarray,
        r: np.ndarray,
        upper: bool = False,
        solver: str = "CLARABEL",
        capacity: int = 256,
        zero: np.ndarray | None = None,
    ) -> None:
        if solver not in SOLVER_OPTIONS:
            raise ValueError(f"lsq_solver must be one of {sorted(SOLVER_OPTIONS)}, got {solver!r}")
        self.d, self.p = d, n_features(d)
        self.R, self.r = R, r
        norm = float(np.linalg.norm(R, 2)) if R.size else 0.0
        self._scales = (1.0, 1.0 / norm**2) if norm > 0 and norm != 1.0 else (1.0,)
        self.zero = np.zeros(self.p, dtype=bool) if zero is None else np.asarray(zero, dtype=bool)
        self.solvers = (solver, *[s for s in FALLBACK if s != solver])
        self.solver = solver
        self.solver_used = solver
        self.failures: list[str] = []
        self.upper = upper
        self._X = np.zeros((0, self.p))
        self._lo = np.zeros(0)
        self._hi = np.zeros(0)
        self._build(capacity)

    @property
    def n_points(self) -> int:
        return self._X.shape[0]

    def _build(self, capacity: int) -> None:
        d, p = self.d, self.p
        self.capacity = capacity
        self._X_ws = cp.Parameter((capacity, p), name="X_ws")
        self._lo_ws = cp.Parameter(capacity, name="lo_ws")
        self._hi_ws = cp.Parameter(capacity, name="hi_ws")
        Q = cp.Variable((d, d), PSD=True, name="Q")
        b = cp.Variable(d, name="b")
        c = cp.Variable(1, name="c")
        self._q = cp.hstack([vec_to_q_quad(d) @ cp.vec(Q, order="F"), b, c])
        fit = self._X_ws @ self._q
        constraints = [fit >= self._lo_ws] + ([fit <= self._hi_ws] if self.upper else [])
        if self.zero.any():
            constraints.append(self._q[np.flatnonzero(self.zero)] == 0)
        self._weight = cp.Parameter(nonneg=True, name="objective_scale")
        self._problem = cp.Problem(
            cp.Minimize(self._weight * cp.sum_squares(self.R @ self._q - self.r)), constraints
        )
        if not self._problem.is_dpp():
            raise RuntimeError("lsq envelope problem is not DPP")

    def add_points(self, X: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> None:
        """Add data rows ``lo <= X q <= hi``. ``X: [k, p]``, ``lo, hi: [k]``."""
        self._X = np.vstack([self._X, X])
        self._lo = np.concatenate([self._lo, lo])
        self._hi = np.concatenate([self._hi, hi])
        if self.n_points > self.capacity:
            capacity = self.capacity
            while capacity < self.n_points:
                capacity *= 2
            self._build(capacity)

    def solve(self) -> np.ndarray:
        """Solve with the rows added so far; return ``q: [p]``.

        The solver path (requested solver, then :data:`FALLBACK`) in each objective scaling
        until one reports optimal.

        Raises
        ------
        ValueError
            When a solver reports the rows infeasible (then the full problem is infeasible).
        RuntimeError
            When every solver failed or stopped short of optimal (the message lists them).
        """
        k, K = self.n_points, self.capacity
        X_ws = np.zeros((K, self.p))
        X_ws[:k] = self._X
        self._X_ws.value = X_ws
        # Unused rows read -1 <= 0 q <= 1: strictly feasible (rows 0 <= 0 q have no interior,
        # and interior-point solvers stall on them).
        self._lo_ws.value = np.concatenate([self._lo, -np.ones(K - k)])
        self._hi_ws.value = np.concatenate([np.where(self.upper, self._hi, 1.0), np.ones(K - k)])
        for scale in self._scales:
            self._weight.value = scale
            path = [(name, solver_options(name, **SOLVER_OPTIONS[name])) for name in self.solvers]
            try:
                report = solve_path(self._problem, path, what=f"lsq envelope ({k} points)")
            except SolvePathError as exc:
                if cp.INFEASIBLE in exc.statuses.values():
                    raise ValueError(f"infeasible: {exc}") from exc
                self.failures += [
                    f"{n} (objective x {scale:.3g}): {v}" for n, v in exc.statuses.items()
                ]
                continue
            self.failures += [f"{f} (objective x {scale:.3g})" for f in report.failures]
            self.solver_used = report.solver if scale == 1.0 else f"{report.solver} rescaled"
            return np.asarray(self._q.value, dtype=float)
        tried = len(self._scales) * len(self.solvers)
        raise RuntimeError("every lsq solve failed: " + "; ".join(self.failures[-tried:]))
