"""Sensor-size models ``Lambda(x)`` and their local Lipschitz bounds (as:eigs, eq:lips2).

Problem and notation. A sensor measures ``y' = h(x) + eps`` with ``eps`` in the output set
``Y_x``, a ball (or an ellipsoid inside the ball) of radius ``Lambda(x)`` around ``h(x)``
(Eq:maxellipse). ``Lambda`` is convex in the state (as:eigs). The observability bound needs,
on a ball ``B_r(xbar)`` of deviations around a node ``xbar``,

* ``M(xbar, r) = max_{x in B_r(xbar)} Lambda(x)`` and the local Lipschitz bound
  ``L(xbar, r) = 2 M(xbar, r) / r`` (eq:lips2, method ``"ball"``). For a nonnegative convex
  ``Lambda`` it satisfies ``|Lambda(x) - Lambda(xbar)| <= L ||x - xbar||`` on the ball (Eq:Lbound):
  by convexity along the segment through ``xbar``, both ``Lambda(x) - Lambda(xbar)`` and
  ``Lambda(xbar) - Lambda(x)`` are at most ``(||x - xbar|| / r) M``, so even ``M / r`` works and
  the paper's factor 2 is conservative.
* the *exact* centre-relative constant ``sup_{0 < ||x - xbar|| <= r} |Lambda(x) - Lambda(xbar)|
  / ||x - xbar||`` (method ``"exact"``), or a closed-form upper bound of it; it is tighter than
  ``2M/r`` and is what the paper-notes recommend when ``Lambda`` is known in closed form.

The maximization over the ball in :meth:`Sensor.max_on_ball` works for any ``Lambda``: a convex
function attains its maximum over a ball on the sphere, so the sphere is sampled in ``n_dirs``
seeded directions (plus the coordinate axes), and the best direction per node is refined by
projected gradient ascent on the sphere (finite-difference gradients). Subclasses with a
closed form override it.

Arrays: states ``X: [..., n]``, radii ``r: [...]`` (broadcast against ``X[..., 0]``); cvxpy
forms take an expression ``X: [T, n]`` and return ``[T]`` expressions; radii there may be a
nonnegative ``cp.Parameter`` ``[T]`` (the products are DPP: parameter times parameter-free).
"""

from __future__ import annotations

from abc import ABC, abstractmethod

import cvxpy as cp
import numpy as np

from envelope.envelope_file import QuadraticEnvelope, validate_envelope
from planner.forms import LipschitzMethod
from planner.model import fd_jacobian


