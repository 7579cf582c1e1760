"""Settings and box bounds of Algorithm 1 (alg:BTR, :mod:`planner.btr`), importable without cvxpy.

They are also the ``[scenario.btr]`` table of ``eatraj plan dubins``, so this module stays
light (numpy and the bound's form names only).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from convex.options import at_least_one, check_fields, open_unit, positive
from planner.forms import BoundForm, LipschitzMethod


@dataclass(frozen=True)
class Bounds:
    """Box bounds (``inf`` where unbounded). ``x_lo, x_hi: [n]``, ``u_lo, u_hi: [m]``."""

    x_lo: np.ndarray
    x_hi: np.ndarray
    u_lo: np.ndarray
    u_hi: np.ndarray


@dataclass(frozen=True)
class BTRSettings:
    """Algorithm 1 settings (alg:BTR).

    Attributes
    ----------
    eps : radius of the initial-state sphere of ``D_O^l``.
    alpha : initial trust region ``Delta^0`` (infinity norm of ``dX``).
    shrink : trust-region factor ``l`` of Algorithm 1 (the paper's learning rate, 0.5), in
        ``(0, 1)``.
    max_iter : cap on subproblem solves.
    step_tol : stop when an accepted step has ``||X^{k+1} - X^k||_F < step_tol``.
    min_trust : stop when ``Delta < min_trust``.
    terminal_tol : a candidate whose roll-out misses ``xbar_T`` by more (2-norm) is discarded;
        this is the linearization-accuracy check of the trust region (Eq:trust).
    w_goal : weight of the goal penalty in the subproblem.
    form, lipschitz : the bound's form and Lipschitz method (:mod:`planner.forms`).
    """

    eps: float = 0.4
    alpha: float = 0.2
    shrink: float = 0.5
    max_iter: int = 60
    step_tol: float = 1e-4
    min_trust: float = 1e-3
    terminal_tol: float = 1e-2
    w_goal: float = 1e3
    form: BoundForm = "stacked"
    lipschitz: LipschitzMethod = "exact"

    def __post_init__(self) -> None:
        positives = ("eps", "alpha", "step_tol", "min_trust", "terminal_tol", "w_goal")
        check_fields(self, positives, positive, "must be > 0")
        check_fields(self, ("shrink",), open_unit, "must lie in (0, 1)")
        check_fields(self, ("max_iter",), at_least_one, "must be at least 1")
