"""Quadratic features of the state and the map between the coefficient vector and ``(Q, b, c)``.

The envelope fit (eq:envqp, eq:envlp) writes the quadratic ``Lambda(x) = x' Q x + b' x + c``
as a linear function ``Lambda(x) = q' x'`` of the feature row

    ``x' = [x_1^2, x_1 x_2, ..., x_1 x_d, x_2^2, ..., x_d^2, x_1, ..., x_d, 1]``

(upper-triangle monomials in row-major order, then the linear terms, then 1), so that
``q = [Q_11, 2 Q_12, ..., Q_dd, b_1, ..., b_d, c]``: a cross monomial ``x_i x_j`` (``i < j``)
carries ``Q_ij + Q_ji = 2 Q_ij``. ``p = d (d + 1) / 2 + d + 1`` coefficients, 28 for ``d = 6``.

The solvers work in *standardized* coordinates ``u = (x - mu) / s`` and with the sizes divided
by a scale ``ell`` (:class:`Standardization`), which keeps every column of ``X`` of order one.
The fitted ``(Q_u, b_u, c_u)`` maps back to the physical ``(Q, b, c)`` exactly
(:meth:`Standardization.to_physical`); ``Q = ell S^-1 Q_u S^-1`` is congruent to ``Q_u``, so
``Q`` is PSD exactly when ``Q_u`` is.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def n_features(d: int) -> int:
    """Number of coefficients ``p = d (d + 1) / 2 + d + 1`` of a ``d``-dimensional quadratic."""
    return d * (d + 1) // 2 + d + 1


def monomial_pairs(d: int) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs ``(i, j)``, ``i <= j``, of the quadratic monomials in feature order.

    Returns ``iu, ju: [d (d + 1) / 2]``.
    """
    iu, ju = np.triu_indices(d)
    return iu.astype(np.int64), ju.astype(np.int64)


def quadratic_features(U: np.ndarray) -> np.ndarray:
    """Feature matrix ``X`` of eq:envlp.

    Parameters
    ----------
    U : ``[M, d]`` states (standardized coordinates in the fit).

    Returns
    -------
    X : ``[M, p]`` rows ``[u_i u_j (i <= j), u, 1]``.
    """
    U = np.asarray(U, dtype=float)
    M, d = U.shape
    iu, ju = monomial_pairs(d)
    X = np.empty((M, n_features(d)))
    np.multiply(U[:, iu], U[:, ju], out=X[:, : iu.size])
    X[:, iu.size : iu.size + d] = U
    X[:, -1] = 1.0
    return X


def q_to_quadratic(q: np.ndarray, d: int) -> tuple[np.ndarray, np.ndarray, float]:
    """Split a coefficient vector ``q: [p]`` into ``Q: [d, d]`` (symmetric), ``b: [d]``, ``c``."""
    q = np.asarray(q, dtype=float)
    iu, ju = monomial_pairs(d)
    Q = np.zeros((d, d))
    half = np.where(iu == ju, 1.0, 0.5) * q[: iu.size]
    Q[iu, ju] = half
    Q[ju, iu] = half
    return Q, q[iu.size : iu.size + d].copy(), float(q[-1])


def quadratic_to_q(Q: np.ndarray, b: np.ndarray, c: float) -> np.ndarray:
    """Inverse of :func:`q_to_quadratic`: ``(Q: [d, d], b: [d], c) -> q: [p]``."""
    Q = np.asarray(Q, dtype=float)
    d = Q.shape[0]
    iu, ju = monomial_pairs(d)
    sym = 0.5 * (Q + Q.T)
    quad = np.where(iu == ju, 1.0, 2.0) * sym[iu, ju]
    return np.concatenate([quad, np.asarray(b, dtype=float), [float(c)]])


@dataclass(frozen=True)
class Standardization:
    """Affine change of variables ``u = (x - mu) / s``, sizes divided by ``ell``.

    Attributes
    ----------
    mu, s : ``[d]`` centre and (positive) scale of the selected coordinates.
    ell : positive scale of the sizes ``L``.
    """

    mu: np.ndarray
    s: np.ndarray
    ell: float

    @classmethod
    def from_data(
        cls, Xs: np.ndarray, L: np.ndarray, uncentred: np.ndarray | None = None
    ) -> Standardization:
        """Centre and scale from the data: ``mu`` the mean, ``s`` the standard deviation.

        ``Xs: [M, d]``, ``L: [M]``. Coordinates must vary (``s > 0``); the caller drops
        constant ones first (:func:`varying_coordinates`). ``uncentred: [d]`` marks coordinates
        kept at ``mu = 0`` with ``s`` the root mean square (those a declared mirror flips, so
        that ``u -> -u`` is the mirror in standardized coordinates too).
        """
        mu = Xs.mean(axis=0)
        s = Xs.std(axis=0)
        if uncentred is not None and np.any(uncentred):
            mu = np.where(uncentred, 0.0, mu)
            s = np.where(uncentred, np.sqrt(np.mean(Xs**2, axis=0)), s)
        if np.any(s <= 0):
            raise ValueError("standardization: a selected coordinate is constant in the data")
        ell = float(np.max(np.abs(L))) if np.any(L != 0) else 1.0
        return cls(mu=mu, s=s, ell=ell)

    def apply(self, Xs: np.ndarray) -> np.ndarray:
        """``u = (x - mu) / s``. ``Xs: [M, d] -> [M, d]``."""
        return (Xs - self.mu) / self.s

    def to_physical(self, q_u: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
        """Map the standardized coefficients to the physical ``(Q: [d, d], b: [d], c)``.

        With ``A = S^-1 Q_u S^-1``:
        ``Q = ell A``, ``b = ell (S^-1 b_u - 2 A mu)``, ``c = ell (mu' A mu - b_u' S^-1 mu + c_u)``.
        """
        d = self.mu.shape[0]
        Q_u, b_u, c_u = q_to_quadratic(q_u, d)
        inv_s = 1.0 / self.s
        A = inv_s[:, None] * Q_u * inv_s[None, :]
        Q = self.ell * A
        b = self.ell * (inv_s * b_u - 2.0 * A @ self.mu)
        c = self.ell * (self.mu @ A @ self.mu - b_u @ (inv_s * self.mu) + c_u)
        return 0.5 * (Q + Q.T), b, float(c)


def varying_coordinates(Xs: np.ndarray, rtol: float = 1e-12) -> np.ndarray:
    """Boolean mask ``[d]`` of the columns of ``Xs: [M, d]`` that are not constant."""
    spread = Xs.max(axis=0) - Xs.min(axis=0)
    scale = np.maximum(np.abs(Xs).max(axis=0), 1.0)
    return spread > rtol * scale
