"""Constraint generation (a working-set method) for the envelope fits with many points.

Both envelope problems (:mod:`envelope.fit_lp`, :mod:`envelope.fit_lsq`) have a fixed, small
number of variables (``p = 28`` for ``d = 6``) and one constraint pair ``lo_i <= x_i' q <= hi_i``
per point, and their objectives are summaries over all points (``X' w``, resp. the Gram factor)
that do not need the rows as constraints. So the full problem ``P(all)`` can be solved through
relaxations ``P(W)`` that keep only the rows of a working set ``W``:

1. start with ``W`` = the ``n_init`` points that the unconstrained least-squares fit violates
   most (likely to be active at the optimum);
2. solve ``P(W)`` for ``q_W`` (warm-started for the LP);
3. find the points outside ``W`` that ``q_W`` violates by more than ``tol``; if none, stop;
4. add the ``batch`` most violated ones to ``W`` and go to 2.

Why the result is the full problem's: ``P(W)`` is a relaxation of ``P(all)`` with the same
objective, so ``f(q_W) <= f*``. When step 3 finds nothing, ``q_W`` is feasible for ``P(all)``
(up to ``tol``), hence ``f(q_W) >= f*``: ``q_W`` is optimal. Each round adds at least one point
that is not in ``W``, so the method ends after at most ``M`` rounds; in practice the optimum is
supported by a few dozen points and a handful of rounds suffice. ``tol`` must be no smaller than
the solver's feasibility tolerance (rows already in ``W`` are never re-added).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np


class WorkingSetModel(Protocol):
    """A problem whose data rows can be added incrementally (the lp and lsq models)."""

    name: str

    def add_points(self, X: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> None: ...

    def solve(self) -> np.ndarray: ...


@dataclass(frozen=True)
class SolveReport:
    """How a fit was solved.

    Attributes
    ----------
    q : ``[p]`` optimal coefficients (standardized coordinates).
    method : ``"direct"`` or ``"cg"``.
    iterations : number of solves.
    working_set : indices of the rows the final solve used (all ``M`` for direct).
    """

    q: np.ndarray
    method: str
    iterations: int
    working_set: np.ndarray


def violation(X: np.ndarray, q: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Per-row violation ``max(lo - X q, X q - hi, 0)``. ``X: [M, p]`` -> ``[M]``."""
    fit = X @ q
    return np.maximum(np.maximum(lo - fit, fit - hi), 0.0)


def solve_direct(
    model: WorkingSetModel, X: np.ndarray, lo: np.ndarray, hi: np.ndarray
) -> SolveReport:
    """Solve the full problem in one go: every row is a constraint."""
    model.add_points(X, lo, hi)
    return SolveReport(model.solve(), "direct", 1, np.arange(X.shape[0]))


def initial_working_set(X: np.ndarray, lo: np.ndarray, n_init: int) -> np.ndarray:
    """Indices of the ``n_init`` rows that the unconstrained least-squares fit violates most."""
    M = X.shape[0]
    if n_init >= M:
        return np.arange(M)
    q_ls = np.linalg.lstsq(X.T @ X, X.T @ lo, rcond=None)[0]
    deficit = lo - X @ q_ls
    return np.sort(np.argpartition(-deficit, n_init)[:n_init])


def solve_constraint_generation(
    model: WorkingSetModel,
    X: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    tol: float = 1e-8,
    n_init: int | None = None,
    batch: int | None = None,
    max_iter: int = 500,
) -> SolveReport:
    """Solve the full problem through working-set relaxations (module docstring).

    Parameters
    ----------
    model : a fresh model (no rows added yet).
    X : ``[M, p]`` feature rows; ``lo, hi: [M]`` targets.
    tol : violation below which a row counts as satisfied (standardized units).
    n_init, batch : initial working-set size and rows added per round
        (default ``2 p`` and ``max(2 p, 64)``).
    max_iter : bound on the number of solves.

    Raises
    ------
    RuntimeError
        When rows are still violated after ``max_iter`` solves.
    """
    M, p = X.shape
    n_init = 2 * p if n_init is None else n_init
    batch = max(2 * p, 64) if batch is None else batch
    working = initial_working_set(X, lo, n_init)
    in_ws = np.zeros(M, dtype=bool)
    in_ws[working] = True
    model.add_points(X[working], lo[working], hi[working])
    for iteration in range(1, max_iter + 1):
        q = model.solve()
        v = violation(X, q, lo, hi)
        v[in_ws] = 0.0
        n_viol = int(np.count_nonzero(v > tol))
        if n_viol == 0:
            return SolveReport(q, "cg", iteration, np.flatnonzero(in_ws))
        k = min(batch, n_viol)
        new = np.argpartition(-v, k - 1)[:k]
        in_ws[new] = True
        model.add_points(X[new], lo[new], hi[new])
    raise RuntimeError(
        f"constraint generation ({model.name}): {n_viol} points still violated by up to "
        f"{v.max():.3g} after {max_iter} iterations"
    )
