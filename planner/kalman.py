"""Kalman filter with the measurement covariance from the sensor envelope, and innovation gating.

Problem and notation. Linear model ``x_{t+1} = A x_t + B (u_t + w_t)``, ``y_t = C x_t + z_t``
(``C = [I_3, 0]``, ``y`` the measured position), for ``R`` roll-outs at once: estimates
``xhat: [R, n]``, covariances ``P: [R, n, n]``.

Measurement covariance from the envelope (sec:model). The sensor model of the paper is
``y ~ U(B(h(x), Lambda(x)))``, uniform in the ball of radius ``Lambda`` in ``R^3``. The radius
``r = ||z||`` of a uniform point in a 3-ball has density ``3 r^2 / Lambda^3``, so
``E ||z||^2 = 3 Lambda^2 / 5`` and, by symmetry, ``cov(z) = (Lambda^2 / 5) I_3``
(:func:`ball_covariance`). The filter evaluates ``Lambda`` at the *predicted* state (the true
state is unknown), floored at ``min_Lambda`` so that an extrapolated envelope near zero cannot
make the filter trust a measurement absolutely. With this ``R_t`` the filter is the best linear
estimator for the uniform-ball sensor, so its covariance is the actual error covariance and the
normalized estimation error squared ``NEES = e' P^-1 e`` (``e = xhat - x``) averages ``n``.

Innovation gating. With ``nu = y - C xpred`` and ``S = C P_pred C' + R_t`` (the predicted
covariance plus the envelope's), the normalized innovation ``d^2 = nu' S^-1 nu`` is compared
with ``chi2_3^-1(gate_probability)`` (:func:`gate_threshold`; default probability 0.999,
threshold 16.27): a Gaussian innovation of this covariance exceeds it with probability 1e-3.
For a perfectly known prediction (``P_pred -> 0``) the gate accepts ``||nu|| <= 1.80 Lambda``,
while a uniform-ball measurement has ``||nu|| <= Lambda`` (``d^2 <= 5``): only measurements far
outside the predicted set are gated. A gated measurement is treated as missing (no correction)
and counted; so is a NaN row (a measurement the sensor rejected).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.stats import chi2

DEFAULT_GATE_PROBABILITY = 0.999


def ball_covariance(Lambda: np.ndarray, p: int = 3) -> np.ndarray:
    """Per-axis variance ``Lambda^2 / (p + 2)`` of a point uniform in a ``p``-ball (``[...]``).

    For ``p = 3``: ``Lambda^2 / 5`` (module docstring).
    """
    return np.asarray(Lambda, dtype=float) ** 2 / (p + 2)


def gate_threshold(probability: float, p: int = 3) -> float:
    """The gate on ``d^2 = nu' S^-1 nu``: the ``probability`` quantile of chi-square, ``p`` dof."""
    if not 0.0 < probability < 1.0:
        raise ValueError(f"gate_probability must lie in (0, 1), got {probability}")
    return float(chi2.ppf(probability, p))


