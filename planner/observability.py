"""Set-valued degree of observability and its lower bound (sec:Obs_def, sec:Obs_thm).

Problem and notation. Along a trajectory ``X: [T+1, n]``, ``U: [T, m]`` of a model
(:mod:`planner.model`) with linearization ``A_t: [T, n, n]`` (eq:linx) and ``C_t: [T+1, p, n]``
(eq:liny), the transition products are ``Phi_0 = I``, ``Phi_t = A_{t-1} ... A_0``. A sensor
(:mod:`planner.sensors`) gives the output-set size ``Lambda(x)``.

* Degree of observability (Eq:obs_metric): ``D_O = inf_{||x0 - xbar0|| = eps} sum_t
  d_s(Y_xbar_t, Y_x_t)``, the worst tube distance over initial states on the ``eps``-sphere,
  propagated with the *nonlinear* model and the same inputs. :func:`optimized_D_O` estimates it
  by sampling that sphere and, from the best samples, multi-start local minimization over it
  (``starts=0``: sampling alone; both are upper estimates of the infimum, the ground truth any
  lower bound must stay below).
  Output sets are balls of radius ``Lambda``, so ``d_s`` is exact. The certified bound that is
  positive for the rendezvous plans is in :mod:`planner.certificate`.
* Lower bound (Eq:Obs_lb2), with ``r_t = s2(t) eps`` and ``s2(t) = sigma_max(Phi_t)``::

      D_O^l = sum_t max{ s1(t) eps - r_t L(xbar_t, r_t) - 2 Lambda(xbar_t), 0 }   (form "paper")

  Erratum (paper-notes section 6): the paper takes ``s1(t) = sigma_n(C_t Phi_t)`` term by term.
  ``C_t Phi_t`` is ``p x n`` with ``p < n``, so its infimum over the ``eps``-sphere is 0; the
  ``paper`` form uses the smallest of the ``p`` singular values numpy returns (as written), which
  is *not* that infimum and can exceed ``D_O`` (shown in the tests). The valid default keeps the
  infimum over the whole tube: with ``O_T = [C_0 Phi_0; ...; C_T Phi_T]``,
  ``sum_t ||C_t Phi_t dx0|| >= ||O_T dx0|| >= sigma_min(O_T) eps``, hence::

      D_O^l = max{ s1 eps - sum_t (r_t L(xbar_t, r_t) + 2 Lambda(xbar_t)), 0 },
      s1 = sigma_min(O_T)                                                  (form "stacked")

  Both rest on the linearization: the tests check ``D_O^l <= D_O`` for ``eps`` in 0.05..0.4 on
  the Dubins car (initial perturbations up to 0.4 in any state direction, heading in rad) and
  for ``eps`` up to 2 on the (linear) CW model; the stacked bound is conservative (well below the
  sampled ``D_O``), so the linearization error stays inside its margin over that range.
* Concave surrogate (eq:cost1): the bound without the outer ``max``, with ``s1``, ``s2`` frozen
  at the linearization point. ``Lambda`` and ``r L`` are convex in the trajectory (sensors), so
  it is concave; :func:`surrogate_cvx` returns it as a DPP cvxpy expression of the trajectory
  variable. For a quadratic ``Lambda`` with ``method="exact"`` it is eq:cost2 with the affine
  part (see :class:`planner.sensors.QuadraticSensor`).
"""

from __future__ import annotations

from dataclasses import dataclass

import cvxpy as cp
import numpy as np
from scipy.optimize import minimize

from planner.forms import BoundForm, LipschitzMethod
from planner.model import LinearModel, Model
from planner.sensors import Sensor


def transition_products(A: np.ndarray) -> np.ndarray:
    """``Phi_t = A_{t-1} ... A_0`` for ``t = 0..T`` (``Phi_0 = I``), by a parallel prefix scan.

    The scan takes ``ceil(log2(T+1))`` batched matrix products over all ``t`` at once.

    Parameters
    ----------
    A : ``[T, n, n]``.

    Returns
    -------
    Phi : ``[T+1, n, n]``.
    """
    A = np.asarray(A, dtype=float)
    n = A.shape[-1]
    P = np.concatenate([np.eye(n)[None], A], axis=0)
    offset = 1
    while offset < P.shape[0]:
        P = np.concatenate([P[:offset], P[offset:] @ P[:-offset]], axis=0)
        offset *= 2
    return P


@dataclass(frozen=True)
class ObservabilityFactors:
    """``s1`` and ``s2`` of Eq:Obs_lb2 along a trajectory.

    Attributes
    ----------
    s1 : ``[]`` (form ``stacked``: ``sigma_min(O_T)``) or ``[T+1]`` (form ``paper``:
        smallest returned singular value of ``C_t Phi_t``).
    s2 : ``[T+1]``, ``sigma_max(Phi_t)``.
    form : ``"stacked"`` or ``"paper"``.
    """

    s1: np.ndarray
    s2: np.ndarray
    form: BoundForm


