"""A certified lower bound on the degree of observability (Eq:obs_metric), tighter than Eq:Obs_lb2.

Problem and notation. A plan ``X: [T+1, n]``, ``U: [T, m]`` of a model with a constant output
matrix ``C: [p, n]`` (``y = C x``) and a sensor ``Lambda`` (output sets are balls of radius
``Lambda(x)``). An initial deviation ``d = x_0 - xbar_0``, ``||d|| = eps``, gives the deviations
``e_t = x_t - xbar_t`` (nonlinear model, same inputs) and ``Delta y_t = C e_t``; the linearization
has ``Phi_t`` (:func:`planner.observability.transition_products`) and ``B_t = C Phi_t: [p, n]``.
With ``Lambda_t = Lambda(xbar_t)`` the per-node gap and the degree of observability are::

    gap_t(d) = ||Delta y_t|| - Lambda_t - Lambda(xbar_t + e_t),
    D_O = inf_{||d|| = eps} sum_t max(gap_t(d), 0)                             (Eq:obs_metric)

(``d_s`` of two balls is ``max(centre distance - radii, 0)``). Why Eq:Obs_lb2 is 0 for the
rendezvous: it bounds each node's change of ``Lambda`` by its worst case on the ball of radius
``r_t = sigma_max(Phi_t) eps`` (up to 300 eps for CW's velocity-to-position map) and the
separation by ``sigma_min(O_T) eps``, which loses a factor up to ``sqrt(T+1)`` against the sum of
norms. The bound here is proved in five steps; each holds for every ``d`` on the sphere.

1. Nodes. For any set ``S`` of nodes, ``sum_t max(gap_t, 0) >= sum_{t in S} gap_t`` (each term
   ``max(a, 0)`` is ``>= a`` and ``>= 0``). Hence ``D_O >= inf_d sum_{t in S} gap_t(d)``. This
   replaces eq:aa, whose per-node infimum is 0 when ``p < n`` (paper-notes section 6).
2. Outputs. ``e_t = Phi_t d + w_t``. For a :class:`~planner.model.LinearModel` (CW),
   ``w_t = 0``: ``x_t = xbar_t + Phi_t d`` exactly. For the Dubins car ``||C w_t|| <= rho_t(eps)``
   (:func:`output_remainder_bound`, proved there). So ``||Delta y_t|| >= ||B_t d|| - rho_t``.
3. Sensor. (a) :class:`~planner.sensors.QuadraticSensor` on a linear model:
   ``Lambda(xbar_t + Phi_t d) = Lambda_t + g_t' Phi_t d + d' Phi_t' Q Phi_t d`` exactly
   (``g_t = 2 Q xbar_t + b``), so with ``G_S = sum_S Phi_t' g_t: [n]``,
   ``H_S = sum_S Phi_t' Q Phi_t: [n, n]`` and ``N_S(d) = sum_S ||B_t d||``::

       sum_S gap_t(d) = N_S(d) - G_S' d - d' H_S d - 2 sum_S Lambda_t          (an identity)

   The changes of ``Lambda`` enter with their signs and partly cancel across nodes; no Lipschitz
   constant is needed. (b) Output-Lipschitz sensors, whose ``Lambda`` depends on the state only
   through ``y = C x``, with ``|Lambda(xbar_t + e) - Lambda_t| <= l_t ||C e||`` on the reachable
   outputs (:func:`output_lipschitz`): then ``gap_t >= kappa_t ||Delta y_t|| - 2 Lambda_t`` with
   ``kappa_t = 1 - l_t``, and for ``kappa = min_S kappa_t >= 0``::

       sum_S gap_t >= kappa sum_S ||Delta y_t|| - 2 sum_S Lambda_t
                   >= kappa (N_S(d) - sum_S rho_t) - 2 sum_S Lambda_t
4. Separation. For any ``R_t: [p, n]`` with ``||R_t||_2 <= 1``, ``w = R_t d / ||d||`` is in the
   unit ball, so ``||B_t d|| >= w' B_t d`` (Cauchy-Schwarz) and::

       N_S(d) >= d' K d / ||d||,      K = sym(sum_S B_t' R_t)

   (``d' K d`` only sees the symmetric part). :func:`separation_multipliers` picks the ``R_t``
   by an SDP maximizing ``lambda_min(K)``; its value matched the infimum of ``N_S`` over the unit
   sphere found by multi-start local minimization to 7 digits on the default rendezvous plans
   (61.77, every node of the 150-node horizon), where ``sigma_min(O_T)`` is 6.11. Validity does not rest on the solver: every ``R_t``
   is divided by ``max(1, ||R_t||_2)`` (numpy) before ``K`` is formed.
5. Sphere. (a) ``sum_S gap_t >= d' M d - G_S' d - 2 sum_S Lambda_t`` with
   ``M = K / eps - H_S``. For any ``mu < lambda_min(M)`` and ``||d|| = eps``,
   ``d' M d - G' d = d' (M - mu I) d - G' d + mu eps^2 >= mu eps^2 - G' (M - mu I)^-1 G / 4``
   (the minimum of a strictly convex quadratic); :func:`sphere_quadratic_bound` maximizes this
   concave function of ``mu`` (Lagrangian duality of the trust-region problem: the value is the
   exact minimum over the sphere outside the "hard case", and every ``mu`` is valid).
   (b) ``N_S(d) >= lambda_min(K) eps``, so
   ``sum_S gap_t >= kappa (lambda_min(K) eps - sum_S rho_t) - 2 sum_S Lambda_t``.

The certificate is ``D_cert = max(bound, 0)`` for the best form ((a) and (b) where each
applies) and the best ``S`` found: ``S_0`` is every node;
``S_{j+1}`` is the set of nodes with ``gap_t(d_j) > 0`` at the worst direction ``d_j`` of step 5
(evaluated with the model), re-solving the SDP, ``refine`` times; any ``S`` is valid, the search
only makes the bound larger. Concave surrogate for planning (:class:`CertificateSurrogate`,
linear time-invariant models, output-only quadratic envelope): form (b) over every node, whose
multipliers depend on the dynamics alone, ``Dhat(X) = kappa(X) lambda_min(K) eps - 2 sum_t
Lambda(x_t)`` with ``kappa(X) = 1 - max_t (||g_y(x_t)|| + sigma_1(Q_y) sigma_max(B_t) eps)``:
concave in the trajectory and a valid lower bound on ``D_O`` for every plan with
``kappa(X) >= 0``. (Form (a) is tighter, but its multipliers depend on the trajectory through
``G_S``: frozen at the planner's initial reference they gave -57 on the ``lambda_obs = 0`` plan
at ``eps = 1``, where multipliers solved for that plan give +16.)
"""

