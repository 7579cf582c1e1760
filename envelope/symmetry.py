"""Declared mirror symmetries of the sensor, imposed on the envelope fit and checked in the data.

A mirror in axis ``a`` of the Hill frame maps the state ``x = [p, v]`` to ``R x``, with ``R`` the
diagonal of signs that flips ``p_a`` and ``v_a`` (``x``: coordinates 0 and 3, ``y``: 1 and 4,
``z``: 2 and 5). When the scene is symmetric under it (e.g. ``z`` with the Sun in the x-y plane
and a target symmetric in z), the error distribution at ``R x`` is that at ``x`` mirrored, so
the size is mirror-invariant: ``Lambda(R x) = Lambda(x)``. Declared axes compose (``R`` is the
product).

For ``Lambda(x) = x' Q x + b' x + c`` invariance means ``R Q R = Q`` and ``R b = b``: the entries
``Q_ij`` with ``sign_i sign_j = -1`` and ``b_i`` with ``sign_i = -1`` vanish. In the feature
vector of :mod:`envelope.features` these are the coefficients of the *odd* monomials
(:func:`odd_features`), which the fit fixes at zero; standardization keeps the flipped
coordinates uncentred (``mu_i = 0``) so that the condition reads the same in standardized
coordinates.

What the data say: for every state whose mirror image is also a grid state, the log-ratio of the
per-state sizes ``log L(x) - log L(R x)`` (:func:`data_asymmetry`: the largest and median absolute
value and the two-sided Wilcoxon signed-rank p-value of a systematic difference), against the
fit's largest relative asymmetry ``|Lambda(x) - Lambda(R x)| / Lambda(x)`` over the states
(:func:`fit_asymmetry`).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from envelope.features import monomial_pairs

AXES: dict[str, tuple[int, int]] = {"x": (0, 3), "y": (1, 4), "z": (2, 5)}
"""The state coordinates (position, velocity) each mirror flips."""


def parse_symmetry(names: Sequence[str]) -> tuple[str, ...]:
    """Validate declared mirror axes; return them sorted, each once.

    Raises
    ------
    ValueError
        For an axis that is not ``x``, ``y`` or ``z`` (one line naming it).
    """
    for name in names:
        if name not in AXES:
            raise ValueError(f"symmetry: unknown axis {name!r} (known: {', '.join(AXES)})")
    return tuple(sorted(set(names)))


def reflection_signs(axes: Sequence[str], n: int = 6) -> np.ndarray:
    """``[n]`` diagonal of the reflection ``R`` of the declared axes (``+1`` or ``-1``)."""
    signs = np.ones(n)
    for name in parse_symmetry(axes):
        for k in AXES[name]:
            if k < n:
                signs[k] = -signs[k]
    return signs


def odd_features(signs: np.ndarray) -> np.ndarray:
    """``[p]`` mask of the features ``[u_i u_j (i <= j), u, 1]`` that are odd under ``R``.

    ``signs: [d]`` the reflection restricted to the fitted coordinates.
    """
    d = signs.size
    iu, ju = monomial_pairs(d)
    return np.concatenate([signs[iu] * signs[ju] < 0, signs < 0, [False]])


def mirror_index(X: np.ndarray, signs: np.ndarray, rtol: float = 1e-9) -> np.ndarray:
    """``[M]`` index of the state ``R x_i`` among the rows of ``X: [M, n]``, ``-1`` if absent."""
    scale = max(float(np.max(np.abs(X))), 1.0) * rtol
    keys = {tuple(np.round(row / scale).astype(np.int64)): i for i, row in enumerate(X)}
    mirrored = np.round((X * signs) / scale).astype(np.int64)
    return np.array([keys.get(tuple(row), -1) for row in mirrored], dtype=np.int64)


def data_asymmetry(X: np.ndarray, L: np.ndarray, signs: np.ndarray) -> dict[str, Any]:
    """Mirror asymmetry of the per-state sizes ``L: [M]`` over the states ``X: [M, n]``.

    Returns the number of mirror pairs (states on the mirror plane excluded), the mean (the
    systematic part) and the largest and median absolute value of ``log L(x) - log L(R x)``,
    and the Wilcoxon signed-rank p-value of the paired log-ratios, each taken from the side
    where the first flipped coordinate is positive (a small p-value: the data show a
    systematic asymmetry).
    """
    j = mirror_index(X, signs)
    flipped = X[:, signs < 0]
    # Orient each pair by its first non-zero flipped coordinate (positive side first), so that
    # a systematic difference between the two half-spaces has one sign.
    first = np.argmax(flipped != 0, axis=1)
    positive = flipped[np.arange(X.shape[0]), first] > 0
    i = np.flatnonzero((j >= 0) & positive & (L > 0))
    i = i[L[j[i]] > 0]
    if i.size == 0:
        return {
            "n_pairs": 0,
            "mean_log_ratio": None,
            "max_abs_log_ratio": None,
            "median_abs_log_ratio": None,
            "wilcoxon_p": None,
        }
    ratio = np.log(L[i]) - np.log(L[j[i]])
    from scipy import stats  # imported where used: it costs every command 0.5 s to start

    p = float(stats.wilcoxon(ratio).pvalue) if np.any(ratio != 0) and i.size >= 6 else None
    return {
        "n_pairs": int(i.size),
        "mean_log_ratio": float(np.mean(ratio)),
        "max_abs_log_ratio": float(np.max(np.abs(ratio))),
        "median_abs_log_ratio": float(np.median(np.abs(ratio))),
        "wilcoxon_p": p,
    }


def fit_asymmetry(
    Lam: Callable[[np.ndarray], np.ndarray], X: np.ndarray, signs: np.ndarray
) -> float:
    """Largest ``|Lambda(x) - Lambda(R x)| / |Lambda(x)|`` over the states ``X: [M, n]``."""
    a, b = Lam(X), Lam(X * signs)
    return float(np.max(np.abs(a - b) / np.maximum(np.abs(a), 1e-300)))