class Sensor(ABC):
    """A state-dependent output-set size ``Lambda(x)`` with numeric and cvxpy forms.

    Attributes
    ----------
    n : state dimension.
    """

    n: int

    @abstractmethod
    def size(self, X: np.ndarray) -> np.ndarray:
        """``Lambda(X)``. ``X: [..., n]`` -> ``[...]``."""

    @abstractmethod
    def size_cvx(self, X: cp.Expression) -> cp.Expression:
        """``Lambda`` as a convex cvxpy expression. ``X: [T, n]`` -> ``[T]``."""

    def params(self) -> dict:
        """JSON-ready parameters of the sensor (for summary.json)."""
        return {"kind": type(self).__name__}

    def max_on_ball(
        self, X: np.ndarray, r: np.ndarray, n_dirs: int = 256, iters: int = 30, seed: int = 0
    ) -> np.ndarray:
        """``M(X, r) = max_{||d|| <= r} Lambda(X + d)`` by numeric maximization (eq:lips2).

        Samples ``n_dirs`` random directions and the ``2n`` signed axes on the sphere
        ``||d|| = r``, keeps the best per node and refines it by ``iters`` steps of projected
        gradient ascent on the sphere (the maximum of a convex function over a ball lies on
        its boundary). The value is a lower estimate of the true maximum, exact up to the
        optimizer's tolerance for smooth ``Lambda``.

        Parameters
        ----------
        X : ``[..., n]`` ball centres.
        r : ``[...]`` radii (``>= 0``).

        Returns
        -------
        ``[...]``.
        """
        X = np.asarray(X, dtype=float)
        r = np.broadcast_to(np.asarray(r, dtype=float), X.shape[:-1])
        rng = np.random.default_rng(seed)
        D = rng.standard_normal((n_dirs, self.n))
        D = np.concatenate([D / np.linalg.norm(D, axis=1, keepdims=True), np.eye(self.n)])
        D = np.concatenate([D, -np.eye(self.n)])  # [n_dirs + 2n, n]
        vals = self.size(X[..., None, :] + r[..., None, None] * D)  # [..., n_dirs + 2n]
        d = D[np.argmax(vals, axis=-1)]  # [..., n]
        best = np.max(vals, axis=-1)
        step = np.full(best.shape, 0.5)
        for _ in range(iters):
            g = fd_jacobian(lambda Z: self.size(Z)[..., None], X + r[..., None] * d)[..., 0, :]
            g_tan = g - np.sum(g * d, axis=-1, keepdims=True) * d
            scale = step[..., None] / np.maximum(np.linalg.norm(g, axis=-1, keepdims=True), 1e-12)
            cand = d + scale * g_tan
            cand /= np.linalg.norm(cand, axis=-1, keepdims=True)
            val = self.size(X + r[..., None] * cand)
            better = val > best
            d = np.where(better[..., None], cand, d)
            best = np.where(better, val, best)
            step = np.where(better, step, 0.5 * step)
        return np.maximum(best, self.size(X))

    def lipschitz_exact(self, X: np.ndarray, r: np.ndarray) -> np.ndarray:
        """Closed-form centre-relative Lipschitz constant on ``B_r(X)``; ``[..., n], [...] -> [...]``."""
        raise ValueError(f"{type(self).__name__} has no closed-form Lipschitz constant")

    def lipschitz(
        self, X: np.ndarray, r: np.ndarray, method: LipschitzMethod = "ball"
    ) -> np.ndarray:
        """Local Lipschitz bound ``L(X, r)`` (eq:lips2). ``X: [..., n]``, ``r: [...] > 0``.

        ``method="ball"``: ``2 M(X, r) / r`` with :meth:`max_on_ball`; ``"exact"``:
        :meth:`lipschitz_exact`.
        """
        r = np.asarray(r, dtype=float)
        if method == "ball":
            return 2.0 * self.max_on_ball(X, r) / r
        if method == "exact":
            return self.lipschitz_exact(X, r)
        raise ValueError(f"unknown Lipschitz method {method!r} (use 'ball' or 'exact')")

    def lipschitz_term(
        self, X: np.ndarray, r: np.ndarray, method: LipschitzMethod = "ball"
    ) -> np.ndarray:
        """``r L(X, r)``, the bound on ``Lambda(x) - Lambda(X)`` over ``B_r(X)`` (eq:dobs2)."""
        r = np.asarray(r, dtype=float)
        safe = np.where(r > 0, r, 1.0)
        return np.where(r > 0, r * self.lipschitz(X, safe, method), 0.0)

    def lipschitz_term_cvx(
        self, X: cp.Expression, r: cp.Expression | np.ndarray, method: LipschitzMethod = "ball"
    ) -> tuple[cp.Expression, list[cp.Constraint]]:
        """``r_t L(x_t, r_t)`` as a convex cvxpy expression ``[T]``; ``r: [T]`` nonnegative.

        Returns the expression and the auxiliary constraints it needs (an epigraph variable
        where a parameter ``r`` multiplies a term that depends on ``X``, which keeps the
        problem DPP); add the constraints to the problem. The expression equals ``r L`` at any
        optimum of a problem that maximizes the surrogate.
        """
        raise ValueError(f"{type(self).__name__} has no cvxpy form of its Lipschitz bound")