from __future__ import annotations

from dataclasses import dataclass

import cvxpy as cp
import numpy as np
from scipy.optimize import minimize_scalar

from convex.solve import StatusPolicy, solve_path
from planner.dubins import DubinsCar
from planner.model import LinearModel, Model
from planner.observability import linearize, transition_products
from planner.sensors import LightSourceSensor, QuadraticSensor, Sensor

SDP_SOLVERS = ("CLARABEL", "SCS")
"""Solver order of the separation SDP (an inaccurate answer only weakens the bound)."""


def separation_multipliers(
    B: np.ndarray,
    H: np.ndarray | None = None,
    G: np.ndarray | None = None,
    eps: float = 1.0,
) -> np.ndarray:
    """Multipliers ``R_t`` of step 4 (``||R_t||_2 <= 1``) chosen by an SDP.

    Without ``H``: ``max lambda`` s.t. ``K(R) >= lambda I`` (the bound on ``inf N_S`` over the
    unit sphere; step 5b). With ``H``, ``G`` (step 5a): ``max gamma`` s.t. ``[[K(R)/eps - H -
    mu I, -G/2], [-G'/2, mu eps^2 - gamma]] >= 0``, the S-lemma form of ``inf_{||d|| = eps}
    d' (K/eps - H) d - G' d >= gamma``, so that ``K`` is large where the envelope's curvature
    ``H`` is. The answer is projected (``R_t / max(1, ||R_t||_2)``) so that step 4 holds
    whatever the solver's accuracy; the bound itself is then recomputed in numpy.

    Parameters
    ----------
    B : ``[k, p, n]`` the blocks ``C Phi_t`` of the nodes in ``S``.
    H : ``[n, n]`` or ``None``; ``G : [n]`` (with ``H``); ``eps`` sphere radius (with ``H``).

    Returns
    -------
    R : ``[k, p, n]``.
    """
    k, p, n = B.shape
    R = cp.Variable((k * p, n))
    K = sum(B[t].T @ R[t * p : (t + 1) * p] for t in range(k))
    K = (K + K.T) / 2
    cons = [cp.sigma_max(R[t * p : (t + 1) * p]) <= 1 for t in range(k)]
    if H is None:
        lam = cp.Variable()
        cons.append(K - lam * np.eye(n) >> 0)
    else:
        lam, mu = cp.Variable(), cp.Variable()
        g = np.asarray(G, dtype=float).reshape(n, 1)
        top = cp.hstack([K / eps - H - mu * np.eye(n), -g / 2])
        bottom = cp.hstack([-g.T / 2, cp.reshape(mu * eps**2 - lam, (1, 1), order="C")])
        lmi = cp.vstack([top, bottom])
        cons.append((lmi + lmi.T) / 2 >> 0)
    problem = cp.Problem(cp.Maximize(lam), cons)
    solve_path(problem, SDP_SOLVERS, StatusPolicy.INACCURATE, "certificate separation SDP")
    Rv = np.asarray(R.value, dtype=float).reshape(k, p, n)
    norms = np.linalg.norm(Rv, ord=2, axis=(1, 2))
    return Rv / (np.maximum(norms, 1.0) * (1.0 + 1e-12))[:, None, None]  # round-off margin


