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
"""

from __future__ import annotations

from typing import Any

import numpy as np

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