class LightSourceSensor(Sensor):
    """``Lambda(x) = K ||C x - y_s|| + r0``: size grows linearly with the distance to a light.

    Parameters
    ----------
    K : growth per unit distance (``>= 0``).
    y_s : ``[p]`` light-source position in output coordinates.
    r0 : state-independent residual size (``>= 0``).
    C : ``[p, n]`` output matrix (``y = C x``).

    Closed forms: ``M(x, r) = K (||C x - y_s|| + sigma_1(C) r) + r0`` (exact when the top
    singular directions of ``C`` span the outputs, e.g. ``C = [I 0]``), and the global
    Lipschitz constant ``K sigma_1(C)`` (exact).
    """

    def __init__(self, K: float, y_s: np.ndarray, r0: float, C: np.ndarray) -> None:
        self.C = np.asarray(C, dtype=float)
        self.y_s = np.asarray(y_s, dtype=float)
        if self.C.ndim != 2 or self.y_s.shape != (self.C.shape[0],):
            raise ValueError(
                f"sensor: C must be [p, n] and y_s [p], got {self.C.shape}, {self.y_s.shape}"
            )
        if not (np.isfinite(K) and K >= 0 and np.isfinite(r0) and r0 >= 0):
            raise ValueError(f"sensor: K and r0 must be finite and >= 0, got K={K}, r0={r0}")
        if not (np.all(np.isfinite(self.C)) and np.all(np.isfinite(self.y_s))):
            raise ValueError("sensor: C and y_s must be finite")
        self.K = float(K)
        self.r0 = float(r0)
        self.n = self.C.shape[1]
        self.sigma1_C = float(np.linalg.norm(self.C, 2))

    def params(self) -> dict:
        return {
            "kind": "light_source",
            "K": self.K,
            "y_s": self.y_s.tolist(),
            "r0": self.r0,
            "C": self.C.tolist(),
        }

    def size(self, X: np.ndarray) -> np.ndarray:
        Y = np.asarray(X, dtype=float) @ self.C.T
        return self.K * np.linalg.norm(Y - self.y_s, axis=-1) + self.r0

    def size_cvx(self, X: cp.Expression) -> cp.Expression:
        return self.K * cp.norm(X @ self.C.T - self.y_s[None, :], 2, axis=1) + self.r0

    def max_on_ball(self, X: np.ndarray, r: np.ndarray, **_: object) -> np.ndarray:
        return self.size(X) + self.K * self.sigma1_C * np.asarray(r, dtype=float)

    def lipschitz_exact(self, X: np.ndarray, r: np.ndarray) -> np.ndarray:
        shape = np.broadcast_shapes(np.shape(X)[:-1], np.shape(r))
        return np.full(shape, self.K * self.sigma1_C)

    def lipschitz_term_cvx(
        self, X: cp.Expression, r: cp.Expression | np.ndarray, method: LipschitzMethod = "ball"
    ) -> tuple[cp.Expression, list[cp.Constraint]]:
        r = cp.Constant(r) if isinstance(r, np.ndarray) else r
        if method == "ball":  # r * 2M/r = 2M
            return 2.0 * (self.size_cvx(X) + self.K * self.sigma1_C * r), []
        if method == "exact":
            return self.K * self.sigma1_C * r, []
        raise ValueError(f"unknown Lipschitz method {method!r} (use 'ball' or 'exact')")