def separation_matrix(B: np.ndarray, R: np.ndarray) -> np.ndarray:
    """``K = sym(sum_t B_t' R_t): [n, n]`` of step 4; ``B, R: [k, p, n]``."""
    K = np.einsum("tpi,tpj->ij", B, R)
    return 0.5 * (K + K.T)


@dataclass(frozen=True)
class SphereBound:
    """``inf_{||d|| = eps} d' M d - G' d >= value`` (step 5a).

    Attributes
    ----------
    value : the bound.
    mu : the multiplier that gives it (``< lambda_min(M)``).
    d : ``[n]`` the minimizer of ``d' (M - mu I) d - G' d`` scaled onto the sphere, a candidate
        worst direction.
    """

    value: float
    mu: float
    d: np.ndarray


def sphere_value(M: np.ndarray, G: np.ndarray, eps: float, mu: float) -> tuple[float, np.ndarray]:
    """``mu eps^2 - G' (M - mu I)^-1 G / 4`` and the unconstrained minimizer; ``mu < lambda_min``."""
    w, V = np.linalg.eigh(M)
    gap = w - mu
    if gap[0] <= 1e-12 * max(1.0, np.abs(w).max()):
        raise ValueError(f"mu = {mu} is not below lambda_min(M) = {w[0]}")
    Gt = V.T @ G
    d = V @ (Gt / (2.0 * gap))
    return float(mu * eps**2 - 0.25 * np.sum(Gt**2 / gap)), d


def sphere_quadratic_bound(M: np.ndarray, G: np.ndarray, eps: float) -> SphereBound:
    """Best ``mu`` of step 5a by a bounded scalar search (the dual function is concave in ``mu``).

    Parameters
    ----------
    M : ``[n, n]`` symmetric.
    G : ``[n]``.
    eps : sphere radius.
    """
    M = 0.5 * (M + M.T)
    w = np.linalg.eigvalsh(M)
    scale = max(1.0, float(np.abs(w).max()))
    top = w[0] - 1e-9 * scale  # strictly below lambda_min: every trial mu is valid
    spread = float(np.linalg.norm(G)) / eps + scale

    def negative(mu: float) -> float:
        return -sphere_value(M, G, eps, mu)[0]

    res = minimize_scalar(
        negative, bounds=(top - spread, top), method="bounded", options={"xatol": 1e-12 * scale}
    )
    mu = float(min(res.x, top))
    value, d = sphere_value(M, G, eps, mu)
    norm = np.linalg.norm(d)
    if norm > 0:
        d = eps * d / norm
    else:
        d = eps * np.linalg.eigh(M)[1][:, 0]
    return SphereBound(value=value, mu=mu, d=d)