def predict(
    xhat: np.ndarray, P: np.ndarray, A: np.ndarray, B: np.ndarray, U: np.ndarray, W: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Time update: ``xhat: [R, n]``, ``P: [R, n, n]``, commands ``U: [R, m]``, process
    covariance ``W: [R, n, n]`` (or ``[n, n]``) -> predicted ``xhat``, ``P``."""
    x = xhat @ A.T + U @ B.T
    Pp = A @ P @ A.T + W
    return x, 0.5 * (Pp + np.swapaxes(Pp, -1, -2))


@dataclass(frozen=True)
class Update:
    """Outcome of one measurement update for ``R`` roll-outs.

    Attributes
    ----------
    xhat : ``[R, n]``, P : ``[R, n, n]`` posterior (equal to the prediction where not used).
    d2 : ``[R]`` normalized innovation squared (NaN where the measurement is missing).
    used : ``[R]`` the measurement corrected the state.
    gated : ``[R]`` present but rejected by the gate.
    """

    xhat: np.ndarray
    P: np.ndarray
    d2: np.ndarray
    used: np.ndarray
    gated: np.ndarray


def update(
    xhat: np.ndarray,
    P: np.ndarray,
    C: np.ndarray,
    Y: np.ndarray,
    meas_var: np.ndarray,
    gate: float | None,
) -> Update:
    """Measurement update with gating (module docstring).

    Parameters
    ----------
    xhat : ``[R, n]`` predicted estimates; P : ``[R, n, n]`` predicted covariances.
    C : ``[p, n]``.
    Y : ``[R, p]`` measurements, a NaN row is missing.
    meas_var : ``[R]`` per-axis variance of an isotropic measurement noise (e.g.
        :func:`ball_covariance`), or ``[R, p, p]`` its covariance.
    gate : threshold on ``d^2`` or ``None`` (no gating).
    """
    R, p = Y.shape
    present = ~np.isnan(Y).any(axis=-1)
    nu = np.where(present[:, None], Y - xhat @ C.T, 0.0)  # [R, p]
    PCt = P @ C.T  # [R, n, p]
    Rz = meas_var[:, None, None] * np.eye(p) if meas_var.ndim == 1 else meas_var  # [R, p, p]
    S = C @ PCt + Rz  # [R, p, p]
    Sinv_nu = np.linalg.solve(S, nu[..., None])[..., 0]
    d2 = np.where(present, np.sum(nu * Sinv_nu, axis=-1), np.nan)
    gated = present & (d2 > gate) if gate is not None else np.zeros(R, dtype=bool)
    used = present & ~gated
    gain = np.swapaxes(np.linalg.solve(S, np.swapaxes(PCt, -1, -2)), -1, -2)  # [R, n, p]
    x_new = xhat + np.einsum("rnp,rp->rn", gain, nu)
    IKC = np.eye(P.shape[-1]) - gain @ C
    # Joseph form: PSD for any gain, exact for the optimal one.
    if meas_var.ndim == 1:
        P_new = IKC @ P @ np.swapaxes(IKC, -1, -2) + meas_var[:, None, None] * (
            gain @ np.swapaxes(gain, -1, -2)
        )
    else:
        P_new = IKC @ P @ np.swapaxes(IKC, -1, -2) + gain @ Rz @ np.swapaxes(gain, -1, -2)
    P_new = 0.5 * (P_new + np.swapaxes(P_new, -1, -2))
    return Update(
        xhat=np.where(used[:, None], x_new, xhat),
        P=np.where(used[:, None, None], P_new, P),
        d2=d2,
        used=used,
        gated=gated,
    )


def nees(E: np.ndarray, P: np.ndarray) -> np.ndarray:
    """``e' P^-1 e`` for ``E: [..., n]``, ``P: [..., n, n]``; NaN where ``P`` is singular.

    A Cholesky factorization of the whole stack when every ``P`` is positive definite (the
    usual case), otherwise an eigendecomposition that marks the singular ones.
    """
    try:
        np.linalg.cholesky(P)
        return np.sum(E * np.linalg.solve(P, E[..., None])[..., 0], axis=-1)
    except np.linalg.LinAlgError:
        pass
    w, V = np.linalg.eigh(P)
    tol = 1e-12 * np.maximum(w[..., -1:], 1e-300)
    ok = np.all(w > tol, axis=-1)
    proj = np.einsum("...ij,...i->...j", V, E)
    value = np.sum(proj**2 / np.where(w > tol, w, 1.0), axis=-1)
    return np.where(ok, value, np.nan)


def nees_band(runs: int, n: int, level: float = 0.95) -> tuple[float, float]:
    """Two-sided ``level`` band of the average NEES over ``runs`` independent roll-outs.

    ``runs * mean NEES ~ chi2(runs * n)`` for a consistent filter (Bar-Shalom et al., 2001,
    sec. 5.4.2).
    """
    lo, hi = chi2.ppf([(1 - level) / 2, (1 + level) / 2], runs * n)
    return float(lo / runs), float(hi / runs)
