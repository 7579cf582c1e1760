"""A chance-constrained keep-out: the margin from the predicted closed-loop dispersion.

Problem. A plan ``xbar: [T+1, 6]``, ``ubar: [T, 3]`` is flown in closed loop
(:mod:`planner.closed_loop`: a Kalman filter with the envelope's measurement covariance
``(Lambda^2 / 5) I`` or the sensor's calibrated one (``filter_noise``), a tracking LQR on the
estimate, the disturbances of :mod:`planner.disturbances`). The true position is ``p_t = pbar_t + dp_t`` with a random
deviation ``dp_t``; the chance constraint is

    P( exists t: ||p_t|| < d ) <= delta.

Deterministic tightening. With the sphere linearized at the nominal (outward unit normal
``n_t = pbar_t / ||pbar_t||``), ``||p_t|| ~ ||pbar_t|| + n_t' dp_t``; with ``dp_t`` Gaussian,
``N(mu_t, Sigma_t)``, ``P(||p_t|| < d) <= delta_t`` holds when

    ||pbar_t|| >= d + m_t,     m_t = Phi^-1(1 - delta_t) sqrt(n_t' Sigma_t n_t) + |n_t' mu_t|

(:func:`chance_margin` for the first term), and by Boole's inequality the per-plan bound holds
with ``delta_t = delta / (T + 1)`` (:func:`node_quantile`).

Sensor error (:mod:`planner.sensor_error`). The measurement error is ``z_t = beta Lambda_t n_t
+ eps_t``: a radial bias of at most ``c_b Lambda`` and zero-mean noise of covariance
``Lambda_t^2 (kappa_r n n' + kappa_l (I - n n'))``, calibrated on the measure stage's samples
(the envelope's ball noise, ``c_b = 0``, ``kappa = 1/5``, is the default). The noise enters
``Sigma_t``; the bias, deterministic, moves the mean: ``mu_t = sum_s D_{t,s} b_s`` with
``D_{t,s}`` the loop's response of ``dp_t`` to a measurement bias ``b_s`` at node ``s`` (the
same linear recursion without noise). With ``G[t, s] = n_t' D_{t,s} n_s`` and a bias that is one
``beta`` (``|beta| <= c_b``) over the loop's memory (tens of seconds, a few metres of the
trajectory: the bias is a smooth function of the state), ``|n_t' mu_t| <= c_b |sum_s G[t, s]
Lambda_s|`` (:func:`margin_terms`). A bias that changes sign within that memory could move the
truth by up to ``c_b sum_s |G[t, s]| Lambda_s`` (1.6-1.7 times more on the pipeline's plans:
the loop overshoots); the quasi-static bound does not cover that.

Dispersion (:func:`closed_loop_dispersion`). The deviation ``dx_t = x_t - xbar_t`` and the
filter's posterior error ``e_t = xhat_t - x_t`` evolve linearly (``u_t = ubar_t - K_t (dx_t +
e_t)``, ``x_{t+1} = A x_t + B (u_t + eta_t)``, ``eta_t`` the execution error plus ``w_t``,
``z_t`` the measurement error)::

    dx_{t+1} = (A - B K_t) dx_t - B K_t e_t + B eta_t
    e^-_{t+1} = A e_t - B eta_t,      e_t = (I - L_t C) e^-_t + L_t z_t

with ``dx_0 = e0``, ``e^-_0 = -e0``, ``e0 ~ N(0, P0)``, ``cov(eta_t) = Sigma_u(ubar_t) +
sigma_a^2 I``, ``cov(z_t)`` that of the sensor error model, the filter's measurement
covariance ``R^f_t = r_t I`` with ``r_t = max(Lambda(xbar_t), min_Lambda)^2 / 5``
(``filter_noise = "ball"``) or the error model's
:meth:`planner.sensor_error.RadialError.filter_covariance` at the nominal (``"calibrated"``),
and the gain ``L_t`` of the filter's own covariance recursion
(:mod:`planner.kalman`, whose predicted covariance is driven by the same ``R^f_t``). The joint
covariance of ``[dx_t, e_t]`` follows exactly; ``Sigma_t`` is its position block. The LQR gains
``K_t`` are those of :mod:`planner.lqr` with the :class:`planner.closed_loop.ClosedLoopConfig`
weights; they do not depend on the plan, so :class:`MarginLoop` (the loop's model, sensor,
settings and error model) computes them once per horizon. The margin depends on the plan
through ``Lambda(xbar_t)`` (a plan that keeps the envelope small is dispersed less) and through
the normals.

Between the nodes (:func:`keepout_margin`), node ``t`` takes the largest standard deviation of
the nodes of its two steps, ``max(s_{t-1}, s_t, s_{t+1})``, so that a step's interior is held by
the larger of its end points' dispersions; SCvx adds the nominal inter-sample margin of
:mod:`planner.keepout`.

Replans (:mod:`planner.replan`). A replan at node ``t`` re-solves the nodes ``t..T`` (renumbered
``0..T-t``) from the estimate ``xhat_t`` after the correction with ``y_t``. Its margin continues
this recursion rather than restarting it from ``P0`` (:class:`LoopStart`, :func:`loop_start`):
node 0 starts from the state after the correction at ``t`` predicted along the nominal the
roll-out has flown (``J = cov [dx_t, e_t]``, the filter's ``P_t``, the mean of the biases
``b_s``, ``s <= t``) and is not corrected again; the LQR gains are the tail of the ``T``-step
recursion (:mod:`planner.replan`) and Boole's allocation stays ``delta / (T + 1)`` per node.
The prediction rather than the estimate's conditioning or the roll-out's own filter
covariance ``P_t^r``: conditioned on ``xhat_t``, the truth's deviation from the new nominal
(which starts at ``xhat_t``) is exactly ``-e_t``, covariance ``[[E, -E], [-E, E]]``, ``E =
cov(e_t)``; for a consistent filter (its error orthogonal to its estimate) the prediction's
``J`` is that plus ``blockdiag(V, 0)``, ``V = cov(xhat_t - xbar_t)``, so its margin is the
larger (conservative) and time consistent: a replan that learns nothing (``xhat_t = xbar_t``)
has the plan's margin on the nodes ``t..T`` and returns the rest of the plan (test), where the
conditioned margin would shrink by ``V``'s part at every replan, new information or not.
``P_t^r`` is the filter's belief under its model ``R^f_t``: it has neither the sensor's
calibrated noise (``J``'s error block has) nor the tracking deviation.

Approximations, and when they are conservative:

* Boole over all ``T + 1`` nodes ignores the strong correlation of ``dp_t`` from node to node;
  it is always conservative (often much: the violation events of neighbouring nodes nearly
  coincide).
* Linearizing the sphere at ``pbar_t``: ``||p|| >= n_t' p`` for every ``p``, so ``||p_t|| < d``
  implies ``n_t' dp_t < d - ||pbar_t||``: the linearized event contains the true one, and the
  bound is conservative.
* Gaussian dispersion: the deviation is a filtered sum of many measurement, thruster and drag
  errors. Not a bound: for the envelope's uniform-ball noise (lighter tails than a Gaussian)
  it errs on the safe side; the rendered PnP errors have rare gross outliers, which the
  filter's innovation gate removes but the untrimmed ``kappa_r`` counts.
* The bias: bounded per cell of the measure grid at a confidence level (not at every state),
  and quasi-static over the loop's memory (above).
* Lambda at the nominal instead of the prediction, the execution covariance at ``ubar``
  instead of the command, and no gating: second-order in the deviations.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import numpy as np
from scipy.stats import norm

from planner.chance import check_delta
from planner.closed_loop import ClosedLoopConfig
from planner.cw import ClohessyWiltshire
from planner.disturbances import execution_covariance
from planner.kalman import ball_covariance
from planner.sensor_error import BALL, RadialError, line_of_sight
from planner.sensors import Sensor


def node_quantile(delta: float, nodes: int) -> float:
    """``Phi^-1(1 - delta / nodes)``: the per-node quantile of Boole's allocation."""
    return float(norm.isf(check_delta(delta) / nodes))


