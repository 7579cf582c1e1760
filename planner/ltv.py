"""Vectorized, DPP-compliant linear time-varying dynamics for cvxpy subproblems.

Problem and notation: ``dx_{t+1} = A_t dx_t + B_t du_t`` for ``t = 0..T-1`` with
``A_t: [n, n]``, ``B_t: [n, m]`` held in parameters ``A: [T, n*n]``, ``B: [T, n*m]`` (row-major
flattening of each matrix). cvxpy parameters are at most 2-D, so ``A_t dx_t`` for all ``t`` is
written as ``(A * (dX @ R)) @ S`` with constant 0/1 matrices: ``R: [n, n*n]`` repeats ``dx_t``
once per row of ``A_t`` and ``S: [n*n, n]`` sums each row's products. Parameter times
parameter-free expression keeps it DPP; no Python loop over ``t``.
"""

from __future__ import annotations

import cvxpy as cp
import numpy as np


def _repeat_sum(n: int, k: int) -> tuple[np.ndarray, np.ndarray]:
    """``R: [k, n*k]`` with ``(z @ R)[i*k + j] = z[j]`` and ``S: [n*k, n]`` summing blocks."""
    return np.tile(np.eye(k), (1, n)), np.kron(np.eye(n), np.ones((k, 1)))


def ltv_product(M: cp.Expression, Z: cp.Expression, n: int) -> cp.Expression:
    """Rows ``M_t z_t`` for ``M: [T, n*k]`` (flattened ``[n, k]`` matrices), ``Z: [T, k]`` -> ``[T, n]``."""
    k = Z.shape[1]
    R, S = _repeat_sum(n, k)
    return cp.multiply(M, Z @ R) @ S


def ltv_dynamics(
    A: cp.Expression, B: cp.Expression, dX: cp.Expression, dU: cp.Expression
) -> cp.Constraint:
    """The constraint ``dX[t+1] == A_t dX[t] + B_t dU[t]``; ``dX: [T+1, n]``, ``dU: [T, m]``."""
    n = dX.shape[1]
    return dX[1:] == ltv_product(A, dX[:-1], n) + ltv_product(B, dU, n)


def flatten(M: np.ndarray) -> np.ndarray:
    """``[T, n, k]`` -> ``[T, n*k]`` parameter values (row-major)."""
    M = np.asarray(M, dtype=float)
    return M.reshape(M.shape[0], -1)
