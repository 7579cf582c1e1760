"""Diagnostics of a fitted envelope: validity, coverage, tightness, and lp against lsq.

For an envelope ``Lambda`` and states with estimated sizes ``L`` (one estimator):

- ``max_violation``: ``max_i max(L_i - Lambda(x_i), 0)`` on the training states (0 for a valid
  upper envelope);
- ``coverage_train`` / ``coverage_holdout``: the share of training / held-out states whose
  estimated size lies under the envelope, ``Lambda(x_i) >= L_i``;
- ``sample_coverage_train`` / ``sample_coverage_holdout``: the share of the individual accepted
  samples whose error norm lies under the envelope of their state, ``||z|| <= Lambda(x)``.
  This is what a planner that treats ``Lambda`` as the error bound relies on, and what tells
  the estimators apart;
- ``mean_gap_*``: tightness, the mean of ``Lambda(x_i) - L_i``;
- ``min_eig_Q``: smallest eigenvalue of ``Q`` (``>= 0``: convex).

For a calibrated envelope, :func:`coverage_report` gives the sample coverage with its exact
(Clopper-Pearson) interval and the looseness ``mean Lambda(x) / q_x``, ``q_x`` the per-state
empirical quantile at the promised level.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from scipy import stats

from envelope.fit import EnvelopeFit


def holdout_split(M: int, holdout: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Random split of ``M`` states into sorted training and held-out indices.

    ``round(holdout * M)`` states are held out, drawn with ``SeedSequence([seed])``.
    """
    n_hold = int(round(holdout * M))
    perm = np.random.default_rng(np.random.SeedSequence([seed])).permutation(M)
    return np.sort(perm[n_hold:]), np.sort(perm[:n_hold])


def _sample_coverage(
    Lam: np.ndarray, rows: np.ndarray, sample_state: np.ndarray, sample_norm: np.ndarray
) -> float | None:
    """Share of the samples of the states ``rows`` with ``||z|| <= Lambda`` of their state."""
    where = np.full(Lam.size, False)
    where[rows] = True
    mask = where[sample_state]
    if not mask.any():
        return None
    return float(np.mean(sample_norm[mask] <= Lam[sample_state[mask]]))


def envelope_diagnostics(
    fit: EnvelopeFit,
    X: np.ndarray,
    L: np.ndarray,
    train: np.ndarray,
    holdout: np.ndarray,
    sample_state: np.ndarray,
    sample_norm: np.ndarray,
) -> dict[str, Any]:
    """Diagnostics of ``fit`` over all states ``X: [M, n]`` with sizes ``L: [M]``.

    ``train``, ``holdout``: index arrays into the states; ``sample_state: [S]`` (the state of
    each accepted sample) and ``sample_norm: [S]`` (its ``||z||``).
    """
    Lam = fit(X)
    gap = Lam - L
    out: dict[str, Any] = {
        "objective": fit.objective,
        "max_violation": float(max(-gap[train].min(), 0.0)) + 0.0,
        "min_eig_Q": float(np.linalg.eigvalsh(fit.Q)[0]),
        "n_points": int(train.size),
        "n_holdout": int(holdout.size),
        "n_active": int(fit.active.size),
        "coverage_train": float(np.mean(gap[train] >= 0)),
        "coverage_holdout": float(np.mean(gap[holdout] >= 0)) if holdout.size else None,
        "sample_coverage_train": _sample_coverage(Lam, train, sample_state, sample_norm),
        "sample_coverage_holdout": _sample_coverage(Lam, holdout, sample_state, sample_norm),
        "mean_gap_train": float(gap[train].mean()),
        "mean_gap_holdout": float(gap[holdout].mean()) if holdout.size else None,
        "max_gap_train": float(gap[train].max()),
        "coords": [f"x{k}" for k in fit.coords],
        "dropped_coords": [f"x{k}" for k in fit.dropped],
    }
    return out | fit.info


def compare_forms(fits: dict[str, EnvelopeFit], X: np.ndarray, L: np.ndarray) -> dict[str, Any]:
    """Both forms' criteria on the same training data ``X: [M, n]``, ``L: [M]``.

    For each form: the total gap (the lp objective), the sum of squared gaps (the lsq
    objective), the mean and largest gap, and the smallest eigenvalue of ``Q``; and the
    largest difference between the two envelopes on the training states.
    """
    out: dict[str, Any] = {}
    values = {}
    for form, fit in fits.items():
        gap = fit(X) - L
        values[form] = gap + L
        out[form] = {
            "total_gap": float(gap.sum()),
            "sum_squared_gap": float(np.sum(gap**2)),
            "mean_gap": float(gap.mean()),
            "max_gap": float(gap.max()),
            "min_eig_Q": float(np.linalg.eigvalsh(fit.Q)[0]),
            "seconds": fit.info["seconds"],
        }
    if len(values) == 2:
        a, b = values.values()
        out["max_abs_difference"] = float(np.max(np.abs(a - b)))
    return out


def clopper_pearson(k: int, n: int, level: float = 0.95) -> tuple[float, float]:
    """Exact two-sided ``level`` interval of a binomial share ``k / n`` (``n >= 1``)."""
    a = (1.0 - level) / 2.0
    lo = float(stats.beta.ppf(a, k, n - k + 1)) if k > 0 else 0.0
    hi = float(stats.beta.ppf(1.0 - a, k + 1, n - k)) if k < n else 1.0
    return lo, hi


def coverage_report(
    Lam: np.ndarray,
    rows: np.ndarray,
    q: np.ndarray,
    sample_state: np.ndarray,
    sample_norm: np.ndarray,
) -> dict[str, Any]:
    """Sample coverage and looseness of ``Lam: [M]`` over the states ``rows``.

    ``q: [M]`` the per-state empirical quantile at the promised level; ``sample_state,
    sample_norm: [S]`` the accepted samples. Returns ``n_states``, ``n_samples``,
    ``sample_coverage`` with its 95 % Clopper-Pearson interval ``coverage_ci``,
    ``state_weighted_coverage`` (the mean over states of their share inside: the quantity the
    conformal guarantee is about),
    ``mean_ratio`` (mean of ``Lambda(x) / q_x``), ``median_ratio``, and ``min_lambda``.
    """
    where = np.zeros(Lam.size, dtype=bool)
    where[rows] = True
    mask = where[sample_state]
    hit = sample_norm[mask] <= Lam[sample_state[mask]]
    inside = int(np.sum(hit))
    n = int(mask.sum())
    ratio = Lam[rows] / q[rows]
    per_state = np.bincount(sample_state[mask], weights=hit, minlength=Lam.size)
    count = np.bincount(sample_state[mask], minlength=Lam.size)
    seen = count > 0
    return {
        "n_states": int(np.asarray(rows).size),
        "n_samples": n,
        "sample_coverage": inside / n if n else None,
        "coverage_ci": clopper_pearson(inside, n) if n else None,
        "state_weighted_coverage": float(np.mean(per_state[seen] / count[seen])) if n else None,
        "mean_ratio": float(np.mean(ratio)),
        "median_ratio": float(np.median(ratio)),
        "min_lambda": float(np.min(Lam[rows])),
    }
