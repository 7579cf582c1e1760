"""A chance-constrained keep-out: the margin from the predicted closed-loop dispersion.

Problem. A plan ``xbar: [T+1, 6]``, ``ubar: [T, 3]`` is flown in closed loop
(:mod:`planner.closed_loop`: a Kalman filter with the envelope's measurement covariance
``(Lambda^2 / 5) I``, a tracking LQR on the estimate, the disturbances of
:mod:`planner.disturbances`). The true position is ``p_t = pbar_t + dp_t`` with a random
deviation ``dp_t``; the chance constraint is

    P( exists t: ||p_t|| < d ) <= delta.

Deterministic tightening. With the sphere linearized at the nominal (outward unit normal
``n_t = pbar_t / ||pbar_t||``), ``||p_t|| ~ ||pbar_t|| + n_t' dp_t``; with ``dp_t`` Gaussian,
``N(0, Sigma_t)``, ``P(||p_t|| < d) <= delta_t`` holds when

    ||pbar_t|| >= d + m_t,     m_t = Phi^-1(1 - delta_t) sqrt(n_t' Sigma_t n_t)

(:func:`chance_margin`), and by Boole's inequality the per-plan bound holds with
``delta_t = delta / (T + 1)`` (:func:`node_quantile`).

Dispersion (:func:`closed_loop_dispersion`). The deviation ``dx_t = x_t - xbar_t`` and the
filter's posterior error ``e_t = xhat_t - x_t`` evolve linearly (``u_t = ubar_t - K_t (dx_t +
e_t)``, ``x_{t+1} = A x_t + B (u_t + eta_t)``, ``eta_t`` the execution error plus ``w_t``)::

    dx_{t+1} = (A - B K_t) dx_t - B K_t e_t + B eta_t
    e^-_{t+1} = A e_t - B eta_t,      e_t = (I - L_t C) e^-_t + L_t z_t

with ``dx_0 = e0``, ``e^-_0 = -e0``, ``e0 ~ N(0, P0)``, ``cov(eta_t) = Sigma_u(ubar_t) +
sigma_a^2 I``, ``cov(z_t) = r_t I``, ``r_t = max(Lambda(xbar_t), min_Lambda)^2 / 5``, and the
gain ``L_t`` of the filter's own covariance recursion (:mod:`planner.kalman`, whose predicted
covariance is driven by the same ``r_t``). The joint covariance of ``[dx_t, e_t]`` follows
exactly; ``Sigma_t`` is its position block. The LQR gains ``K_t`` are those of
:mod:`planner.lqr` with the :class:`planner.closed_loop.ClosedLoopConfig` weights. The margin
depends on the plan through ``Lambda(xbar_t)`` (a plan that keeps the envelope small is
dispersed less) and through the normals.

Between the nodes (:func:`keepout_margin`), node ``t`` takes the largest standard deviation of
the nodes of its two steps, ``max(s_{t-1}, s_t, s_{t+1})``, so that a step's interior is held by
the larger of its end points' dispersions; SCvx adds the nominal inter-sample margin of
:mod:`planner.keepout`.

Approximations, and when they are conservative:

* Boole over all ``T + 1`` nodes ignores the strong correlation of ``dp_t`` from node to node;
  it is always conservative (often much: the violation events of neighbouring nodes nearly
  coincide).
* Linearizing the sphere at ``pbar_t``: ``||p|| >= n_t' p`` for every ``p``, so ``||p_t|| < d``
  implies ``n_t' dp_t < d - ||pbar_t||``: the linearized event contains the true one, and the
  bound is conservative.
* Gaussian dispersion: the measurement noise is uniform in a ball (lighter tails than a
  Gaussian of the same covariance), the thruster and drag errors are Gaussian; the deviation
  is a sum of many such terms. Not a bound, but the uniform's tails make it conservative.
* Lambda at the nominal instead of the prediction, the execution covariance at ``ubar``
  instead of the command, and no gating: second-order in the deviations.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from scipy.stats import norm

from planner.closed_loop import ClosedLoopConfig
from planner.cw import ClohessyWiltshire
from planner.disturbances import execution_covariance
from planner.kalman import ball_covariance
from planner.lqr import bryson_weights, lqr_gains
from planner.sensors import Sensor


def check_delta(delta: float) -> float:
    """``delta`` as a float in ``(0, 1)``, else ``ValueError`` naming ``keepout_delta``."""
    if isinstance(delta, bool) or not isinstance(delta, int | float) or not 0.0 < delta < 1.0:
        raise ValueError(f"keepout_delta must lie in (0, 1) (a probability), got {delta!r}")
    return float(delta)


def node_quantile(delta: float, nodes: int) -> float:
    """``Phi^-1(1 - delta / nodes)``: the per-node quantile of Boole's allocation."""
    return float(norm.isf(check_delta(delta) / nodes))


