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
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd
from scipy import stats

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
}


@dataclass(frozen=True)
class EstimatorSettings:
    """Parameters of the ``quantile`` and ``bound`` estimators (all in ``(0, 1)``)."""

    quantile_level: float = 0.95
    bound_level: float = 0.95
    bound_confidence: float = 0.95

    def __post_init__(self) -> None:
        for name in ("quantile_level", "bound_level", "bound_confidence"):
            value = getattr(self, name)
            if not 0.0 < value < 1.0:
                raise ValueError(f"{name} must lie in (0, 1), got {value}")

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
        For an unknown estimator, or ``bound`` at a state with too few accepted samples.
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
