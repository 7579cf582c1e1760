"""The Dubins double-integrator car (ap:dubin) as a discrete-time model.

Problem and notation. State ``x = [px, py, theta, vx, vy, omega]: [6]``, input
``u = [u1, u2]: [2]`` (forward thrust, turning torque), output ``y = [px, py]``. Continuous time::

    dpx = vx, dpy = vy, dtheta = omega, dvx = u1 cos(theta), dvy = u1 sin(theta), domega = u2

Over one step ``dt`` with constant ``u`` the heading is ``theta + omega s + u2 s^2 / 2``; the
appendix's discretization expands ``cos``/``sin`` of the heading to first order in its
increment, which gives the map implemented by :meth:`DubinsCar.f` (``c = cos theta``,
``s = sin theta``)::

    a = omega dt^2/2 + u2 dt^3/6,          b = omega dt^3/6 + u2 dt^4/24
    vx+ = vx + u1 (dt c - a s),             vy+ = vy + u1 (dt s + a c)
    px+ = px + dt vx + u1 (dt^2/2 c - b s), py+ = py + dt vy + u1 (dt^2/2 s + b c)
    theta+ = theta + dt omega + dt^2/2 u2,  omega+ = omega + dt u2

Its Jacobians (:meth:`DubinsCar.jac_f`, analytic, checked against finite differences in the
tests) reduce to the appendix's ``A(x, u)``, ``B(x, u)`` when the heading increment terms ``a``,
``b`` are dropped from the products. Erratum: the appendix prints ``d theta+ / d u2 = dt^2/6``;
with ``theta(s) = theta + omega s + u2 s^2/2`` it is ``dt^2/2``.
"""

from __future__ import annotations

import numpy as np

from planner.model import Model


class DubinsCar(Model):
    """Dubins double-integrator car, ``n = 6``, ``m = 2``, ``p = 2``.

    Parameters
    ----------
    dt : time step in seconds (``> 0``).
    """

    n, m, p = 6, 2, 2

    def __init__(self, dt: float) -> None:
        if not (np.isfinite(dt) and dt > 0):
            raise ValueError(f"time step must be positive and finite, got {dt}")
        self.dt = float(dt)
        self.C = np.hstack([np.eye(2), np.zeros((2, 4))])

    def _terms(self, X: np.ndarray, U: np.ndarray):
        dt = self.dt
        th, om = X[..., 2], X[..., 5]
        u1, u2 = U[..., 0], U[..., 1]
        c, s = np.cos(th), np.sin(th)
        a = om * dt**2 / 2 + u2 * dt**3 / 6
        b = om * dt**3 / 6 + u2 * dt**4 / 24
        return c, s, a, b, u1, u2

    def f(self, X: np.ndarray, U: np.ndarray) -> np.ndarray:
        X = np.asarray(X, dtype=float)
        U = np.asarray(U, dtype=float)
        dt = self.dt
        c, s, a, b, u1, u2 = self._terms(X, U)
        px, py, th, vx, vy, om = np.moveaxis(X, -1, 0)
        return np.stack(
            [
                px + dt * vx + u1 * (dt**2 / 2 * c - b * s),
                py + dt * vy + u1 * (dt**2 / 2 * s + b * c),
                th + dt * om + dt**2 / 2 * u2,
                vx + u1 * (dt * c - a * s),
                vy + u1 * (dt * s + a * c),
                om + dt * u2,
            ],
            axis=-1,
        )

    def h(self, X: np.ndarray) -> np.ndarray:
        return np.asarray(X, dtype=float)[..., :2]

    def jac_f(self, X: np.ndarray, U: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        X = np.asarray(X, dtype=float)
        U = np.asarray(U, dtype=float)
        dt = self.dt
        c, s, a, b, u1, u2 = self._terms(X, U)
        batch = np.broadcast_shapes(X.shape[:-1], U.shape[:-1])
        A = np.broadcast_to(np.eye(6), batch + (6, 6)).copy()
        A[..., 0, 3] = A[..., 1, 4] = A[..., 2, 5] = dt
        A[..., 0, 2] = u1 * (-(dt**2) / 2 * s - b * c)
        A[..., 1, 2] = u1 * (dt**2 / 2 * c - b * s)
        A[..., 0, 5] = -u1 * s * dt**3 / 6
        A[..., 1, 5] = u1 * c * dt**3 / 6
        A[..., 3, 2] = u1 * (-dt * s - a * c)
        A[..., 4, 2] = u1 * (dt * c - a * s)
        A[..., 3, 5] = -u1 * s * dt**2 / 2
        A[..., 4, 5] = u1 * c * dt**2 / 2
        B = np.zeros(batch + (6, 2))
        B[..., 0, 0] = dt**2 / 2 * c - b * s
        B[..., 1, 0] = dt**2 / 2 * s + b * c
        B[..., 3, 0] = dt * c - a * s
        B[..., 4, 0] = dt * s + a * c
        B[..., 0, 1] = -u1 * s * dt**4 / 24
        B[..., 1, 1] = u1 * c * dt**4 / 24
        B[..., 2, 1] = dt**2 / 2
        B[..., 3, 1] = -u1 * s * dt**3 / 6
        B[..., 4, 1] = u1 * c * dt**3 / 6
        B[..., 5, 1] = dt
        return A, B

    def jac_h(self, X: np.ndarray) -> np.ndarray:
        return np.broadcast_to(self.C, np.shape(X)[:-1] + self.C.shape)