def observability_factors(
    A: np.ndarray, C: np.ndarray, form: BoundForm = "stacked"
) -> ObservabilityFactors:
    """``s1``, ``s2`` from the linearization (Eq:Obs_lb2; see the module docstring for forms).

    Parameters
    ----------
    A : ``[T, n, n]`` state Jacobians.
    C : ``[T+1, p, n]`` or ``[p, n]`` output Jacobians.
    form : ``"stacked"`` (valid, default) or ``"paper"`` (as printed).
    """
    Phi = transition_products(A)
    C = np.broadcast_to(np.asarray(C, dtype=float), (Phi.shape[0],) + np.shape(C)[-2:])
    s2 = np.linalg.norm(Phi, ord=2, axis=(1, 2))
    CPhi = C @ Phi  # [T+1, p, n]
    if form == "stacked":
        O_T = CPhi.reshape(-1, Phi.shape[-1])
        s1 = np.linalg.svd(O_T, compute_uv=False)[-1] if O_T.shape[0] >= O_T.shape[1] else 0.0
    elif form == "paper":
        s1 = np.linalg.svd(CPhi, compute_uv=False)[:, -1]
    else:
        raise ValueError(f"unknown bound form {form!r} (use 'stacked' or 'paper')")
    return ObservabilityFactors(s1=np.asarray(s1), s2=s2, form=form)


