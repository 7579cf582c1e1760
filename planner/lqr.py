"""Time-varying LQR that tracks a plan: gains by the backward Riccati recursion.

Problem and notation. A plan ``xbar: [T+1, n]``, ``ubar: [T, m]`` of the linear model
``x_{t+1} = A_t x_t + B_t u_t`` (for the rendezvous the exact-ZOH Clohessy-Wiltshire model of
:mod:`planner.cw`, ``A_t = A``). On the deviations ``dx_t = x_t - xbar_t``, ``du_t = u_t - ubar_t``
the finite-horizon cost ``sum_t (dx_t' Q dx_t + du_t' R du_t) + dx_T' Q_T dx_T`` is minimized by
``du_t = -K_t dx_t`` with (backward from ``P_T = Q_T``)::

    K_t = (R + B_t' P_{t+1} B_t)^-1 B_t' P_{t+1} A_t
    P_t = Q + A_t' P_{t+1} (A_t - B_t K_t)

The controller acts on the estimate ``xhat_t``: ``u_t = ubar_t - K_t (xhat_t - xbar_t)``
(:func:`lqr_control`). The recursion is sequential in ``t`` but each step is one batched solve,
so a stack of models (leading axes ``...``) is handled at once. For a time-invariant pair and a
long horizon ``K_0`` tends to the gain of the discrete algebraic Riccati equation
(:func:`scipy.linalg.solve_discrete_are`), which the tests check.

Weights by Bryson's rule (:func:`bryson_weights`): ``Q = diag(1/dx_max^2)``,
``R = diag(1/du_max^2)``. An input bound ``u_max`` (largest norm of ``u``), where a scenario has
one, saturates the command by scaling it onto the ball (direction kept).
"""

from __future__ import annotations

import numpy as np


def bryson_weights(
    position_m: float, velocity_mps: float, input_mps2: float, n_pos: int = 3
) -> tuple[np.ndarray, np.ndarray]:
    """Bryson weights ``Q: [2 n_pos, 2 n_pos]``, ``R: [n_pos, n_pos]`` from acceptable deviations.

    Parameters
    ----------
    position_m, velocity_mps, input_mps2 : the deviation of each component that costs 1.
    """
    for key, value in (
        ("position_m", position_m),
        ("velocity_mps", velocity_mps),
        ("input_mps2", input_mps2),
    ):
        if not (np.isfinite(value) and value > 0):
            raise ValueError(f"lqr.{key} must be positive and finite, got {value}")
    q = np.r_[np.full(n_pos, position_m**-2.0), np.full(n_pos, velocity_mps**-2.0)]
    return np.diag(q), np.eye(n_pos) * input_mps2**-2.0


def lqr_gains(
    A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, Q_T: np.ndarray, T: int
) -> tuple[np.ndarray, np.ndarray]:
    """Finite-horizon LQR gains by the backward Riccati recursion.

    Parameters
    ----------
    A : ``[..., n, n]`` (time-invariant) or ``[..., T, n, n]``.
    B : ``[..., n, m]`` or ``[..., T, n, m]``.
    Q : ``[n, n]`` stage state weight (PSD); R : ``[m, m]`` input weight (PD);
    Q_T : ``[n, n]`` terminal weight (PSD).
    T : number of steps.

    Returns
    -------
    K : ``[..., T, m, n]`` gains; P : ``[..., T+1, n, n]`` cost-to-go matrices.
    """
    A, B = np.asarray(A, dtype=float), np.asarray(B, dtype=float)
    n, m = B.shape[-2:]
    varying = A.ndim >= 3 and A.shape[-3] == T and B.ndim >= 3 and B.shape[-3] == T
    batch = A.shape[:-3] if varying else A.shape[:-2]
    K = np.empty(batch + (T, m, n))
    P = np.empty(batch + (T + 1, n, n))
    P[..., T, :, :] = Q_T
    for t in range(T - 1, -1, -1):
        At = A[..., t, :, :] if varying else A
        Bt = B[..., t, :, :] if varying else B
        Pn = P[..., t + 1, :, :]
        BtP = np.swapaxes(Bt, -1, -2) @ Pn  # [..., m, n]
        K[..., t, :, :] = np.linalg.solve(R + BtP @ Bt, BtP @ At)
        Pt = Q + np.swapaxes(At, -1, -2) @ Pn @ (At - Bt @ K[..., t, :, :])
        P[..., t, :, :] = 0.5 * (Pt + np.swapaxes(Pt, -1, -2))
    return K, P


def saturate(U: np.ndarray, u_max: float | None) -> np.ndarray:
    """Scale every row of ``U: [..., m]`` whose norm exceeds ``u_max`` onto the ball."""
    if u_max is None:
        return U
    norm = np.linalg.norm(U, axis=-1, keepdims=True)
    return U * np.minimum(1.0, u_max / np.maximum(norm, 1e-300))


def lqr_control(
    ubar: np.ndarray, K: np.ndarray, xhat: np.ndarray, xbar: np.ndarray, u_max: float | None = None
) -> np.ndarray:
    """Tracking command ``u = sat(ubar - K (xhat - xbar))``.

    Parameters
    ----------
    ubar : ``[m]`` planned input; K : ``[m, n]``; xhat : ``[R, n]`` estimates; xbar : ``[n]``.
    u_max : optional bound on ``||u||`` (:func:`saturate`).

    Returns
    -------
    U : ``[R, m]``.
    """
    return saturate(ubar - (xhat - xbar) @ K.T, u_max)