def output_remainder_bound(model: Model, X: np.ndarray, U: np.ndarray, eps: float) -> np.ndarray:
    """``rho_t(eps) >= ||C (e_t - Phi_t d)||`` over ``||d|| = eps`` (step 2); ``[T+1]``.

    * :class:`~planner.model.LinearModel`: 0 (the deviations are exactly ``Phi_t d``).
    * :class:`~planner.dubins.DubinsCar`. The heading rows are linear (``theta+ = theta +
      dt omega + dt^2 u2 / 2``, ``omega+ = omega + dt u2``), so ``dtheta_s = dtheta_0 + s dt
      domega_0`` and ``domega_s = domega_0`` exactly, with ``|dtheta_s| <= eps sqrt(1 + (s dt)^2)
      =: th_s`` and ``|domega_s| <= eps`` (Cauchy-Schwarz). Position and velocity enter ``f``
      linearly, and the rest is ``u1 F(theta, omega)`` with, as complex numbers,
      ``F_v = (dt + i a) e^{i theta}``, ``F_p = (dt^2/2 + i b) e^{i theta}``, ``a = omega dt^2/2 +
      u2 dt^3/6``, ``b = omega dt^3/6 + u2 dt^4/24`` (the map of :class:`DubinsCar`). Its exact
      first-order remainder is ``e^{i theta} [(alpha + i beta)(e^{i dth} - 1 - i dth) +
      i beta1 dom (e^{i dth} - 1)]`` (``beta1 = dt^2/2`` for ``v``, ``dt^3/6`` for ``p``), so::

          |r_v,s| <= sqrt(dt^2 + a_s^2) q(th_s) + (dt^2/2) eps c(th_s)
          |r_p,s| <= sqrt(dt^4/4 + b_s^2) q(th_s) + (dt^3/6) eps c(th_s)

      with ``q(x) = |e^{ix} - 1 - ix|`` (nondecreasing in ``x >= 0``: ``d q^2/dx = 2x (1 - cos
      x)``) and ``c(x) = 2 sin(min(x, pi)/2) >= |e^{i y} - 1|`` for ``|y| <= x``. The remainders
      enter position and velocity only, never the heading, and propagate there as in a double
      integrator (the ``p, v`` block of ``A_t``), so the position remainder at node ``t`` is
      bounded by ``rho_t = sum_{s<t} |u1_s| (|r_p,s| + (t - 1 - s) dt |r_v,s|)``. This needs the
      exact Jacobian (:meth:`DubinsCar.jac_f` is analytic).

    Raises
    ------
    ValueError
        For any other model (no proven remainder bound).
    """
    if isinstance(model, LinearModel):
        return np.zeros(X.shape[0])
    if not isinstance(model, DubinsCar):
        raise ValueError(
            f"certificate: no proven linearization remainder for {type(model).__name__}"
        )
    dt = model.dt
    T = U.shape[0]
    s = np.arange(T)
    th = eps * np.sqrt(1.0 + (s * dt) ** 2)
    q = np.sqrt((1.0 - np.cos(th)) ** 2 + (th - np.sin(th)) ** 2)
    c = 2.0 * np.sin(np.minimum(th, np.pi) / 2.0)
    om, u1, u2 = X[:-1, 5], U[:, 0], U[:, 1]
    a = om * dt**2 / 2 + u2 * dt**3 / 6
    b = om * dt**3 / 6 + u2 * dt**4 / 24
    r_v = np.abs(u1) * (np.sqrt(dt**2 + a**2) * q + dt**2 / 2 * eps * c)
    r_p = np.abs(u1) * (np.sqrt(dt**4 / 4 + b**2) * q + dt**3 / 6 * eps * c)
    t = np.arange(T + 1)[:, None]
    lag = t - 1 - s[None, :]  # [T+1, T]
    return np.sum(np.where(lag >= 0, r_p[None] + lag * dt * r_v[None], 0.0), axis=1)


@dataclass(frozen=True)
class Certificate:
    """A certified lower bound ``D_cert <= D_O`` and how it was obtained.

    Attributes
    ----------
    value : ``D_cert = max(bound, 0)``.
    bound : the unclipped bound of the best node set.
    eps : sphere radius.
    nodes : ``[T+1]`` bool, the node set ``S``.
    form : ``"quadratic"`` (step 3a/5a), ``"output"`` (3b/5b) or ``"none"`` (empty ``S``).
    separation : ``lambda_min(K)`` of the multipliers used (for form ``output``, the bound on
        ``inf N_S`` over the unit sphere, step 4).
    uncertainty : ``2 sum_S Lambda_t``.
    d : ``[n]`` the worst direction of step 5 (a candidate, not a proof).
    """

    value: float
    bound: float
    eps: float
    nodes: np.ndarray
    form: str
    separation: float
    uncertainty: float
    d: np.ndarray