def chance_margin(Sigma: np.ndarray, normals: np.ndarray, z: float) -> np.ndarray:
    """``m_t = z sqrt(n_t' Sigma_t n_t)``: ``Sigma: [T+1, 3, 3]``, ``normals: [T+1, 3]`` -> ``[T+1]``."""
    var = np.einsum("ti,tij,tj->t", normals, Sigma, normals)
    return z * np.sqrt(np.maximum(var, 0.0))


def _normals(X: np.ndarray) -> np.ndarray:
    """Outward unit normals of the sphere at the nominal positions: ``X: [T+1, 6]`` ->
    ``[T+1, 3]``."""
    return line_of_sight(X[:, :3])


@dataclass(frozen=True)
class MarginLoop:
    """The closed loop whose dispersion sizes the margin (module docstring).

    Attributes
    ----------
    model : the CW model (``A, B, C``).
    sensor : the envelope ``Lambda`` of the filter's measurement covariance.
    cfg : the loop's settings (the Kalman estimator, the LQR's Bryson weights, the
        disturbances, ``min_Lambda``).
    error : the sensor's error model (:mod:`planner.sensor_error`; default the envelope's ball
        noise).

    The LQR gains depend on these and the horizon alone, not on the plan: :meth:`gains`
    computes them once per horizon (SCvx evaluates the margin at every iterate).
    """

    model: ClohessyWiltshire
    sensor: Sensor
    cfg: ClosedLoopConfig
    error: RadialError = BALL
    _gains: dict[int, np.ndarray] = field(
        default_factory=dict, init=False, repr=False, compare=False
    )

    def gains(self, T: int) -> np.ndarray:
        """``K: [T, 3, 6]`` of ``cfg`` over ``T`` steps (:meth:`ClosedLoopConfig.lqr_gains`),
        computed on first use and read-only."""
        if T not in self._gains:
            K = self.cfg.lqr_gains(self.model, T)
            K.setflags(write=False)
            self._gains[T] = K
        return self._gains[T]


