"""Clohessy-Wiltshire relative dynamics in the target's Hill frame (sec:sat, eq. Sat).

State ``x = [p, v]: [6]`` with ``p`` the Ego position relative to the target (x radial,
y along-track, z cross-track), input ``u: [3]`` the Ego's acceleration (m/s^2), output
``y = p``. Continuous time::

    ddx = 3 n^2 x + 2 n dy + ux       (Eq:HCWx)
    ddy = -2 n dx + uy                (Eq:HCWy)
    ddz = -n^2 z + uz                 (Eq:HCWz)

discretized exactly with a zero-order hold on ``u``: ``[[A, B], [0, I]] = expm([[Ac, Bc], [0, 0]] dt)``.
Between the nodes the same formula with ``tau`` in ``(0, dt)`` gives the continuous-time ZOH
trajectory ``x(t_k + tau) = A(tau) x_k + B(tau) u_k`` (:meth:`ClohessyWiltshire.between`).
"""

from __future__ import annotations

import numpy as np
from scipy.linalg import expm

from planner.model import LinearModel

MEAN_MOTION = 0.00113
"""Mean motion ``n`` of the target's orbit in 1/s (the paper's value)."""


def cw_continuous(n: float) -> tuple[np.ndarray, np.ndarray]:
    """Continuous-time CW matrices ``Ac: [6, 6]``, ``Bc: [6, 3]`` for mean motion ``n`` (1/s)."""
    Ac = np.zeros((6, 6))
    Ac[0:3, 3:6] = np.eye(3)
    Ac[3, 0] = 3.0 * n**2
    Ac[3, 4] = 2.0 * n
    Ac[4, 3] = -2.0 * n
    Ac[5, 2] = -(n**2)
    Bc = np.zeros((6, 3))
    Bc[3:6, :] = np.eye(3)
    return Ac, Bc


def zoh(Ac: np.ndarray, Bc: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold discretization. ``Ac: [n, n]``, ``Bc: [n, m]`` -> ``A, B``."""
    n, m = Bc.shape
    M = np.zeros((n + m, n + m))
    M[:n, :n] = Ac
    M[:n, n:] = Bc
    E = expm(M * dt)
    return E[:n, :n], E[:n, n:]


class ClohessyWiltshire(LinearModel):
    """Discrete CW model with exact ZOH, output ``y = p``.

    Parameters
    ----------
    dt : time step in seconds.
    n : mean motion in 1/s (default :data:`MEAN_MOTION`).
    """

    def __init__(self, dt: float, n: float = MEAN_MOTION) -> None:
        if not (np.isfinite(dt) and dt > 0):
            raise ValueError(f"time step must be positive and finite, got {dt}")
        if not (np.isfinite(n) and n > 0):
            raise ValueError(f"mean motion must be positive and finite, got {n}")
        self.mean_motion = float(n)
        self.Ac, self.Bc = cw_continuous(n)
        A, B = zoh(self.Ac, self.Bc, dt)
        C = np.hstack([np.eye(3), np.zeros((3, 3))])
        super().__init__(A, B, C, dt)

    def substeps(self, points: int) -> tuple[np.ndarray, np.ndarray]:
        """``A(tau_j): [points+1, 6, 6]``, ``B(tau_j): [points+1, 6, 3]`` at ``tau_j = j dt / points``
        (computed once per ``points``)."""
        cache = self.__dict__.setdefault("_substeps", {})
        if points not in cache:
            pairs = [zoh(self.Ac, self.Bc, j * self.dt / points) for j in range(points + 1)]
            cache[points] = (np.stack([a for a, _ in pairs]), np.stack([b for _, b in pairs]))
        return cache[points]

    def between(self, X: np.ndarray, U: np.ndarray, points: int) -> np.ndarray:
        """The ZOH trajectory at ``points + 1`` instants per step (both nodes included).

        ``X: [T+1, 6]``, ``U: [T, 3]`` -> ``[T, points+1, 6]``, ``x(t_k + j dt / points)``.
        """
        A, B = self.substeps(points)
        return np.einsum("jab,tb->tja", A, X[:-1]) + np.einsum("jab,tb->tja", B, U)
