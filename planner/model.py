"""Discrete-time models for planning: dynamics, output map and their Jacobians.

Problem and notation (sec:model of the paper)::

    x_{t+1} = f(x_t, u_t),      y_t = h(x_t),      t = 0, ..., T-1

with state ``x: [n]``, input ``u: [m]`` and output ``y: [p]``. Along a trajectory the
linearization (eq:linx, eq:liny) is ``A_t = df/dx(x_t, u_t)``, ``B_t = df/du(x_t, u_t)``,
``C_t = dh/dx(x_t)``.

Every function here works on stacked arrays: a leading batch axis (usually time) is allowed on
all inputs, e.g. ``X: [T, n]``, ``U: [T, m]`` give ``A: [T, n, n]``, ``B: [T, n, m]``. Models
give analytic Jacobians where they have them; :func:`fd_jacobian` provides central finite
differences for the rest and for checking the analytic ones.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable

import numpy as np

FD_STEP = 1e-6
"""Default relative step of :func:`fd_jacobian`."""


def fd_jacobian(fun: Callable[[np.ndarray], np.ndarray], Z: np.ndarray, step: float = FD_STEP):
    """Central-difference Jacobian of a batched function.

    Parameters
    ----------
    fun
        Maps ``Z: [..., k]`` to ``[..., r]`` (batched over the leading axes).
    Z
        Points, ``[..., k]``.
    step
        Relative step; the absolute step per coordinate is ``step * max(1, |z_i|)``.

    Returns
    -------
    J : ``[..., r, k]``, ``J[..., i, j] = d fun_i / d z_j``.
    """
    Z = np.asarray(Z, dtype=float)
    k = Z.shape[-1]
    H = step * np.maximum(1.0, np.abs(Z))  # [..., k]
    E = np.eye(k)  # [k, k]
    # Perturbed points: [k, ..., k] (one perturbation direction per leading slice).
    dZ = E.reshape((k,) + (1,) * (Z.ndim - 1) + (k,)) * H[None]
    F_plus = fun(Z[None] + dZ)
    F_minus = fun(Z[None] - dZ)
    D = (F_plus - F_minus) / (2.0 * np.moveaxis(H, -1, 0)[..., None])  # [k, ..., r]
    return np.moveaxis(D, 0, -1)


class Model(ABC):
    """A discrete-time model ``x_{t+1} = f(x_t, u_t)``, ``y_t = h(x_t)``.

    Attributes
    ----------
    n, m, p : int
        State, input and output dimensions.
    dt : float
        Time step in seconds.
    """

    n: int
    m: int
    p: int
    dt: float

    @abstractmethod
    def f(self, X: np.ndarray, U: np.ndarray) -> np.ndarray:
        """Next state. ``X: [..., n]``, ``U: [..., m]`` -> ``[..., n]``."""

    @abstractmethod
    def h(self, X: np.ndarray) -> np.ndarray:
        """Output. ``X: [..., n]`` -> ``[..., p]``."""

    def jac_f(self, X: np.ndarray, U: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``A = df/dx: [..., n, n]`` and ``B = df/du: [..., n, m]`` (finite differences)."""
        X = np.asarray(X, dtype=float)
        U = np.asarray(U, dtype=float)
        Z = np.concatenate([X, U], axis=-1)
        J = fd_jacobian(lambda Z_: self.f(Z_[..., : self.n], Z_[..., self.n :]), Z)
        return J[..., : self.n], J[..., self.n :]

    def jac_h(self, X: np.ndarray) -> np.ndarray:
        """``C = dh/dx: [..., p, n]`` (finite differences)."""
        return fd_jacobian(self.h, np.asarray(X, dtype=float))

    def rollout(self, x0: np.ndarray, U: np.ndarray) -> np.ndarray:
        """Propagate ``x0`` under the inputs.

        Parameters
        ----------
        x0 : ``[..., n]`` initial state(s) (a batch of initial states is allowed).
        U : ``[T, m]`` or ``[T, ..., m]`` inputs.

        Returns
        -------
        X : ``[T+1, ..., n]``.
        """
        x = np.asarray(x0, dtype=float)
        U = np.asarray(U, dtype=float)
        X = np.empty((U.shape[0] + 1,) + x.shape)
        X[0] = x
        for t in range(U.shape[0]):
            X[t + 1] = self.f(X[t], np.broadcast_to(U[t], x.shape[:-1] + (self.m,)))
        return X


class LinearModel(Model):
    """Linear time-invariant model ``x_{t+1} = A x_t + B u_t``, ``y_t = C x_t``.

    Parameters
    ----------
    A : ``[n, n]``
    B : ``[n, m]``
    C : ``[p, n]``
    dt : time step in seconds.
    """

    def __init__(self, A: np.ndarray, B: np.ndarray, C: np.ndarray, dt: float) -> None:
        self.A = np.asarray(A, dtype=float)
        self.B = np.asarray(B, dtype=float)
        self.C = np.asarray(C, dtype=float)
        self.n, self.m = self.B.shape
        self.p = self.C.shape[0]
        self.dt = float(dt)

    def f(self, X: np.ndarray, U: np.ndarray) -> np.ndarray:
        return np.asarray(X) @ self.A.T + np.asarray(U) @ self.B.T

    def h(self, X: np.ndarray) -> np.ndarray:
        return np.asarray(X) @ self.C.T

    def jac_f(self, X: np.ndarray, U: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        batch = np.broadcast_shapes(np.shape(X)[:-1], np.shape(U)[:-1])
        return (
            np.broadcast_to(self.A, batch + self.A.shape),
            np.broadcast_to(self.B, batch + self.B.shape),
        )

    def jac_h(self, X: np.ndarray) -> np.ndarray:
        return np.broadcast_to(self.C, np.shape(X)[:-1] + self.C.shape)
