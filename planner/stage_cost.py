"""A convex SCvx objective written stage by stage, for the structured subproblem solver.

Problem: the SCvx cost ``J0`` (:mod:`planner.scvx`) of a linear time-invariant task, in the form
the Riccati interior-point method (:mod:`planner.riccati_ipm`) takes::

    J0(X, U) = sum_{t=0}^{T} (1/2 x_t' Q x_t + q' x_t) + sum_{t<T} 1/2 u_t' R u_t
               + c_mu max_t (||M x_t + m0|| + reach_t) + constant

with ``X: [T+1, n]``, ``U: [T, m]``; the max term (an epigraph ``mu`` in the subproblem) is
absent when ``M`` is ``None``. The cost's convex auxiliary constraints that the cvxpy form
carries come along as ``norm_bound``: ``||P x_t|| <= radius`` at every node. Both must equal
the cvxpy form of the same cost, which the tests check on the rendezvous.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

RICCATI = "RICCATI"
"""The name of the structured subproblem solver (:mod:`planner.riccati_ipm`) on an SCvx
solver path."""


@dataclass(frozen=True)
class StageCost:
    """``J0`` of the module docstring (unscaled variables).

    Attributes
    ----------
    Q : ``[n, n]`` PSD; q : ``[n]``; R : ``[m, m]`` PSD.
    constant : the constant term.
    M : ``[k, n]`` or ``None``; m0 : ``[k]``; reach : ``[T+1]``; c_mu : ``>= 0``.
    norm_bound : ``(P: [k, n], radius)`` or ``None``.
    """

    Q: np.ndarray
    q: np.ndarray
    R: np.ndarray
    constant: float = 0.0
    M: np.ndarray | None = None
    m0: np.ndarray | None = None
    reach: np.ndarray | None = None
    c_mu: float = 0.0
    norm_bound: tuple[np.ndarray, float] | None = None

    def value(self, X: np.ndarray, U: np.ndarray) -> float:
        """``J0(X, U)``; ``X: [T+1, n]``, ``U: [T, m]``."""
        out = 0.5 * np.sum(X * (X @ self.Q)) + np.sum(X @ self.q) + 0.5 * np.sum(U * (U @ self.R))
        if self.M is not None:
            norms = np.linalg.norm(X @ self.M.T + self.m0, axis=1) + self.reach
            out += self.c_mu * float(norms.max())
        return float(out + self.constant)