@dataclass(frozen=True)
class LoopStart:
    """The recursion's state at a replanning node ``t``, after the correction with ``y_t``: the
    start of the margin of a replan from ``xhat_t`` (:mod:`planner.replan`; module docstring,
    "Replans").

    Attributes
    ----------
    J : ``[2n, 2n]`` the covariance of ``[dx_t, e_t]`` (deviation from the nominal, posterior
        estimation error).
    P : ``[n, n]`` the filter's own covariance (its gains from ``t`` on).
    mean : ``[2n]`` the mean of ``[dx_t, e_t]`` per unit ``beta`` of the quasi-static bias
        (``sum_{s <= t} D_{t,s} n_s Lambda_s``).
    nodes : ``T + 1`` of the whole plan (Boole's per-node allocation ``delta / (T + 1)``).
    """

    J: np.ndarray
    P: np.ndarray
    mean: np.ndarray
    nodes: int


def _recursion(
    loop: MarginLoop,
    X: np.ndarray,
    U: np.ndarray,
    start: LoopStart | None,
    response: bool = True,
) -> Iterator[tuple[int, np.ndarray, np.ndarray, np.ndarray | None, np.ndarray]]:
    """The recursions of the module docstring along ``X: [T+1, 6]``, ``U: [T, 3]``: per node
    ``t``, after its correction, ``(t, J, P, D, mean)`` with ``J: [2n, 2n]`` the covariance of
    ``[dx_t, e_t]``, ``P: [n, n]`` the filter's, ``D: [2n, 3 (T+1)]`` the response to the
    biases ``b_s`` of its nodes (``None`` unless ``response``: the largest part of the work)
    and ``mean: [2n]`` that to ``b_s = n_s Lambda_s`` of every node so far (``start``'s nodes
    included).

    From ``start`` node 0 is the replanning node: its correction is ``start``'s, not redone."""
    model, cfg = loop.model, loop.cfg
    if cfg.estimator != "kalman":
        raise ValueError("keepout_delta needs the Kalman estimator (estimator = 'kalman')")
    T, n = U.shape[0], model.n
    A, B, C = model.A, model.B, model.C
    K = loop.gains(T)
    dist = cfg.disturbances
    W_eta = execution_covariance(dist, U) + dist.accel_sigma**2 * np.eye(3)  # [T, 3, 3]
    Lam = np.maximum(loop.sensor.size(X), cfg.min_Lambda)  # [T+1]
    normals = _normals(X)
    R_eps = loop.error.covariance(Lam, normals)  # the sensor's noise, [T+1, 3, 3]
    # The filter's model R^f_t: [T+1, 3, 3]; with the ball also its per-axis variance r: [T+1].
    calibrated = cfg.filter_noise == "calibrated"
    r = None if calibrated else ball_covariance(Lam)
    Rf = (
        loop.error.filter_covariance(Lam, normals)
        if calibrated
        else r[:, None, None] * np.eye(C.shape[0])
    )
    if start is None:
        P0 = dist.P0_array
        P = P0.copy()  # filter's predicted covariance
        J = np.block([[P0, -P0], [-P0, P0]])  # cov [dx, e^-]
        mean = np.zeros(2 * n)
    else:
        J, P, mean = start.J.copy(), start.P.copy(), start.mean.copy()
    D = np.zeros((2 * n, 3 * (T + 1))) if response else None  # d [dx, e^-] / d [b_0 .. b_T]
    Id = np.eye(n)
    Gv = np.vstack([B, -B])
    M = np.eye(2 * n)  # the correction, blockdiag(I, I - L C); its lower block set per node
    F = np.zeros((2 * n, 2 * n))  # the step, [[A - B K, -B K], [0, A]]; its top row per node
    F[n:, n:] = A
    for t in range(T + 1):
        if start is None or t > 0:
            S = C @ P @ C.T + Rf[t]
            L = np.linalg.solve(S, C @ P).T  # [n, p]
            IKC = Id - L @ C
            M[n:, n:] = IKC
            J = M @ J @ M.T
            J[n:, n:] += L @ R_eps[t] @ L.T
            if D is not None:
                D = M @ D
                D[n:, 3 * t : 3 * t + 3] += L
            mean = M @ mean
            mean[n:] += L @ (normals[t] * Lam[t])
            P = IKC @ P @ IKC.T + (L @ Rf[t] @ L.T if r is None else r[t] * (L @ L.T))
        yield t, J, P, D, mean
        if t == T:
            break
        BK = B @ K[t]
        F[:n, :n], F[:n, n:] = A - BK, -BK
        J = F @ J @ F.T + Gv @ W_eta[t] @ Gv.T
        D = None if D is None else F @ D
        mean = F @ mean
        P = A @ P @ A.T + B @ W_eta[t] @ B.T
        J, P = 0.5 * (J + J.T), 0.5 * (P + P.T)


