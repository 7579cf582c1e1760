"""Per-state error statistics and the size estimators the envelope is fitted to.

For grid state ``x`` with ``N`` accepted samples of the error ``z_i = p(x) - h(x)`` (``n = 3``
dimensions) and norms ``r_i = ||z_i||``, the statistics are the sample count, the rejection
rate, the mean norm ``d_x = (1/N) sum_i r_i`` (eq:norm), the maximum and quantiles of ``r``.

The size estimators :data:`ESTIMATORS` turn them into the size ``Lambda_hat(x)`` that the
envelope must lie above. Each states what it claims (paper-notes.md section 6 explains why
the paper's formula is not a length):

``paper``
    ``sqrt(d_x / sqrt(n))``, eq:norm and the text after it, kept to reproduce the paper. Its unit
    is sqrt(m); it claims nothing about coverage.
``subgaussian``
    ``2 d_x / sqrt(n)``. If ``z`` is sub-Gaussian with parameter ``sigma = Lambda / 2`` then
    ``E||z|| ~ sigma sqrt(n)``, so this estimates ``Lambda``. A point estimate of a scale: no
    coverage claim (for ``z`` uniform in a ball of radius ``Lambda`` it is ``0.87 Lambda`` on
    average, for ``z`` uniform on the sphere ``1.15 Lambda``).
``max``
    ``max_i r_i``: covers every observed sample. For i.i.d. samples from a continuous
    distribution a new sample at that state exceeds it with probability exactly ``1 / (N + 1)``
    (exchangeability); it is a lower estimate of the support radius.
``quantile``
    the empirical ``quantile_level`` quantile of ``r`` (linear interpolation). About a share
    ``1 - quantile_level`` of samples lie above it; no finite-sample guarantee.
``bound``
    a distribution-free upper confidence bound on the ``bound_level`` quantile ``xi`` of ``r``:
    the ``k``-th smallest norm ``r_(k)`` with the smallest ``k`` such that
    ``P(Bin(N, bound_level) <= k - 1) >= bound_confidence``. Since ``r_(k) < xi`` needs at least
    ``k`` samples below ``xi`` and that count is at most ``Bin(N, bound_level)``,
    ``P(r_(k) < xi) <= P(Bin(N, bound_level) >= k) <= 1 - bound_confidence``. Claim: with
    probability at least ``bound_confidence`` over the ``N`` samples, a new sample at that state
    exceeds the bound with probability at most ``1 - bound_level`` (i.i.d. samples, any
    distribution). It exists only when ``bound_level^N <= 1 - bound_confidence``, i.e.
    ``N >= log(1 - bound_confidence) / log(bound_level)`` (59 for 0.95 and 0.95).
``psi2``
    the sub-Gaussian tail bound ``t = K sqrt(log(2 / alpha))`` (``alpha = psi2_alpha``) with
    ``K`` an upper confidence bound on the Orlicz psi_2 norm ``||r||_psi2 = inf {K > 0 :
    E exp(r^2 / K^2) <= 2}`` of the error norm (:func:`psi2_norm`, :func:`psi2_upper`).
    Inequality (Markov's inequality applied to ``exp(r^2 / K^2)``): for every ``K >=
    ||r||_psi2``, ``P(r > t) <= E exp(r^2 / K^2) exp(-t^2 / K^2) <= 2 exp(-t^2 / K^2)``, which
    is ``alpha`` at ``t = K sqrt(log(2 / alpha))``. Assumptions: the samples of a state are
    i.i.d. and ``r`` is sub-Gaussian (``||r||_psi2 < inf``: tails at most Gaussian). The plug-in
    ``K_N`` (the psi_2 norm of the empirical distribution, the smallest ``K`` with
    ``(1/N) sum_i exp(r_i^2 / K^2) <= 2``) makes the inequality hold exactly for the *observed*
    samples, but it underestimates the true norm when the sample has not seen the tail. The
    estimate of ``K`` therefore costs confidence: ``K`` is the ``psi2_confidence`` percentile of
    ``K_N`` over ``psi2_resamples`` bootstrap resamples of the state's samples (seeded), an
    asymptotic upper confidence bound at level ``psi2_confidence``, not an exact one (no
    distribution-free upper bound on ``E exp(r^2 / K^2)`` exists for unbounded ``r``). Claim,
    under the assumptions and with probability about ``psi2_confidence``: a new sample at that
    state exceeds ``t`` with probability at most ``alpha``. Two facts bound what it costs in
    tightness: ``K_N >= max_i r_i / sqrt(log(2 N))``, so ``t >= max_i r_i`` whenever
    ``N <= 1 / alpha``; and for Gaussian errors (``z ~ N(0, sigma^2 I_3)``) ``||r||_psi2 =
    2.32 sigma`` and ``t = 4.47 sigma`` at ``alpha = 0.05``, 1.60 times the true 95 % quantile
    ``2.80 sigma``. It needs ``N >= 5`` accepted samples per state (fewer samples have fewer
    than 100 distinct bootstrap resamples).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd
from scipy import stats

from convex.options import at_least_one, check_fields, open_unit
from envelope.dataset import STATE_COLUMNS

ERROR_DIM = 3
"""Dimension ``n`` of the error ``z`` (a position)."""

ESTIMATORS: dict[str, str] = {
    "paper": "sqrt(d_x / sqrt(n)) as the paper writes it (unit sqrt(m)); reproduction only, no "
    "coverage claim",
    "subgaussian": "2 d_x / sqrt(n): estimates Lambda for sub-Gaussian errors with sigma = "
    "Lambda/2; a point estimate, no coverage claim",
    "max": "sample maximum of ||z||: covers every observed sample; a new i.i.d. sample exceeds "
    "it with probability 1/(N+1)",
    "quantile": "empirical quantile_level quantile of ||z||: about 1 - quantile_level of samples "
    "above it; no finite-sample guarantee",
    "bound": "order-statistic upper confidence bound on the bound_level quantile of ||z||: with "
    "probability >= bound_confidence a new sample exceeds it with probability <= 1 - bound_level",
    "psi2": "sub-Gaussian tail bound K sqrt(log(2 / psi2_alpha)) with K a bootstrap upper "
    "confidence bound (psi2_confidence) on the psi_2 norm of ||z||: if ||z|| is sub-Gaussian, a "
    "new sample exceeds it with probability <= psi2_alpha",
}

PSI2_MIN_SAMPLES = 5
"""Fewest accepted samples per state for ``psi2``: ``N = 5`` has 126 distinct resamples."""


@dataclass(frozen=True)
class EstimatorSettings:
    """Parameters of the ``quantile``, ``bound`` and ``psi2`` estimators.

    Levels, confidences and ``psi2_alpha`` lie in ``(0, 1)``; ``psi2_resamples >= 1`` bootstrap
    resamples drawn from ``SeedSequence([psi2_seed])``.
    """

    quantile_level: float = 0.95
    bound_level: float = 0.95
    bound_confidence: float = 0.95
    psi2_alpha: float = 0.05
    psi2_confidence: float = 0.95
    psi2_resamples: int = 200
    psi2_seed: int = 0

    def __post_init__(self) -> None:
        levels = (
            "quantile_level",
            "bound_level",
            "bound_confidence",
            "psi2_alpha",
            "psi2_confidence",
        )
        check_fields(self, levels, open_unit, "must lie in (0, 1)")
        check_fields(self, ("psi2_resamples",), at_least_one, "must be at least 1")

    @property
    def bound_min_samples(self) -> int:
        """Smallest ``N`` for which the ``bound`` estimator exists."""
        return math.ceil(math.log(1.0 - self.bound_confidence) / math.log(self.bound_level) - 1e-12)


@dataclass(frozen=True)
class StateStatistics:
    """Statistics of every grid state and the accepted samples behind them.

    Attributes
    ----------
    states : one row per state (``M`` rows, sorted by ``state_index``): ``state_index``,
        ``x0..x5``, ``range_m``, ``sun_angle_rad``, ``n_samples``, ``n_accepted``,
        ``rejection_rate``, ``mean_norm`` (``d_x``), ``max_norm``, ``q50``, ``q90``, ``q99``, and
        ``L_<name>`` for each requested estimator.
    sample_state : ``[S]`` row of ``states`` of each accepted sample.
    sample_norm : ``[S]`` its ``||z||``.
    """

    states: pd.DataFrame
    sample_state: np.ndarray
    sample_norm: np.ndarray

    def sizes(self, estimator: str) -> np.ndarray:
        """``[M]`` the estimated sizes ``L`` of one estimator."""
        return self.states[f"L_{estimator}"].to_numpy()

    def X(self) -> np.ndarray:
        """``[M, 6]`` the grid states."""
        return self.states[list(STATE_COLUMNS)].to_numpy(dtype=float)


def _sorted_quantile(r: np.ndarray, start: np.ndarray, n: np.ndarray, level: float) -> np.ndarray:
    """Linear-interpolation quantile of each group of the group-wise sorted ``r``."""
    pos = (n - 1) * level
    lo = np.floor(pos).astype(np.int64)
    hi = np.minimum(lo + 1, n - 1)
    frac = pos - lo
    return (1 - frac) * r[start + lo] + frac * r[start + hi]


def order_statistic_rank(n: np.ndarray, level: float, confidence: float) -> np.ndarray:
    """Smallest ``k`` with ``P(Bin(n, level) <= k - 1) >= confidence``, per ``n: [M]``.

    Values above ``n`` mean that no order statistic of ``n`` samples gives the bound.
    """
    return stats.binom.ppf(confidence, n, level).astype(np.int64) + 1


def psi2_norm(r: np.ndarray, group: np.ndarray, n_groups: int, iters: int = 60) -> np.ndarray:
    """Empirical psi_2 norm per group: the smallest ``K`` with mean ``exp(r^2 / K^2) <= 2``.

    Parameters
    ----------
    r : ``[S]`` non-negative samples; group : ``[S]`` group of each in ``0..n_groups - 1``
        (every group non-empty).

    Returns
    -------
    K : ``[n_groups]``. Solved for ``s = 1 / K^2`` by Newton's method on the convex, increasing
    ``g(s) = mean exp(s r^2) - 2`` from ``s_0 = log(2 N) / max r^2`` (where ``g >= 0``), so the
    iterates decrease monotonically to the root and never overflow (``s r^2 <= log(2 N)``). A
    group of zeros has ``K = 0``.
    """
    r2 = np.asarray(r, dtype=float) ** 2
    n = np.bincount(group, minlength=n_groups).astype(float)
    top = np.zeros(n_groups)
    np.maximum.at(top, group, r2)
    zero = top == 0.0
    s = np.log(2.0 * n) / np.where(zero, 1.0, top)
    for _ in range(iters):
        e = np.exp(s[group] * r2)
        g = np.bincount(group, weights=e, minlength=n_groups) / n - 2.0
        dg = np.bincount(group, weights=e * r2, minlength=n_groups) / n
        step = np.where(dg > 0, g / np.where(dg > 0, dg, 1.0), 0.0)
        s = s - step
        if np.all(np.abs(step) <= 1e-13 * s):
            break
    return np.where(zero, 0.0, 1.0 / np.sqrt(np.where(zero, 1.0, s)))


def psi2_upper(
    r: np.ndarray,
    start: np.ndarray,
    n: np.ndarray,
    confidence: float,
    resamples: int,
    seed: int,
) -> np.ndarray:
    """Bootstrap upper confidence bound on the psi_2 norm of each state's norms.

    ``r: [S]`` norms sorted by state, ``start, n: [M]`` first row and count of each state. The
    ``confidence`` percentile of :func:`psi2_norm` over ``resamples`` resamples (with
    replacement, ``n_m`` draws each) of every state; returns ``[M]``.
    """
    M = n.size
    rng = np.random.default_rng(np.random.SeedSequence([seed]))
    group = np.repeat(np.arange(M), n)
    K = np.empty((resamples, M))
    for b in range(resamples):
        pick = start[group] + np.floor(rng.uniform(size=group.size) * n[group]).astype(np.int64)
        K[b] = psi2_norm(r[pick], group, M)
    return np.quantile(K, confidence, axis=0, method="higher")


def psi2_tail_size(K: np.ndarray, alpha: float) -> np.ndarray:
    """Sub-Gaussian tail bound ``t = K sqrt(log(2 / alpha))`` (``P(r > t) <= alpha``)."""
    if not 0.0 < alpha < 1.0:
        raise ValueError(f"alpha must lie in (0, 1), got {alpha}")
    return np.asarray(K, dtype=float) * math.sqrt(math.log(2.0 / alpha))


def state_statistics(
    frame: pd.DataFrame,
    estimators: Sequence[str],
    settings: EstimatorSettings | None = None,
) -> StateStatistics:
    """Per-state statistics and size estimates from a validated sample frame.

    Parameters
    ----------
    frame : the rows of :class:`envelope.dataset.MeasurementDataset` (every state has at least
        one accepted sample).
    estimators : names from :data:`ESTIMATORS`.
    settings : parameters of ``quantile`` and ``bound``.

    Raises
    ------
    ValueError
        For an unknown estimator, or ``bound`` or ``psi2`` at a state with too few accepted
        samples (the message names the state).
    """
    settings = settings or EstimatorSettings()
    unknown = [e for e in estimators if e not in ESTIMATORS]
    if unknown:
        raise ValueError(f"unknown estimator '{unknown[0]}' (known: {', '.join(ESTIMATORS)})")
    firsts = frame.groupby("state_index", sort=True).first()
    states = firsts[[*STATE_COLUMNS, "range_m", "sun_angle_rad"]].reset_index()
    index = states["state_index"].to_numpy()
    pos_all = np.searchsorted(index, frame["state_index"].to_numpy())
    ok = frame["ok"].to_numpy(dtype=bool)
    M = len(states)
    n_samples = np.bincount(pos_all, minlength=M)
    pos = pos_all[ok]
    r = frame["z_norm"].to_numpy(dtype=float)[ok]
    order = np.lexsort((r, pos))
    pos, r = pos[order], r[order]
    n = np.bincount(pos, minlength=M)
    if np.any(n == 0):
        raise ValueError(f"state {index[np.argmax(n == 0)]} has no accepted samples")
    start = np.concatenate([[0], np.cumsum(n)[:-1]])
    mean = np.bincount(pos, weights=r, minlength=M) / n
    states["n_samples"] = n_samples
    states["n_accepted"] = n
    states["rejection_rate"] = 1.0 - n / n_samples
    states["mean_norm"] = mean
    states["max_norm"] = r[start + n - 1]
    for level in (0.5, 0.9, 0.99):
        states[f"q{round(100 * level)}"] = _sorted_quantile(r, start, n, level)
    for name in estimators:
        if name == "paper":
            L = np.sqrt(mean / math.sqrt(ERROR_DIM))
        elif name == "subgaussian":
            L = 2.0 * mean / math.sqrt(ERROR_DIM)
        elif name == "max":
            L = r[start + n - 1]
        elif name == "psi2":
            short = n < PSI2_MIN_SAMPLES
            if short.any():
                raise ValueError(
                    f"estimator psi2 needs at least {PSI2_MIN_SAMPLES} accepted samples per "
                    f"state; state {index[np.argmax(short)]} has {n[np.argmax(short)]}"
                )
            K = psi2_upper(
                r,
                start,
                n,
                settings.psi2_confidence,
                settings.psi2_resamples,
                settings.psi2_seed,
            )
            states["psi2_K"] = K
            L = psi2_tail_size(K, settings.psi2_alpha)
        elif name == "quantile":
            L = _sorted_quantile(r, start, n, settings.quantile_level)
        else:
            k = order_statistic_rank(n, settings.bound_level, settings.bound_confidence)
            short = k > n
            if short.any():
                raise ValueError(
                    f"estimator bound needs at least {settings.bound_min_samples} accepted samples "
                    f"per state (bound_level={settings.bound_level}, bound_confidence="
                    f"{settings.bound_confidence}); state {index[np.argmax(short)]} has "
                    f"{n[np.argmax(short)]}"
                )
            L = r[start + k - 1]
        states[f"L_{name}"] = L
    return StateStatistics(states=states, sample_state=pos, sample_norm=r)


def per_state_quantile(stats: StateStatistics, level: float) -> np.ndarray:
    """``[M]`` the empirical ``level`` quantile of ``||z||`` at each state (linear interpolation).

    ``level`` in ``(0, 1)``; the accepted samples of ``stats`` are sorted by state and norm.
    """
    if not 0.0 < level < 1.0:
        raise ValueError(f"level must lie in (0, 1), got {level}")
    n = np.bincount(stats.sample_state, minlength=len(stats.states))
    start = np.concatenate([[0], np.cumsum(n)[:-1]])
    return _sorted_quantile(stats.sample_norm, start, n, level)