def linearize(model: Model, X: np.ndarray, U: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``A: [T, n, n]`` and ``C: [T+1, p, n]`` along ``X: [T+1, n]``, ``U: [T, m]``."""
    A, _ = model.jac_f(X[:-1], U)
    return A, model.jac_h(X)


def uncertainty_terms(
    sensor: Sensor, X: np.ndarray, s2: np.ndarray, eps: float, lipschitz: LipschitzMethod
) -> np.ndarray:
    """Per-node uncertainty ``r_t L(x_t, r_t) + 2 Lambda(x_t)``, ``r_t = s2(t) eps``; ``[T+1]``."""
    r = np.asarray(s2) * eps
    return sensor.lipschitz_term(X, r, lipschitz) + 2.0 * sensor.size(X)


def D_lower(
    sensor: Sensor,
    X: np.ndarray,
    A: np.ndarray,
    C: np.ndarray,
    eps: float,
    form: BoundForm = "stacked",
    lipschitz: LipschitzMethod = "ball",
    clip: bool = True,
) -> float:
    """Lower bound ``D_O^l`` on the degree of observability (Eq:Obs_lb2) as a number.

    Parameters
    ----------
    sensor : the output-set size model.
    X : ``[T+1, n]`` trajectory (the nodes ``xbar_t``).
    A, C : linearization along ``X`` (see :func:`linearize`).
    eps : radius of the initial-state sphere (``> 0``).
    form : ``"stacked"`` (valid, default) or ``"paper"``.
    lipschitz : ``"ball"`` (``2M/r``, eq:lips2) or ``"exact"`` (closed form).
    clip : apply the outer ``max{., 0}``; ``False`` gives the surrogate value (eq:cost1).
    """
    if not (np.isfinite(eps) and eps > 0):
        raise ValueError(f"epsilon must be positive and finite, got {eps}")
    fac = observability_factors(A, C, form)
    terms = uncertainty_terms(sensor, X, fac.s2, eps, lipschitz)
    if form == "paper":
        per_node = fac.s1 * eps - terms
        return float(np.sum(np.maximum(per_node, 0.0) if clip else per_node))
    value = float(fac.s1 * eps - np.sum(terms))
    return max(value, 0.0) if clip else value


def surrogate_cvx(
    sensor: Sensor,
    X: cp.Expression,
    s1_eps: cp.Expression | float | np.ndarray,
    r: cp.Expression | np.ndarray,
    lipschitz: LipschitzMethod = "ball",
) -> tuple[cp.Expression, list[cp.Constraint]]:
    """Concave surrogate of ``D_O^l`` (eq:cost1; eq:cost2 for a quadratic sensor) in cvxpy.

    ``sum(s1_eps) - sum_t (r_t L(x_t, r_t) + 2 Lambda(x_t))``, concave in ``X`` and DPP when
    ``s1_eps`` and ``r`` are (nonnegative) ``cp.Parameter``\\ s or constants. Returns the
    expression and auxiliary constraints (epigraph variables, see
    :meth:`planner.sensors.Sensor.lipschitz_term_cvx`) that the problem must include; the
    expression equals the surrogate at any optimum of a problem that maximizes it.

    Parameters
    ----------
    sensor : a sensor with cvxpy forms (:class:`~planner.sensors.LightSourceSensor`,
        :class:`~planner.sensors.QuadraticSensor`).
    X : ``[T+1, n]`` cvxpy expression of the trajectory (e.g. ``Xk + dX``).
    s1_eps : ``s1 * eps``: a scalar for form ``stacked``, ``[T+1]`` for form ``paper``.
    r : ``[T+1]`` radii ``s2(t) * eps`` (``cp.Parameter(nonneg=True)`` or an array ``>= 0``).
    lipschitz : ``"ball"`` or ``"exact"``.
    """
    term, constraints = sensor.lipschitz_term_cvx(X, r, lipschitz)
    return cp.sum(s1_eps) - cp.sum(term + 2.0 * sensor.size_cvx(X)), constraints


def tube_distance(sensor: Sensor, model: Model, X_ref: np.ndarray, X: np.ndarray) -> np.ndarray:
    """Tube distance ``d_Gamma`` (def tube_dist) between ball-valued output tubes.

    Parameters
    ----------
    X_ref : ``[T+1, n]`` reference trajectory.
    X : ``[T+1, ..., n]`` other trajectories.

    Returns
    -------
    ``[...]``: ``sum_t max(||h(x_ref_t) - h(x_t)|| - Lambda_ref_t - Lambda_t, 0)``.
    """
    X_ref = np.asarray(X_ref, dtype=float)
    extra = (1,) * (np.ndim(X) - 2)
    Y_ref = model.h(X_ref).reshape(X_ref.shape[:1] + extra + (-1,))
    L_ref = sensor.size(X_ref).reshape(X_ref.shape[:1] + extra)
    gap = np.linalg.norm(model.h(X) - Y_ref, axis=-1) - L_ref - sensor.size(X)
    return np.sum(np.maximum(gap, 0.0), axis=0)


def _tube_of_directions(
    model: Model, sensor: Sensor, X: np.ndarray, U: np.ndarray, Phi: np.ndarray
):
    """``D: [k, n]`` directions (any length) -> tube distances ``[k]`` at ``X[0] + D``;
    ``Phi: [T+1, n, n]`` the transition products along ``X`` (exact for a linear model)."""
    if isinstance(model, LinearModel):

        def tube(D: np.ndarray) -> np.ndarray:
            return tube_distance(sensor, model, X, X[:, None] + np.einsum("tij,kj->tki", Phi, D))

        return tube
    return lambda D: tube_distance(sensor, model, X, model.rollout(X[0] + D, U))


def optimized_D_O(
    model: Model,
    sensor: Sensor,
    X: np.ndarray,
    U: np.ndarray,
    eps: float,
    n_samples: int = 2000,
    starts: int = 20,
    seed: int = 0,
    extra: np.ndarray | None = None,
    max_evaluations: int = 2000,
) -> tuple[float, np.ndarray]:
    """Degree of observability ``D_O`` (Eq:obs_metric) by sampling plus local minimization.

    ``n_samples`` seeded uniform directions, the ``+-`` right singular vectors of the stacked
    observability matrix ``O_T`` (where the linearized worst case lies) and ``extra`` are
    evaluated; from the ``starts`` best (``0``: the sampled estimate alone), Powell's method
    minimizes the tube distance at ``X[0] + eps z / ||z||`` over ``z``. The result is the
    smallest tube distance found, an upper estimate of the infimum (exact up to the optimizer
    when the best basin was sampled).

    Parameters
    ----------
    X : ``[T+1, n]`` reference (``model.rollout(X[0], U)``); ``U: [T, m]``.
    eps : sphere radius (``> 0``).
    extra : ``[k, n]`` further start directions (e.g. a bound's worst direction), or ``None``.
    max_evaluations : cap on tube evaluations per local minimization.

    Returns
    -------
    ``(D_O, d)``: the value and the initial deviation ``d: [n]`` (``||d|| = eps``) that gives it.
    """
    if not (np.isfinite(eps) and eps > 0):
        raise ValueError(f"epsilon must be positive and finite, got {eps}")
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0]))
    A, C = linearize(model, X, U)
    Phi = transition_products(A)
    V = np.linalg.svd((C @ Phi).reshape(-1, X.shape[1]))[2]
    Z = rng.standard_normal((n_samples, X.shape[1]))
    parts = [Z, V, -V] + ([np.asarray(extra, dtype=float)] if extra is not None else [])
    Z = np.concatenate(parts)
    Z /= np.linalg.norm(Z, axis=1, keepdims=True)
    tube = _tube_of_directions(model, sensor, X, U, Phi)
    values = tube(eps * Z)
    best = int(np.argmin(values))
    value, z_best = float(values[best]), Z[best]

    def objective(z: np.ndarray) -> float:
        return float(tube(eps * (z / np.linalg.norm(z))[None])[0])

    for i in np.argsort(values)[:starts]:
        options = {"xtol": 1e-7, "ftol": 1e-10, "maxfev": max_evaluations}
        res = minimize(objective, Z[i], method="Powell", options=options)
        if res.fun < value:
            value, z_best = float(res.fun), res.x / np.linalg.norm(res.x)
    return value, eps * z_best