def loop_start(loop: MarginLoop, X: np.ndarray, U: np.ndarray, t: int) -> LoopStart:
    """The predicted state at node ``t`` (after its correction) of the recursion along the
    nominal a roll-out has flown, ``X: [T+1, 6]``, ``U: [T, 3]`` (the whole horizon: the LQR
    gains are those of ``T``): the margin's start of a replan at ``t``."""
    if not 0 <= t <= U.shape[0]:
        raise ValueError(f"replanning node {t} outside 0..{U.shape[0]}")
    for s, J, P, _, mean in _recursion(loop, X, U, None, response=False):
        if s == t:
            return LoopStart(J.copy(), P.copy(), mean.copy(), X.shape[0])
    raise AssertionError("unreachable")


def _response(
    loop: MarginLoop,
    X: np.ndarray,
    U: np.ndarray,
    start: LoopStart | None,
    response: bool = True,
) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
    """:func:`closed_loop_response` (``G`` is ``None`` unless ``response``) and ``mu: [T+1]``,
    ``n_t'`` times the position's mean per unit ``beta`` of all the biases ``b_s = n_s
    Lambda_s`` so far, ``start.mean``'s included (without ``start`` it is ``G @ Lambda``)."""
    T = U.shape[0]
    normals = _normals(X)
    Sigma = np.empty((T + 1, 3, 3))
    G = np.empty((T + 1, T + 1)) if response else None
    mu = np.empty(T + 1)
    for t, J, _, D, mean in _recursion(loop, X, U, start, response):
        Sigma[t] = J[:3, :3]
        if G is not None:
            G[t] = np.einsum("i,isj,sj->s", normals[t], D[:3].reshape(3, T + 1, 3), normals)
        mu[t] = normals[t] @ mean[:3]
    return Sigma, G, mu