def _output_matrix(model: Model, X: np.ndarray) -> np.ndarray:
    """The model's constant ``C: [p, n]`` (the certificate needs ``y = C x``)."""
    C = np.asarray(model.jac_h(X), dtype=float)
    if not np.allclose(C, C[0], rtol=0, atol=1e-12):
        raise ValueError("certificate: the output map must be linear (constant C)")
    return C[0]


def envelope_terms(
    sensor: QuadraticSensor, X: np.ndarray, Phi: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """``G = sum_t Phi_t' (2 Q x_t + b): [n]`` and ``H = sum_t Phi_t' Q Phi_t: [n, n]`` (step 3a).

    ``X: [k, n]`` and ``Phi: [k, n, n]`` of the nodes in ``S``.
    """
    g = 2.0 * X @ sensor.Q + sensor.b  # [k, n]
    G = np.einsum("tji,tj->i", Phi, g)
    H = np.einsum("tki,kl,tlj->ij", Phi, sensor.Q, Phi)
    return G, 0.5 * (H + H.T)


def output_envelope(sensor: QuadraticSensor, C: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """``(Q_y, b_y)`` when ``Lambda(x) = (Cx)' Q_y (Cx) + b_y' (Cx) + c``, else ``None``.

    ``C: [p, n]`` must have orthonormal rows (``C C' = I``, e.g. ``[I 0]``), so that
    ``Q_y = C Q C'`` and ``b_y = C b`` and the test ``C' Q_y C = Q``, ``C' b_y = b`` is exact.
    """
    if not np.allclose(C @ C.T, np.eye(C.shape[0]), rtol=0, atol=1e-12):
        return None
    Q_y, b_y = C @ sensor.Q @ C.T, C @ sensor.b
    scale = max(1.0, float(np.abs(sensor.Q).max()), float(np.abs(sensor.b).max()))
    if np.allclose(C.T @ Q_y @ C, sensor.Q, rtol=0, atol=1e-12 * scale) and np.allclose(
        C.T @ b_y, sensor.b, rtol=0, atol=1e-12 * scale
    ):
        return Q_y, b_y
    return None


def output_lipschitz(
    sensor: Sensor, C: np.ndarray, X: np.ndarray, B: np.ndarray, rho: np.ndarray, eps: float
) -> np.ndarray | None:
    """``l_t`` of step 3b, ``|Lambda(xbar_t + e) - Lambda_t| <= l_t ||C e||``; ``[T+1]`` or None.

    * :class:`~planner.sensors.LightSourceSensor` measuring the model's output (``sensor.C ==
      C``): ``l_t = K`` (triangle inequality on ``K ||C x - y_s||``).
    * Output-only :class:`~planner.sensors.QuadraticSensor` (:func:`output_envelope`): with
      ``lambda(y) = y' Q_y y + b_y' y + c``, ``lambda(y + D) - lambda(y) = g_y' D + D' Q_y D``,
      ``g_y = 2 Q_y y + b_y``, so ``|.| <= (||g_y|| + sigma_1(Q_y) ||D||) ||D||``, and on the
      reachable outputs ``||D|| = ||Delta y_t|| <= sigma_max(B_t) eps + rho_t``::

          l_t = ||2 Q_y C xbar_t + b_y|| + sigma_1(Q_y) (sigma_max(B_t) eps + rho_t)

      (the exact Lipschitz constant of the quadratic over that ball, the issue's closed form).

    ``None`` for any other sensor (it depends on states the output does not show).
    """
    if isinstance(sensor, LightSourceSensor):
        if sensor.C.shape == C.shape and np.allclose(sensor.C, C):
            return np.full(X.shape[0], sensor.K)
        return None
    if isinstance(sensor, QuadraticSensor):
        parts = output_envelope(sensor, C)
        if parts is None:
            return None
        Q_y, b_y = parts
        sigma1 = float(max(np.linalg.eigvalsh(Q_y)[-1], 0.0))
        reach = np.linalg.norm(B, ord=2, axis=(1, 2)) * eps + rho
        return np.linalg.norm(2.0 * (X @ C.T) @ Q_y + b_y, axis=1) + sigma1 * reach
    return None


def node_bound(
    model: Model,
    sensor: Sensor,
    X: np.ndarray,
    Phi: np.ndarray,
    B: np.ndarray,
    rho: np.ndarray,
    nodes: np.ndarray,
    eps: float,
) -> Certificate:
    """The best bound of steps 3-5 (forms (a), (b) where they apply) for one node set ``S``.

    Parameters
    ----------
    X : ``[T+1, n]`` the plan; ``Phi: [T+1, n, n]``, ``B: [T+1, p, n]``, ``rho: [T+1]``.
    nodes : ``[T+1]`` bool, the set ``S``.

    Raises
    ------
    ValueError
        When neither form applies to the model and sensor.
    """
    idx = np.flatnonzero(nodes)
    n = X.shape[1]
    if idx.size == 0:
        return Certificate(0.0, 0.0, eps, nodes, "none", 0.0, 0.0, np.zeros(n))
    uncertainty = float(2.0 * np.sum(sensor.size(X[idx])))
    found: list[Certificate] = []
    ell = output_lipschitz(sensor, _output_matrix(model, X), X, B, rho, eps)
    if ell is not None:
        K = separation_matrix(B[idx], separation_multipliers(B[idx]))
        w, V = np.linalg.eigh(K)
        kappa = 1.0 - float(np.max(ell[idx]))
        if kappa >= 0:
            bound = kappa * (w[0] * eps - float(np.sum(rho[idx]))) - uncertainty
            found.append(
                Certificate(
                    max(bound, 0.0), bound, eps, nodes, "output", w[0], uncertainty, eps * V[:, 0]
                )
            )
    if isinstance(sensor, QuadraticSensor) and isinstance(model, LinearModel):
        G, H = envelope_terms(sensor, X[idx], Phi[idx])
        K = separation_matrix(B[idx], separation_multipliers(B[idx], H, G, eps))
        sb = sphere_quadratic_bound(K / eps - H, G, eps)
        bound = sb.value - uncertainty
        found.append(
            Certificate(
                max(bound, 0.0),
                bound,
                eps,
                nodes,
                "quadratic",
                float(np.linalg.eigvalsh(K)[0]),
                uncertainty,
                sb.d,
            )
        )
    if not found:
        raise ValueError(
            f"certificate: no proven bound for {type(sensor).__name__} on {type(model).__name__}"
        )
    return max(found, key=lambda c: c.bound)


def node_gaps(model: Model, sensor: Sensor, X: np.ndarray, U: np.ndarray, D: np.ndarray):
    """``gap_t(d)`` with the model, for directions ``D: [k, n]``; returns ``[T+1, k]``."""
    Xs = model.rollout(X[0] + D, U)  # [T+1, k, n]
    dist = np.linalg.norm(model.h(Xs) - model.h(X)[:, None], axis=-1)
    return dist - sensor.size(X)[:, None] - sensor.size(Xs)


def certified_D_lower(
    model: Model,
    sensor: Sensor,
    X: np.ndarray,
    U: np.ndarray,
    eps: float,
    refine: int = 2,
) -> Certificate:
    """Certified lower bound on ``D_O`` (Eq:obs_metric) of the plan ``X: [T+1, n]``, ``U: [T, m]``.

    Steps 1-5 of the module docstring, starting from every node and refining the node set
    ``refine`` times from the active nodes at the worst direction found (both signs of ``d``).

    Parameters
    ----------
    X : must be ``model.rollout(X[0], U)``.
    eps : sphere radius (``> 0``).

    Raises
    ------
    ValueError
        For a bad ``eps`` or a model/sensor pair without a proven bound.
    """
    if not (np.isfinite(eps) and eps > 0):
        raise ValueError(f"epsilon must be positive and finite, got {eps}")
    X = np.asarray(X, dtype=float)
    U = np.asarray(U, dtype=float)
    C = _output_matrix(model, X)
    A, _ = linearize(model, X, U)
    Phi = transition_products(A)
    B = C @ Phi
    rho = output_remainder_bound(model, X, U, eps)
    nodes = np.ones(X.shape[0], dtype=bool)
    best = node_bound(model, sensor, X, Phi, B, rho, nodes, eps)
    tried = [nodes]
    cert = best
    for _ in range(refine):
        gaps = node_gaps(model, sensor, X, U, np.stack([cert.d, -cert.d]))
        worst = int(np.argmin(np.maximum(gaps, 0.0).sum(axis=0)))
        nodes = gaps[:, worst] > 0
        if not nodes.any() or any(np.array_equal(nodes, s) for s in tried):
            break
        tried.append(nodes)
        cert = node_bound(model, sensor, X, Phi, B, rho, nodes, eps)
        if cert.bound > best.bound:
            best = cert
    return best


class CertificateSurrogate:
    """Concave surrogate of the certificate for planning: form (b) over every node.

    ``Dhat(X) = kappa(X) s eps - 2 sum_t Lambda(x_t)`` with ``s = lambda_min(K)`` from the
    separation SDP over every node (step 4: it depends on the dynamics only, so it is solved
    once) and ``kappa(X) = 1 - max_t (||g_y(x_t)|| + sigma_1(Q_y) sigma_max(B_t) eps)``,
    ``g_y(x) = 2 Q_y C x + b_y``. ``kappa`` is concave in ``X`` (minus a maximum of norms of
    affine maps) and ``s eps > 0``, so ``Dhat`` is concave; by steps 1-5 (form (b), ``S`` = every
    node, ``rho = 0``) it is ``<= D_O`` for every trajectory with ``kappa(X) >= 0``, and it is
    ``<=`` :func:`certified_D_lower`, which also tries form (a) and other node sets.

    Parameters
    ----------
    model : a linear time-invariant model (``Phi_t = A^t``).
    sensor : a quadratic sensor of the output only (:func:`output_envelope`).
    T : number of steps.
    eps : sphere radius.

    Raises
    ------
    ValueError
        For another model or an envelope that depends on unmeasured states.
    """

    def __init__(self, model: LinearModel, sensor: QuadraticSensor, T: int, eps: float) -> None:
        if not isinstance(model, LinearModel) or not isinstance(sensor, QuadraticSensor):
            raise ValueError("certificate surrogate: needs a linear model and a quadratic sensor")
        if not (np.isfinite(eps) and eps > 0):
            raise ValueError(f"epsilon must be positive and finite, got {eps}")
        parts = output_envelope(sensor, model.C)
        if parts is None:
            raise ValueError(
                "certificate surrogate: the envelope depends on states the output does not "
                "measure (needs Q = C' Q_y C and b = C' b_y; use bound_form = \"stacked\")"
            )
        self.sensor, self.eps, self.C = sensor, float(eps), model.C
        self.Q_y, self.b_y = parts
        Phi = transition_products(np.broadcast_to(model.A, (T, model.n, model.n)))
        B = model.C @ Phi
        self.separation = float(
            np.linalg.eigvalsh(separation_matrix(B, separation_multipliers(B)))[0]
        )
        sigma1 = float(max(np.linalg.eigvalsh(self.Q_y)[-1], 0.0))
        self._reach = sigma1 * np.linalg.norm(B, ord=2, axis=(1, 2)) * eps  # [T+1]

    def kappa(self, X: np.ndarray) -> float:
        """``kappa(X)``; ``X: [T+1, n]``."""
        g = 2.0 * (X @ self.C.T) @ self.Q_y + self.b_y
        return 1.0 - float(np.max(np.linalg.norm(g, axis=1) + self._reach))

    def value(self, X: np.ndarray) -> float:
        """``Dhat(X)`` (no clip; a valid bound when ``kappa(X) >= 0``); ``X: [T+1, n]``."""
        sep = self.kappa(X) * self.separation * self.eps
        return float(sep - 2.0 * np.sum(self.sensor.size(X)))

    def cvx(self, X: cp.Expression) -> cp.Expression:
        """``Dhat`` as a concave cvxpy expression of ``X: [T+1, n]`` (no parameters)."""
        g = 2.0 * (X @ self.C.T) @ self.Q_y + self.b_y[None, :]
        kappa = 1.0 - cp.max(cp.norm(g, 2, axis=1) + self._reach)
        return self.separation * self.eps * kappa - 2.0 * cp.sum(self.sensor.size_cvx(X))
