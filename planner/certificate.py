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

1. Node weights. For ``theta_t`` in ``[0, 1]``, ``max(a, 0) >= theta_t a`` (if ``a >= 0``,
   ``a >= theta_t a``; else ``0 >= theta_t a``). Hence ``D_O >= inf_d sum_t theta_t gap_t(d)``
   for every ``theta`` in ``[0, 1]^{T+1}``; a node set ``S`` is ``theta = 1_S``. Since
   ``max(a, 0) = max_theta theta a``, the only loss is exchanging ``inf_d`` and ``max_theta``.
   This replaces eq:aa, whose per-node infimum is 0 when ``p < n`` (paper-notes section 6).
2. Outputs. ``e_t = Phi_t d + w_t``. For a :class:`~planner.model.LinearModel` (CW),
   ``w_t = 0``: ``x_t = xbar_t + Phi_t d`` exactly. For the Dubins car ``||C w_t|| <= rho_t(eps)``
   (:func:`output_remainder_bound`, proved there). So ``||Delta y_t|| >= ||B_t d|| - rho_t``.
3. Sensor. (a) :class:`~planner.sensors.QuadraticSensor` on a linear model:
   ``Lambda(xbar_t + Phi_t d) = Lambda_t + G_t' d + d' H_t d`` exactly, with
   ``G_t = Phi_t' (2 Q xbar_t + b): [n]`` and ``H_t = Phi_t' Q Phi_t: [n, n]``, so::

       sum_t theta_t gap_t(d) = sum_t theta_t ||B_t d|| - G(theta)' d - d' H(theta) d
                                - sum_t theta_t 2 Lambda_t                      (an identity)

   with ``G(theta) = sum_t theta_t G_t``, ``H(theta) = sum_t theta_t H_t``. The changes of
   ``Lambda`` enter with their signs and partly cancel across nodes; no Lipschitz constant is
   needed. (b) Output-Lipschitz sensors, whose ``Lambda`` depends on the state only through
   ``y = C x``, with ``|Lambda(xbar_t + e) - Lambda_t| <= l_t ||C e||`` on the reachable outputs
   (:func:`output_lipschitz`, the closed-form constant of a quadratic over that ball): with
   ``kappa_t = 1 - l_t >= 0``, ``gap_t >= kappa_t ||Delta y_t|| - 2 Lambda_t >= kappa_t
   ||B_t d|| - (kappa_t rho_t + 2 Lambda_t)``, node by node (``theta_t = 0`` where
   ``kappa_t < 0``).