def closed_loop_response(
    loop: MarginLoop, X: np.ndarray, U: np.ndarray, start: LoopStart | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Dispersion and bias response of the true position about the plan.

    ``X: [T+1, 6]``, ``U: [T, 3]``; the recursions of the module docstring (Kalman estimator)
    with the measurement noise ``cov(eps_t)`` of ``loop.error`` (:mod:`planner.sensor_error`)
    and the filter's own model ``R^f_t`` for its gains; from node 0 with ``P0``, or from a replan's
    ``start`` (:class:`LoopStart`, module docstring "Replans").

    Returns
    -------
    Sigma : ``[T+1, 3, 3]`` (m^2), the covariance of ``p_t - pbar_t``.
    G : ``[T+1, T+1]``, ``G[t, s] = n_t' (d p_t / d b_s) n_s``: the normal displacement at node
        ``t`` per metre of radial measurement bias at node ``s`` (zero for ``s > t``, and for
        ``s = 0`` from a ``start``: its bias is in ``start.mean``).
    """
    return _response(loop, X, U, start)[:2]


def closed_loop_dispersion(
    loop: MarginLoop, X: np.ndarray, U: np.ndarray, start: LoopStart | None = None
) -> np.ndarray:
    """``Sigma: [T+1, 3, 3]`` (m^2) of :func:`closed_loop_response`."""
    return closed_loop_response(loop, X, U, start)[0]


def _neighbour_max(s: np.ndarray) -> np.ndarray:
    """``max(s_{t-1}, s_t, s_{t+1})`` per node (``[T+1]``): a step held by its larger end."""
    s_step = np.maximum(s[:-1], s[1:])  # [T]
    out = s.copy()
    out[:-1] = np.maximum(out[:-1], s_step)
    out[1:] = np.maximum(out[1:], s_step)
    return out


def margin_terms(
    loop: MarginLoop, X: np.ndarray, U: np.ndarray, delta: float, start: LoopStart | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """The two parts of the margin (m), each ``[T+1]``: the dispersion part ``Phi^-1(1 - delta /
    (T+1)) s_t`` and the bias part ``c_b |sum_s G[t, s] Lambda_s|`` (a radial bias ``beta
    Lambda_s n_s`` with one ``|beta| <= c_b`` over the loop's memory), each with the between-node
    rule of the module docstring (neighbouring nodes' largest). From a replan's ``start``
    (:class:`LoopStart`) the quantile is the whole plan's (``T + 1 = start.nodes``) and the bias
    part adds the response to the biases before the replan (``start.mean``)."""
    z = node_quantile(delta, X.shape[0] if start is None else start.nodes)
    # The bias part is c_b |G Lambda| of a plan with a bias, else c_b |mu| (mu = G Lambda
    # without a start, to round-off; with c_b = 0 it is 0): only the first needs G.
    from_G = start is None and loop.error.bias > 0
    Sigma, G, mu = _response(loop, X, U, start, response=from_G)
    s = chance_margin(Sigma, _normals(X), 1.0)
    if from_G:
        Lam = np.maximum(loop.sensor.size(X), loop.cfg.min_Lambda)
        bias = loop.error.bias * np.abs(G @ Lam)
    else:
        bias = loop.error.bias * np.abs(mu)
    return z * _neighbour_max(s), _neighbour_max(bias)


def keepout_margin(
    loop: MarginLoop, X: np.ndarray, U: np.ndarray, delta: float, start: LoopStart | None = None
) -> np.ndarray:
    """Per-node margin ``m_t`` (m), ``[T+1]``: the sum of :func:`margin_terms`."""
    dispersion, bias = margin_terms(loop, X, U, delta, start)
    return dispersion + bias


def chance_tightening(
    loop: MarginLoop,
    radius: float,
    delta: float,
    start: Callable[[], LoopStart | None] = lambda: None,
) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
    """``(X, U) -> [T+1, 1]``: :func:`keepout_margin` over ``d`` (the dimensionless margin of
    :func:`planner.keepout.keepout_constraint`), from the :class:`LoopStart` that ``start()``
    returns at the call (a replan's; ``None``: ``P0`` at node 0)."""
    check_delta(delta)

    def tighten(X: np.ndarray, U: np.ndarray) -> np.ndarray:
        return (keepout_margin(loop, X, U, delta, start()) / radius)[:, None]

    return tighten
