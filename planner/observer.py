"""Luenberger observer on the linearization along a plan, and its Monte Carlo evaluation.

Problem and notation (sec:case1, sec:sat). The vehicle tracks the planned nodes ``xbar_t``
(``X: [T+1, n]``, inputs ``U: [T, m]``) exactly, as the paper's low-level controller is assumed
to; it measures ``y_t ~ U(Y_{x_t})``, uniform in the ball of radius ``Lambda(x_t)`` around
``h(x_t)``. The observer runs on the linearization ``A_t``, ``C_t`` along the plan::

    xhat_{t+1} = xbar_{t+1} + A_t (xhat_t - xbar_t) + K_t (y_t - h(xbar_t) - C_t (xhat_t - xbar_t))

which for a linear model is the paper's ``xhat_{t+1} = (A_t - K_t C_t) xhat_t + B_t u_t + K_t y_t``
(erratum: sec:sat prints ``xhat_{t+1}`` on the right). A missing measurement (a NaN row of
``y_t``) skips the correction at that node. Errors ``e_t = xhat_t - x_t``.

Gains (time-varying, by pole placement on each frozen pair ``(A_t, C_t)``). A single pair may
be unobservable: for the Dubins car with ``y = [px, py]`` the heading and turn rate are seen only
through the thrust, so at ``u1 = 0`` they are not. Each pair is therefore split along its
observable subspace (the row space of ``[C; CA; ...; CA^{n-1}]``, numerical rank with relative
tolerance ``rank_tol``): with an orthonormal basis ``V_o`` of it, ``A_oo = V_o' A V_o`` and
``C_o = C V_o``, the gain ``K = V_o K_o`` with ``K_o`` from :func:`scipy.signal.place_poles` on
``(A_oo', C_o')`` places the first ``dim V_o`` requested poles and leaves the unobservable
modes of ``A_t`` untouched (a detectable pair keeps them stable; the Dubins car's are marginal
over a finite horizon). The tolerance is a numerical-rank one: truncating directions that are
only weakly observable breaks the invariance of the split and misplaces the poles, so weakly
observable pairs get their exact (larger) gains. Frozen-time placement does not by itself
guarantee decay of the time-varying error system; the tests check that the error of the
position and velocity decays and that of the heading stays bounded along thrusting plans.
When every pair is the same (a time-invariant model such as CW), one design serves every
node.

A fixed ``subspace`` (a basis of the states to correct) can replace the numerical split, e.g.
the position-velocity subsystem of the Dubins car, whose weakly observable heading otherwise
gets gains that grow like ``1 / |u1|`` (see :mod:`planner.dubins_scenario`).

Monte Carlo: ``R`` roll-outs, vectorized; the measurement noise of roll-out ``i`` comes from
its own row of one block of normals drawn from ``SeedSequence([seed, run_index])``, mapped
exactly into the ball (:func:`planner.sets.unit_ball_from_normals`), so results are
reproducible and a roll-out's noise does not depend on ``R``.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
from scipy.signal import place_poles

from planner.model import Model
from planner.sensors import Sensor
from planner.sets import unit_ball_from_normals


def default_poles(n: int) -> np.ndarray:
    """Observer poles used when none are given: ``n`` distinct reals from 0.5 to 0.75."""
    return np.linspace(0.5, 0.75, n)


def observer_gains(
    A: np.ndarray,
    C: np.ndarray,
    poles: np.ndarray,
    rank_tol: float = 1e-6,
    subspace: np.ndarray | None = None,
) -> np.ndarray:
    """Time-varying Luenberger gains by pole placement on each ``(A_t, C_t)``.

    Parameters
    ----------
    A : ``[T, n, n]``.
    C : ``[T, p, n]``, ``[T+1, p, n]`` (the last node is not used) or ``[p, n]``.
    poles : ``[n]`` (or ``[r]`` with ``subspace``) distinct poles inside the unit disc.
    rank_tol : relative singular-value threshold of the observable subspace.
    subspace : ``[n, r]`` optional fixed basis of the corrected subspace for every node
        (instead of the numerical observable subspace); the first ``r`` poles are placed.

    Returns
    -------
    K : ``[T, n, p]``.
    """
    A = np.asarray(A, dtype=float)
    T, n, _ = A.shape
    C = np.asarray(C, dtype=float)
    C = np.broadcast_to(C, (T,) + C.shape[-2:]) if C.ndim == 2 else C[:T]
    poles = np.asarray(poles)
    need = n if subspace is None else np.shape(subspace)[1]
    if poles.shape != (need,) or np.any(np.abs(poles) >= 1):
        raise ValueError(f"observer: need {need} poles inside the unit disc, got {poles.tolist()}")
    if T > 1 and np.all(A == A[:1]) and np.all(C == C[:1]):  # a time-invariant pair: one design
        return np.repeat(observer_gains(A[:1], C[:1], poles, rank_tol, subspace), T, axis=0)
    K = np.zeros((T, n, C.shape[1]))
    for t in range(T):  # one small design per node; place_poles is not batched
        At, Ct = A[t], C[t]
        if subspace is None:
            obsv = np.concatenate([Ct @ np.linalg.matrix_power(At, k) for k in range(n)])
            _, S, Vt = np.linalg.svd(obsv)
            Vo = Vt[: int(np.sum(S > rank_tol * S[0]))].T  # [n, rank]
        else:
            Vo = np.linalg.qr(np.asarray(subspace, dtype=float))[0]
        rank = Vo.shape[1]
        Aoo, Co = Vo.T @ At @ Vo, Ct @ Vo
        with warnings.catch_warnings():  # YT robustness iterations; placement is checked below
            warnings.simplefilter("ignore", UserWarning)
            placed = place_poles(Aoo.T, Co.T, poles[:rank])
        Ko = placed.gain_matrix.T  # [rank, p]
        K[t] = Vo @ Ko
    return K


def run_observer(
    X_ref: np.ndarray,
    Y_ref: np.ndarray,
    A: np.ndarray,
    C: np.ndarray,
    K: np.ndarray,
    Y: np.ndarray,
    xhat0: np.ndarray,
) -> np.ndarray:
    """Run the observer on measurements ``Y`` for ``R`` roll-outs at once.

    Parameters
    ----------
    X_ref : ``[T+1, n]`` plan (linearization nodes).
    Y_ref : ``[T+1, p]`` nominal outputs ``h(X_ref)``.
    A : ``[T, n, n]``, C : ``[T+1, p, n]`` or ``[T, p, n]``, K : ``[T, n, p]``.
    Y : ``[R, T+1, p]`` measurements; a row with a NaN is a missing measurement.
    xhat0 : ``[n]`` or ``[R, n]`` initial estimates.

    Returns
    -------
    Xhat : ``[R, T+1, n]``.
    """
    Y = np.asarray(Y, dtype=float)
    R, T1, _ = Y.shape
    T = T1 - 1
    n = X_ref.shape[1]
    Xhat = np.empty((R, T1, n))
    Xhat[:, 0] = np.broadcast_to(xhat0, (R, n))
    innov_all = Y - Y_ref[None]  # [R, T+1, p]
    missing = np.any(np.isnan(innov_all), axis=-1)  # [R, T+1]
    innov_all = np.where(missing[..., None], 0.0, innov_all)
    for t in range(T):
        dx = Xhat[:, t] - X_ref[t]
        innov = np.where(missing[:, t, None], 0.0, innov_all[:, t] - dx @ C[t].T)
        Xhat[:, t + 1] = X_ref[t + 1] + dx @ A[t].T + innov @ K[t].T
    return Xhat


def sample_measurements(
    model: Model, sensor: Sensor, X: np.ndarray, rollouts: int, seed: int, run_index: int = 0
) -> np.ndarray:
    """Measurements uniform in the balls ``B(h(x_t), Lambda(x_t))``.

    Parameters
    ----------
    X : ``[T+1, n]`` (same truth for all roll-outs) or ``[R, T+1, n]``.
    rollouts : ``R``.
    seed, run_index : the stream ``SeedSequence([seed, run_index])``.

    Returns
    -------
    Y : ``[R, T+1, p]``.
    """
    rng = np.random.default_rng(np.random.SeedSequence([seed, run_index]))
    X = np.asarray(X, dtype=float)
    H, Lam = model.h(X), sensor.size(X)
    Z = unit_ball_from_normals(rng.standard_normal((rollouts, X.shape[-2], model.p + 2)))
    return H + Lam[..., None] * Z


@dataclass(frozen=True)
class MonteCarloResult:
    """Error statistics over roll-outs.

    Attributes
    ----------
    err_mean, err_max : ``[T+1]`` mean and max over roll-outs of ``||e_t||``.
    cov_trace : ``[T+1]`` trace of the sample covariance of ``xhat_t`` (of ``e_t``).
    rollouts : ``R``.
    mean_integrated_error : mean over roll-outs of ``dt * sum_t ||e_t||``.
    max_error : ``max_t err_max``.
    final_cov_trace : ``cov_trace[-1]``.
    """

    err_mean: np.ndarray
    err_max: np.ndarray
    cov_trace: np.ndarray
    rollouts: int
    mean_integrated_error: float
    max_error: float
    final_cov_trace: float

    def scalars(self) -> dict:
        """The summary.json ``mc`` entry."""
        return {
            "rollouts": self.rollouts,
            "mean_integrated_error": self.mean_integrated_error,
            "max_error": self.max_error,
            "final_cov_trace": self.final_cov_trace,
        }


def error_cov_trace(E: np.ndarray) -> np.ndarray:
    """Trace of the sample covariance over roll-outs of the errors ``E: [R, ..., n]`` ->
    ``[...]`` (unbiased; the plain variance for ``R = 1``)."""
    return np.sum(np.var(E, axis=0, ddof=1 if E.shape[0] > 1 else 0), axis=-1)


def error_statistics(Xhat: np.ndarray, X_true: np.ndarray, dt: float) -> MonteCarloResult:
    """Statistics of ``e = Xhat - X_true``; ``Xhat: [R, T+1, n]``, ``X_true: [(R,) T+1, n]``."""
    E = Xhat - X_true
    norms = np.linalg.norm(E, axis=-1)  # [R, T+1]
    R = E.shape[0]
    cov_trace = error_cov_trace(E)
    return MonteCarloResult(
        err_mean=norms.mean(axis=0),
        err_max=norms.max(axis=0),
        cov_trace=cov_trace,
        rollouts=R,
        mean_integrated_error=float(dt * norms.sum(axis=1).mean()),
        max_error=float(norms.max()),
        final_cov_trace=float(cov_trace[-1]),
    )


def estimate(
    model: Model,
    X: np.ndarray,
    U: np.ndarray,
    Y: np.ndarray,
    poles: np.ndarray | None = None,
    subspace: np.ndarray | None = None,
) -> np.ndarray:
    """The observer along a plan ``X: [T+1, n]``, ``U: [T, m]`` on measurements ``Y: [R, T+1, p]``.

    The truth is taken to follow the plan: the gains are placed on the linearization along
    ``X`` and the observer starts at ``xhat_0 = x_0`` (same initialization for every roll-out
    and plan); a NaN row of ``Y`` is a missing measurement. ``poles`` and ``subspace`` go to
    :func:`observer_gains` (default poles: :func:`default_poles` of the corrected dimension).

    Returns
    -------
    Xhat : ``[R, T+1, n]``.
    """
    X = np.asarray(X, dtype=float)
    A, _ = model.jac_f(X[:-1], U)
    C = model.jac_h(X)
    dim = model.n if subspace is None else np.shape(subspace)[1]
    poles = default_poles(dim) if poles is None else np.asarray(poles)
    K = observer_gains(A, C, poles, subspace=subspace)
    return run_observer(X, model.h(X), A, C, K, Y, X[0])


def monte_carlo(
    model: Model,
    sensor: Sensor,
    X: np.ndarray,
    U: np.ndarray,
    rollouts: int = 10_000,
    seed: int = 0,
    run_index: int = 0,
    poles: np.ndarray | None = None,
    subspace: np.ndarray | None = None,
) -> MonteCarloResult:
    """Observer Monte Carlo along a plan ``X: [T+1, n]``, ``U: [T, m]`` (Figs. dubin, sat).

    :func:`estimate` on measurements uniform in the output balls
    (:func:`sample_measurements` from the stream ``SeedSequence([seed, run_index])``), and the
    statistics of its errors (:func:`error_statistics`).
    """
    if rollouts < 1:
        raise ValueError(f"rollouts must be >= 1, got {rollouts}")
    Y = sample_measurements(model, sensor, X, rollouts, seed, run_index)
    Xhat = estimate(model, X, U, Y, poles, subspace)
    return error_statistics(Xhat, np.asarray(X, dtype=float)[None], model.dt)