4. Separation. For ``R_t: [p, n]`` with ``||R_t||_2 <= c_t theta_t`` (``c_t = 1`` in (a),
   ``kappa_t`` in (b)), ``w = R_t d / ||d||`` has ``||w|| <= c_t theta_t``, so
   ``c_t theta_t ||B_t d|| >= w' B_t d`` (Cauchy-Schwarz) and::

       sum_t c_t theta_t ||B_t d|| >= d' K d / ||d||,      K = sym(sum_t B_t' R_t)

   (``d' K d`` only sees the symmetric part). With ``theta = 1``, :func:`separation_multipliers`
   maximizes ``lambda_min(K)``; its value matched the infimum of ``sum_t ||B_t d||`` over the unit
   sphere found by multi-start local minimization to 7 digits on the default rendezvous plans
   (61.77 on the default 150-node horizon of 2 s steps), where ``sigma_min(O_T)`` is 6.11.
5. Sphere. With ``a_t`` the constant of node ``t`` (``2 Lambda_t``, plus ``kappa_t rho_t`` in
   (b)), steps 1-4 give ``D_O >= inf_{||d|| = eps} d' M d - G' d - a' theta`` with
   ``M = K / eps - H(theta)``, ``G = G(theta)`` (both 0 in (b)). For any ``mu < lambda_min(M)``
   and ``||d|| = eps``, ``d' M d - G' d = d' (M - mu I) d - G' d + mu eps^2 >= mu eps^2 -
   G' (M - mu I)^-1 G / 4`` (the minimum of a strictly convex quadratic);
   :func:`sphere_quadratic_bound` maximizes this concave function of ``mu`` (Lagrangian duality
   of the trust-region problem: the value is the exact minimum over the sphere outside the
   "hard case", and every ``mu`` is valid). For ``G = 0`` it is ``lambda_min(M) eps^2``.

Choosing ``(theta, R, mu)``: steps 1-5 hold for all of them at once and every constraint is
linear in them, so one SDP (:mod:`planner.certificate_sdp`, the S-lemma form of step 5) picks
them jointly to maximize the bound: the best of this family, which contains every node set
``S``. Validity does not rest on the solver: ``theta`` is clipped to ``[0, 1]`` (0 where
``kappa_t < 0``), every ``R_t`` is scaled to ``||R_t||_2 <= c_t theta_t`` (numpy), and the
bound is recomputed from them by step 5. The certificate is ``D_cert = max(bound, 0)`` of form
(a) where it applies (a quadratic sensor on a linear model; also the every-node form (b) of the
surrogate, which costs no SDP), else of form (b).

Concave surrogate for planning (:class:`CertificateSurrogate`, linear time-invariant models,
output-only quadratic envelope): form (b) with ``theta = 1`` and ``c_t = kappa(X) = 1 - max_t
(||g_y(x_t)|| + sigma_1(Q_y) sigma_max(B_t) eps)``, ``Dhat(X) = kappa(X) lambda_min(K) eps - 2
sum_t Lambda(x_t)``: concave in the trajectory, its multipliers depend on the dynamics alone
(``R_t = kappa(X) R0_t``, ``||R_t|| <= kappa(X) <= kappa_t``), and for ``kappa(X) >= 0`` it is
the every-node form (b), one of the candidates of ``D_cert``: ``Dhat(X) <= D_cert <= D_O``.
"""

from __future__ import annotations

from dataclasses import dataclass

import cvxpy as cp
import numpy as np
from scipy.optimize import minimize_scalar

from planner.certificate_sdp import NodeTerms, weighted_separation_sdp
from planner.dubins import DubinsCar
from planner.model import LinearModel, Model
from planner.observability import linearize, transition_products
from planner.sensors import LightSourceSensor, QuadraticSensor, Sensor

_SEPARATION_CACHE: dict[bytes, np.ndarray] = {}


def separation_multipliers(B: np.ndarray) -> np.ndarray:
    """Multipliers ``R_t`` of step 4 with ``theta = 1`` (``||R_t||_2 <= 1``) maximizing
    ``lambda_min(K)``, the bound on ``inf sum_t ||B_t d||`` over the unit sphere.

    Depends on the dynamics only, so it is solved once per ``B`` in a process (cached). The
    answer is projected (``R_t / max(1, ||R_t||_2)``) so that step 4 holds whatever the solver's
    accuracy.

    Parameters
    ----------
    B : ``[k, p, n]`` the blocks ``C Phi_t``.

    Returns
    -------
    R : ``[k, p, n]``.
    """
    B = np.ascontiguousarray(B, dtype=float)
    key = repr(B.shape).encode() + B.tobytes()
    if key not in _SEPARATION_CACHE:
        k = B.shape[0]
        terms = NodeTerms(B, np.ones(k), np.zeros(k))
        _, R, _ = weighted_separation_sdp(terms, 1.0, lower=np.ones(k))
        _SEPARATION_CACHE[key] = project_multipliers(R, np.ones(k))
    return _SEPARATION_CACHE[key].copy()


def project_multipliers(R: np.ndarray, caps: np.ndarray) -> np.ndarray:
    """``R_t`` scaled to ``||R_t||_2 <= caps_t`` (step 4's constraint, in numpy); ``[k, p, n]``."""
    norms = np.linalg.norm(R, ord=2, axis=(1, 2))
    caps = np.maximum(np.asarray(caps, dtype=float), 0.0)
    scale = np.where(norms > caps, caps / np.maximum(norms, 1e-300), 1.0)
    return R * (scale / (1.0 + 1e-12))[:, None, None]  # round-off margin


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
    bound : the unclipped bound.
    eps : sphere radius.
    weights : ``[T+1]`` the node weights ``theta`` (step 1).
    form : ``"quadratic"`` (step 3a), ``"output"`` (3b) or ``"output-every"`` (3b, every
        ``theta_t = 1``, the surrogate's bound).
    separation : ``lambda_min(K)`` of the multipliers used (in form ``output``, the bound on
        ``inf sum_t kappa_t theta_t ||B_t d||`` over the unit sphere, step 4).
    uncertainty : ``a' theta`` (step 5: ``2 sum_t theta_t Lambda_t``, plus ``kappa_t rho_t``
        in form ``output``).
    d : ``[n]`` the worst direction of step 5 (a candidate, not a proof).
    """

    value: float
    bound: float
    eps: float
    weights: np.ndarray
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
    """Per-node ``G_t = Phi_t' (2 Q x_t + b): [k, n]`` and ``H_t = Phi_t' Q Phi_t: [k, n, n]``
    (step 3a); ``X: [k, n]``, ``Phi: [k, n, n]``."""
    g = 2.0 * X @ sensor.Q + sensor.b  # [k, n]
    G = np.einsum("tji,tj->ti", Phi, g)
    H = np.einsum("tki,kl,tlj->tij", Phi, sensor.Q, Phi)
    return G, 0.5 * (H + np.swapaxes(H, 1, 2))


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


def weighted_bound(terms: NodeTerms, eps: float) -> tuple[float, np.ndarray, float, np.ndarray]:
    """The bound of steps 1-5 with ``(theta, R)`` from the SDP, projected and recomputed.

    Parameters
    ----------
    terms : the per-node blocks, caps, costs and envelope terms (``theta_t = 0`` where
        ``c_t < 0``, see step 3b; ``G``, ``H`` those of form (a) or ``None``).
    eps : sphere radius.

    Returns
    -------
    ``(bound, theta: [k], lambda_min(K), d: [n])``.
    """
    B, G, H, caps, costs = terms.B, terms.G, terms.H, terms.caps, terms.costs
    usable = caps >= 0
    theta = np.zeros(B.shape[0])
    R = np.zeros_like(B)
    if usable.any():
        sub = np.flatnonzero(usable)
        th, Rs, _ = weighted_separation_sdp(terms.subset(sub), eps)
        theta[sub] = np.clip(th, 0.0, 1.0)
        R[sub] = project_multipliers(Rs, caps[sub] * theta[sub])
    K = separation_matrix(B, R)
    n = B.shape[2]
    M = K / eps - (0.0 if H is None else np.einsum("t,tij->ij", theta, H))
    Gt = np.zeros(n) if G is None else theta @ G
    uncertainty = float(theta @ costs)
    if np.any(Gt):
        sb = sphere_quadratic_bound(M, Gt, eps)
        value, d = sb.value, sb.d
    else:
        w, V = np.linalg.eigh(0.5 * (M + M.T))
        value, d = float(w[0]) * eps**2, eps * V[:, 0]
    return value - uncertainty, theta, float(np.linalg.eigvalsh(K)[0]), d


@dataclass(frozen=True)
class _Plan:
    """What every form of the bound needs of a plan ``X: [T+1, n]``, ``U: [T, m]``: the output
    matrix ``C: [p, n]``, the transition products ``Phi: [T+1, n, n]``, the blocks ``B = C Phi:
    [T+1, p, n]`` and ``2 Lambda_t: [T+1]``."""

    model: Model
    sensor: Sensor
    X: np.ndarray
    U: np.ndarray
    C: np.ndarray
    Phi: np.ndarray
    B: np.ndarray
    Lam2: np.ndarray


def _plan(model: Model, sensor: Sensor, X: np.ndarray, U: np.ndarray) -> _Plan:
    """The linearization of the plan (:class:`_Plan`), once for all forms."""
    C = _output_matrix(model, X)
    A, _ = linearize(model, X, U)
    Phi = transition_products(A)
    Lam2 = 2.0 * np.asarray(sensor.size(X), dtype=float)
    return _Plan(model, sensor, X, U, C, Phi, C @ Phi, Lam2)


def _form_bound(plan: _Plan, eps: float, form: str) -> Certificate:
    """The certificate of one form for the plan: ``"quadratic"`` (a) or ``"output"`` (b), both
    with weights from the SDP, or ``"output-every"``, form (b) with every ``theta_t = 1`` and
    ``R_t = kappa_min R0_t`` from the cached dynamics-only multipliers ``R0`` (no further SDP;
    the bound the planner's surrogate maximizes).

    Raises
    ------
    ValueError
        When the form does not apply to the model and sensor.
    """
    model, sensor, X, B, Lam2 = plan.model, plan.sensor, plan.X, plan.B, plan.Lam2
    quadratic = isinstance(sensor, QuadraticSensor) and isinstance(model, LinearModel)
    if form == "quadratic" and quadratic:
        terms = NodeTerms(B, np.ones(X.shape[0]), Lam2, *envelope_terms(sensor, X, plan.Phi))
        bound, theta, sep, d = weighted_bound(terms, eps)
        return Certificate(max(bound, 0.0), bound, eps, theta, form, sep, theta @ Lam2, d)
    if form in ("output", "output-every"):
        rho = output_remainder_bound(model, X, plan.U, eps)
        ell = output_lipschitz(sensor, plan.C, X, B, rho, eps)
        if ell is not None:
            kappa = 1.0 - ell
            costs = Lam2 + np.maximum(kappa, 0.0) * rho
            if form == "output":
                bound, theta, sep, d = weighted_bound(NodeTerms(B, kappa, costs), eps)
            else:  # theta = 1, R_t = kappa_min R0_t (||R_t|| <= kappa_min <= kappa_t)
                theta = np.ones(X.shape[0])
                k_min = float(np.min(kappa))
                w, V = np.linalg.eigh(separation_matrix(B, separation_multipliers(B)))
                sep, d = float(w[0]), eps * V[:, 0]
                bound = (k_min * sep * eps if k_min >= 0 else -np.inf) - float(np.sum(costs))
            return Certificate(max(bound, 0.0), bound, eps, theta, form, sep, theta @ costs, d)
    raise ValueError(
        f"certificate: no proven bound of form {form!r} for {type(sensor).__name__} on "
        f"{type(model).__name__}"
    )


def certified_D_lower(
    model: Model, sensor: Sensor, X: np.ndarray, U: np.ndarray, eps: float
) -> Certificate:
    """Certified lower bound on ``D_O`` (Eq:obs_metric) of the plan ``X: [T+1, n]``, ``U: [T, m]``.

    Steps 1-5 of the module docstring. For a quadratic sensor on a linear model: the better of
    form (a) (exact changes of ``Lambda``; one SDP) and, where the envelope is output-only, the
    every-node form (b) (the surrogate's bound, from cached multipliers), so that the surrogate
    never exceeds the reported bound. Otherwise form (b) with weights. The plan's linearization
    is shared by the forms.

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
    plan = _plan(model, sensor, np.asarray(X, dtype=float), np.asarray(U, dtype=float))
    if not (isinstance(sensor, QuadraticSensor) and isinstance(model, LinearModel)):
        return _form_bound(plan, eps, "output")
    forms = ["quadratic"]
    if output_envelope(sensor, plan.C) is not None:
        forms.append("output-every")
    return max((_form_bound(plan, eps, form) for form in forms), key=lambda c: c.bound)


class CertificateSurrogate:
    """Concave surrogate of the certificate for planning: form (b) over every node.

    ``Dhat(X) = kappa(X) s eps - 2 sum_t Lambda(x_t)`` with ``s = lambda_min(K)`` from the
    separation SDP over every node (step 4: it depends on the dynamics only, so it is solved
    once) and ``kappa(X) = 1 - max_t (||g_y(x_t)|| + sigma_1(Q_y) sigma_max(B_t) eps)``,
    ``g_y(x) = 2 Q_y C x + b_y``. ``kappa`` is concave in ``X`` (minus a maximum of norms of
    affine maps) and ``s eps > 0``, so ``Dhat`` is concave; by steps 1-5 (form (b), ``theta = 1``,
    ``rho = 0``) it is ``<= D_O`` for every trajectory with ``kappa(X) >= 0``, and it is
    ``<=`` :func:`certified_D_lower`, whose SDP has it as a feasible point.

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
        self.reach = sigma1 * np.linalg.norm(B, ord=2, axis=(1, 2)) * eps  # [T+1]

    def kappa(self, X: np.ndarray) -> float:
        """``kappa(X)``; ``X: [T+1, n]``."""
        g = 2.0 * (X @ self.C.T) @ self.Q_y + self.b_y
        return 1.0 - float(np.max(np.linalg.norm(g, axis=1) + self.reach))

    def value(self, X: np.ndarray) -> float:
        """``Dhat(X)`` (no clip; a valid bound when ``kappa(X) >= 0``); ``X: [T+1, n]``."""
        sep = self.kappa(X) * self.separation * self.eps
        return float(sep - 2.0 * np.sum(self.sensor.size(X)))

    def cvx(self, X: cp.Expression) -> cp.Expression:
        """``Dhat`` as a concave cvxpy expression of ``X: [T+1, n]`` (no parameters)."""
        g = 2.0 * (X @ self.C.T) @ self.Q_y + self.b_y[None, :]
        kappa = 1.0 - cp.max(cp.norm(g, 2, axis=1) + self.reach)
        return self.separation * self.eps * kappa - 2.0 * cp.sum(self.sensor.size_cvx(X))
