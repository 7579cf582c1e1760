"""Ellipsoidal output sets, their size ``Lambda``, set distances and separability (sec:model).

Problem and notation::

    Y_x = E(h(x), Q(x)) = {y : (y - h(x))' Q(x)^-1 (y - h(x)) <= 1}       (Eq:def_ellipse, Eq:ellipse)
    Lambda(Y_x) = sup_{y in Y_x} ||y - h(x)|| = sqrt(lambda_max(Q(x)))       (Eq:maxellipse)

with output centres ``y: [..., p]`` and shape matrices ``Q: [..., p, p]`` (symmetric positive
definite). Erratum (paper-notes section 6): the paper writes ``lambda_max(Q)`` in Eq:maxellipse;
the largest distance from the centre is its square root, which is what :func:`Lambda` returns.

Set distance (def:setdist) ``d_s(A, B) = inf {||v - w|| : v in A, w in B}``. Every ellipsoid lies
in the ball of radius ``Lambda`` around its centre, so (Eq:dist4)::

    d_s(E1, E2) >= max(||y1 - y2|| - Lambda_1 - Lambda_2, 0),

with equality when both sets are balls. Erratum: Eq:setdistlb prints ``|Lambda_1 - Lambda_2|``;
that is not a lower bound (two equal balls that overlap would get a positive distance), while
Eq:dist4, from which it is derived, gives the sum used here. The sets are *separable*
(eq:separable) when ``||y1 - y2|| >= Lambda_1 + Lambda_2``.
"""

from __future__ import annotations

import numpy as np


def Lambda(Q: np.ndarray) -> np.ndarray:
    """Size of ellipsoids ``E(y, Q)``: the largest semi-axis ``sqrt(lambda_max(Q))`` (Eq:maxellipse).

    Parameters
    ----------
    Q : ``[..., p, p]`` symmetric positive semidefinite shape matrices.

    Returns
    -------
    ``[...]`` sizes.

    Raises
    ------
    ValueError
        If a ``Q`` is not symmetric or has a negative eigenvalue.
    """
    Q = np.asarray(Q, dtype=float)
    if not np.allclose(Q, np.swapaxes(Q, -1, -2), rtol=1e-9, atol=1e-12):
        raise ValueError("ellipsoid shape matrix Q is not symmetric")
    eig = np.linalg.eigvalsh(Q)
    if np.any(eig[..., 0] < -1e-12 * np.maximum(np.abs(eig[..., -1]), 1e-300)):
        raise ValueError("ellipsoid shape matrix Q is not positive semidefinite")
    return np.sqrt(np.maximum(eig[..., -1], 0.0))


def set_distance_lower_bound(
    y1: np.ndarray, Lambda1: np.ndarray, y2: np.ndarray, Lambda2: np.ndarray
) -> np.ndarray:
    """Lower bound on ``d_s(Y_1, Y_2)`` from the centres and sizes (Eq:dist4 / Eq:setdistlb).

    Parameters
    ----------
    y1, y2 : ``[..., p]`` set centres.
    Lambda1, Lambda2 : ``[...]`` set sizes (largest semi-axes).

    Returns
    -------
    ``[...]`` values ``max(||y1 - y2|| - Lambda1 - Lambda2, 0)``; exact for balls.
    """
    gap = np.linalg.norm(np.asarray(y1) - np.asarray(y2), axis=-1) - Lambda1 - Lambda2
    return np.maximum(gap, 0.0)


def separable(
    y1: np.ndarray, Lambda1: np.ndarray, y2: np.ndarray, Lambda2: np.ndarray
) -> np.ndarray:
    """Separability test ``||y1 - y2|| >= Lambda1 + Lambda2`` (eq:separable). Shapes as above."""
    return np.linalg.norm(np.asarray(y1) - np.asarray(y2), axis=-1) >= Lambda1 + Lambda2


def sample_ellipsoid(rng: np.random.Generator, y: np.ndarray, Q: np.ndarray) -> np.ndarray:
    """Exactly uniform samples from ellipsoids ``E(y, Q)``, one per centre.

    A point uniform in the unit ``p``-ball is the first ``p`` coordinates of a point uniform on
    the unit sphere in ``R^(p+2)`` (normalized Gaussian); it is mapped by ``Q^(1/2)``.

    Parameters
    ----------
    rng : the random generator (one stream; see :func:`unit_ball_from_normals`).
    y : ``[..., p]`` centres.
    Q : ``[..., p, p]`` shape matrices (broadcast against ``y``).

    Returns
    -------
    ``[..., p]`` samples.
    """
    y = np.asarray(y, dtype=float)
    p = y.shape[-1]
    w, V = np.linalg.eigh(np.asarray(Q, dtype=float))
    root = V * np.sqrt(np.maximum(w, 0.0))[..., None, :]  # Q^(1/2) up to rotation
    Z = unit_ball_from_normals(rng.standard_normal(y.shape[:-1] + (p + 2,)))
    return y + np.einsum("...ij,...j->...i", root, Z)


def unit_ball_from_normals(Z: np.ndarray) -> np.ndarray:
    """Map standard normals ``Z: [..., p+2]`` to exactly uniform points in the unit ``p``-ball.

    Each row uses only its own ``p + 2`` numbers, so a block of draws ``[R, T+1, p+2]`` gives
    roll-out ``i`` the same points whatever ``R`` is.
    """
    Z = np.asarray(Z, dtype=float)
    return Z[..., :-2] / np.linalg.norm(Z, axis=-1, keepdims=True)