def chance_margin(Sigma: np.ndarray, normals: np.ndarray, z: float) -> np.ndarray:
    """``m_t = z sqrt(n_t' Sigma_t n_t)``: ``Sigma: [T+1, 3, 3]``, ``normals: [T+1, 3]`` -> ``[T+1]``."""
    var = np.einsum("ti,tij,tj->t", normals, Sigma, normals)
    return z * np.sqrt(np.maximum(var, 0.0))


def closed_loop_dispersion(
    model: ClohessyWiltshire,
    sensor: Sensor,
    X: np.ndarray,
    U: np.ndarray,
    cfg: ClosedLoopConfig,
) -> np.ndarray:
    """Predicted covariance of the true position about the plan, ``Sigma: [T+1, 3, 3]`` (m^2).

    ``X: [T+1, 6]``, ``U: [T, 3]``; the recursions of the module docstring (Kalman estimator).
    """
    if cfg.estimator != "kalman":
        raise ValueError("keepout_delta needs the Kalman estimator (estimator = 'kalman')")
    T, n = U.shape[0], model.n
    A, B, C = model.A, model.B, model.C
    Q, Rw = bryson_weights(cfg.lqr_position_m, cfg.lqr_velocity_mps, cfg.lqr_input_mps2)
    K, _ = lqr_gains(A, B, Q, Rw, cfg.terminal_weight * Q, T)
    dist = cfg.disturbances
    W_eta = execution_covariance(dist, U) + dist.accel_sigma**2 * np.eye(3)  # [T, 3, 3]
    r = ball_covariance(np.maximum(sensor.size(X), cfg.min_Lambda))  # [T+1]
    P0 = dist.P0_array
    P = P0.copy()  # filter's predicted covariance
    J = np.block([[P0, -P0], [-P0, P0]])  # cov [dx, e^-]
    Id = np.eye(n)
    G = np.vstack([B, -B])
    Sigma = np.empty((T + 1, 3, 3))
    for t in range(T + 1):
        S = C @ P @ C.T + r[t] * np.eye(C.shape[0])
        L = np.linalg.solve(S, C @ P).T  # [n, p]
        IKC = Id - L @ C
        M = np.block([[Id, np.zeros((n, n))], [np.zeros((n, n)), IKC]])
        J = M @ J @ M.T
        J[n:, n:] += r[t] * (L @ L.T)
        P = IKC @ P @ IKC.T + r[t] * (L @ L.T)
        Sigma[t] = J[:3, :3]
        if t == T:
            break
        BK = B @ K[t]
        F = np.block([[A - BK, -BK], [np.zeros((n, n)), A]])
        J = F @ J @ F.T + G @ W_eta[t] @ G.T
        P = A @ P @ A.T + B @ W_eta[t] @ B.T
        J, P = 0.5 * (J + J.T), 0.5 * (P + P.T)
    return Sigma


def keepout_margin(
    model: ClohessyWiltshire,
    sensor: Sensor,
    X: np.ndarray,
    U: np.ndarray,
    cfg: ClosedLoopConfig,
    delta: float,
) -> np.ndarray:
    """Per-node chance margin ``m_t`` (m), ``[T+1]``, with Boole's ``delta / (T + 1)`` and the
    between-node rule of the module docstring (neighbouring nodes' largest deviation)."""
    Sigma = closed_loop_dispersion(model, sensor, X, U, cfg)
    P = X[:, :3]
    normals = P / np.maximum(np.linalg.norm(P, axis=-1, keepdims=True), 1e-300)
    s = chance_margin(Sigma, normals, 1.0)
    s_step = np.maximum(s[:-1], s[1:])  # [T]
    s_node = s.copy()
    s_node[:-1] = np.maximum(s_node[:-1], s_step)
    s_node[1:] = np.maximum(s_node[1:], s_step)
    return node_quantile(delta, X.shape[0]) * s_node


def chance_tightening(
    model: ClohessyWiltshire,
    sensor: Sensor,
    radius: float,
    cfg: ClosedLoopConfig,
    delta: float,
) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
    """``(X, U) -> [T+1, 1]``: :func:`keepout_margin` over ``d`` (the dimensionless margin of
    :func:`planner.keepout.keepout_constraint`)."""
    check_delta(delta)

    def tighten(X: np.ndarray, U: np.ndarray) -> np.ndarray:
        return (keepout_margin(model, sensor, X, U, cfg, delta) / radius)[:, None]

    return tighten