class QuadraticSensor(Sensor):
    """Quadratic envelope ``Lambda(x) = x' Q x + b' x + c`` with ``Q`` PSD (eq:lambdaapprox).

    Parameters
    ----------
    Q : ``[n, n]`` symmetric positive semidefinite.
    b : ``[n]``.
    c : float.

    Closed forms, with ``g(x) = 2 Q x + b`` and ``sigma_1 = lambda_max(Q)``: for ``||d|| <= r``,
    ``Lambda(x + d) - Lambda(x) = g' d + d' Q d`` lies in ``[-||g|| r, ||g|| r + sigma_1 r^2]``, so

    * ``M(x, r) <= Lambda(x) + r ||g(x)|| + sigma_1 r^2`` (tight when ``g`` is a top
      eigenvector; used as ``M`` in the ``"ball"`` method, a valid over-estimate), and
    * ``L_exact(x, r) = ||g(x)|| + sigma_1 r`` is a centre-relative Lipschitz constant on the
      ball (Eq:Lbound). Both are convex in ``x``; with ``r`` a nonnegative parameter the products
      ``r ||g||`` are DPP.

    This is eq:cost2 done with the affine part: ``r_t L_exact = r_t ||2 Q x_t + b|| +
    sigma_1(Q) r_t^2`` replaces the paper's ``sigma_1(Q) s2 eps + 2 ||x_t|| sqrt(s2 eps)``, whose
    derivation drops the cross term ``2 x' Q d`` and mixes units.
    """

    def __init__(self, Q: np.ndarray, b: np.ndarray, c: float) -> None:
        env = QuadraticEnvelope(
            Q=np.asarray(Q, dtype=float), b=np.asarray(b, dtype=float), c=float(c)
        )
        validate_envelope(env)
        self.Q = 0.5 * (env.Q + env.Q.T)
        self.b = env.b
        self.c = env.c
        self.n = self.b.shape[0]
        w, V = np.linalg.eigh(self.Q)
        self.sigma1_Q = float(max(w[-1], 0.0))
        self.F = V * np.sqrt(np.maximum(w, 0.0))  # Q = F F'

    @classmethod
    def from_envelope(cls, env: QuadraticEnvelope) -> QuadraticSensor:
        """The sensor of an envelope file (conventions.md), validated (PSD, finite)."""
        return cls(env.Q, env.b, env.c)

    def params(self) -> dict:
        return {"kind": "quadratic", "Q": self.Q.tolist(), "b": self.b.tolist(), "c": self.c}

    def size(self, X: np.ndarray) -> np.ndarray:
        X = np.asarray(X, dtype=float)
        return np.einsum("...i,ij,...j->...", X, self.Q, X) + X @ self.b + self.c

    def size_cvx(self, X: cp.Expression) -> cp.Expression:
        return cp.sum(cp.square(X @ self.F), axis=1) + X @ self.b + self.c

    def _grad_norm(self, X: np.ndarray) -> np.ndarray:
        return np.linalg.norm(2.0 * np.asarray(X, dtype=float) @ self.Q + self.b, axis=-1)

    def max_on_ball(self, X: np.ndarray, r: np.ndarray, **_: object) -> np.ndarray:
        r = np.asarray(r, dtype=float)
        return self.size(X) + r * self._grad_norm(X) + self.sigma1_Q * r**2

    def lipschitz_exact(self, X: np.ndarray, r: np.ndarray) -> np.ndarray:
        return self._grad_norm(X) + self.sigma1_Q * np.asarray(r, dtype=float)

    def lipschitz_term_cvx(
        self, X: cp.Expression, r: cp.Expression | np.ndarray, method: LipschitzMethod = "ball"
    ) -> tuple[cp.Expression, list[cp.Constraint]]:
        grad = cp.norm(2.0 * X @ self.Q + self.b[None, :], 2, axis=1)
        constraints: list[cp.Constraint] = []
        if isinstance(r, np.ndarray) or not r.parameters():
            r_grad = cp.multiply(r, grad)
            r2 = cp.square(r)
        else:  # parameter * (parameter-dependent norm) is not DPP: epigraph tau >= ||g||
            tau = cp.Variable(X.shape[0], nonneg=True)
            constraints.append(grad <= tau)
            r_grad = cp.multiply(r, tau)
            r2 = cp.square(r)  # parameter-only: DPP
        if method == "ball":
            return 2.0 * (self.size_cvx(X) + r_grad + self.sigma1_Q * r2), constraints
        if method == "exact":
            return r_grad + self.sigma1_Q * r2, constraints
        raise ValueError(f"unknown Lipschitz method {method!r} (use 'ball' or 'exact')")
