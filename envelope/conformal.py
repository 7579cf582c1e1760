"""Split-conformal calibration of a fitted size envelope, by state.

Problem: a fitted ``Lambda_0(x)`` (:func:`envelope.fit.fit_envelope`, trained on some grid
states) should become a set size with a promise a user can state: for a state ``x`` drawn like
the measured states and an accepted measurement error ``z`` at ``x``,
``P(||z|| <= Lambda(x)) >= 1 - alpha``.

Method (split conformal by state; the calibration states are not used by the fit). Each
accepted sample ``i`` of calibration state ``j = 1..n`` (``N_j`` accepted samples) has the score
``S_ji = ||z_ji|| / Lambda_0(x_j)``; state ``j`` has the empirical score CDF ``G_j``. The scale is

    ``s = min { t : (1 / (n + 1)) sum_j G_j(t) >= 1 - alpha }``      (``samples="all"``)

and ``Lambda = s Lambda_0``. With one sample per state (``samples="one"``: one accepted sample
drawn uniformly per state, ``SeedSequence([seed])``) this is the classical split-conformal rule:
``s = S_(k)``, the ``k``-th smallest of the ``n`` scores, ``k = ceil((n + 1) (1 - alpha))``, the
``k / n`` empirical quantile. ``"all"`` uses every sample, each state weighted equally, which
makes the scale far less variable (docs/envelope.md has both measured).

Guarantee (finite-sample, marginal): ``1 - alpha <= P(||z|| <= s Lambda_0(x))`` for a new state
``x`` and one accepted error ``z`` at it, whenever the ``n + 1`` states with their samples are
exchangeable (the new state's samples are hypothetical; ``z`` is a uniform pick among them). Proof
for ``"all"``: the threshold ``T`` computed with the new state's ``G_{n+1}`` included is a symmetric
function of the ``n + 1`` states, so ``P(z <= T) = E G_{n+1}(T) = E (1 / (n + 1)) sum_j G_j(T) >=
1 - alpha``; leaving ``G_{n+1}`` out (treating the new state's scores as ``+inf``) can only raise
the threshold, ``s >= T``. For ``"one"`` (continuous scores) also ``P <= 1 - alpha + 1 / (n + 1)``.

What is exchangeable: states drawn i.i.d. from the distribution the grid states were drawn from,
each with its own i.i.d. samples (a random state-level split of the grid makes the calibration
states and a new grid state exchangeable; the samples of one state share that state, so they
are not exchangeable with those of other states, which is why the weighting is by state). The
promise is marginal: over the calibration states and their errors, the new state and its
error. What it does not cover:
coverage conditional on a particular state (some states are covered less, others more);
states outside the measured region or off the grid's distribution (states between the grid
points are an interpolation, checked by measurement, not guaranteed); the shift the planner
causes (a plan seeks the states where ``Lambda`` is small, which is not a draw from the grid
distribution); rejected measurements (the promise is about accepted ones); and a sensor that
changes between measurement and use. The realised coverage of one calibration is random around
its mean (about ``1 - alpha``); a single run can fall below ``1 - alpha``.

Why a scale, not an offset: the sensor's error grows with range (a pixel error maps to a
position error proportional to range), so ``||z|| / Lambda_0(x)`` is closer to identically
distributed across states than ``||z|| - Lambda_0(x)``, and a scale gives sets proportional to
the fitted size instead of widening the small ones most; ``s > 0`` keeps ``Q`` PSD and the
envelope in the same quadratic family and file format (``Q, b, c`` all times ``s``). The
offset form is provided for comparison (``calibrate(..., kind="offset")``); docs/envelope.md
has both measured.

Too few calibration states: ``n / (n + 1) < 1 - alpha`` (``n < (1 - alpha) / alpha``, 19 at
``alpha = 0.05``) means no finite scale has the guarantee: an error. When
``1 / (n + 1) > alpha / 4`` (``n < 79`` at ``alpha = 0.05``) the guarantee's slack is more than a
quarter of ``alpha`` (the new state alone carries weight ``1 / (n + 1)``): a warning with the
numbers.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

SAMPLE_RULES = ("all", "one")
"""``all``: every accepted sample, states weighted equally; ``one``: one sample per state."""


@dataclass(frozen=True)
class Calibration:
    """A conformal calibration of ``Lambda_0``.

    Attributes
    ----------
    kind : ``"scale"`` (``Lambda = value * Lambda_0``) or ``"offset"`` (``Lambda_0 + value``).
    value : the scale ``s`` or the offset (metres).
    alpha : miscoverage level; samples : ``"all"`` or ``"one"``.
    n : calibration states; n_samples : their scores used.
    seed : seed of the per-state sample draw (``samples="one"``).
    groups : with group-conditional calibration (:func:`calibrate_groups`), per group its
        ``name``, calibration states ``n`` and own ``value`` (``None`` for a group without
        calibration states); ``value`` is the largest.
    """

    kind: str
    value: float
    alpha: float
    samples: str
    n: int
    n_samples: int
    seed: int
    groups: tuple[dict[str, Any], ...] = ()

    def apply(self, Q: np.ndarray, b: np.ndarray, c: float) -> tuple[np.ndarray, np.ndarray, float]:
        """The calibrated ``(Q, b, c)`` of ``Lambda_0 = x' Q x + b' x + c``."""
        if self.kind == "scale":
            return self.value * Q, self.value * b, self.value * c
        return Q.copy(), b.copy(), c + self.value

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dictionary (the envelope file's ``fit.calibration``)."""
        return asdict(self) | {"promise": f"P(||z|| <= Lambda(x)) >= {1 - self.alpha:g}"}


def check_alpha(alpha: float) -> float:
    """Return ``alpha`` or raise ``ValueError`` unless it lies in ``(0, 1)``."""
    if not (isinstance(alpha, (int, float)) and 0.0 < alpha < 1.0):
        raise ValueError(f"alpha must lie in (0, 1), got {alpha}")
    return float(alpha)


def check_calibration_size(n: int, alpha: float, warn: bool = True) -> None:
    """Raise ``ValueError`` when ``n`` calibration states cannot give the guarantee at ``alpha``.

    Warns (``UserWarning``, with the numbers; with ``warn``) when ``1 / (n + 1) > alpha / 4``.
    """
    alpha = check_alpha(alpha)
    if n <= 0:
        raise ValueError("calibration: zero calibration states (give a calibration share > 0)")
    need = math.ceil((1.0 - alpha) / alpha - 1e-9)
    if n < need:
        raise ValueError(
            f"calibration: {n} calibration states are too few for alpha={alpha} "
            f"(the guarantee needs at least {need})"
        )
    if warn and 1.0 / (n + 1) > alpha / 4:
        warnings.warn(
            f"calibration: only {n} calibration states for alpha={alpha}: the new state's weight "
            f"1/(n+1) = {1 / (n + 1):.3f} exceeds alpha/4, so coverage can be well above "
            f"{1 - alpha:g}; {math.ceil(4 / alpha) - 1} or more states avoid this",
            stacklevel=2,
        )


def pooled_threshold(scores: np.ndarray, group: np.ndarray, n: int, alpha: float) -> float:
    """``min { t : (1 / (n + 1)) sum_j G_j(t) >= 1 - alpha }`` over ``n`` groups.

    ``scores: [S]`` and ``group: [S]`` (in ``0..n-1``, every group non-empty); ``G_j`` is the
    empirical CDF of group ``j``'s scores. With one score per group it is the
    ``ceil((n + 1)(1 - alpha))``-th smallest score.
    """
    count = np.bincount(group, minlength=n)
    weight = 1.0 / ((n + 1) * count[group])
    order = np.argsort(scores, kind="stable")
    cum = np.cumsum(weight[order])
    # Relative slack: a sum of exactly 1 - alpha counts as reaching it.
    k = int(np.searchsorted(cum, (1.0 - alpha) * (1.0 - 1e-12), side="left"))
    return float(scores[order[k]])


def calibration_scores(
    lam0: np.ndarray,
    states: np.ndarray,
    sample_state: np.ndarray,
    sample_norm: np.ndarray,
    kind: str,
    samples: str,
    seed: int,
) -> tuple[np.ndarray, np.ndarray]:
    """Scores of the calibration states and their group (``0..n-1``); see the module docstring.

    Raises
    ------
    ValueError
        A calibration state without accepted samples, or (``kind="scale"``)
        ``Lambda_0 <= 0`` at a calibration state (a scale cannot make it a size).
    """
    if kind not in ("scale", "offset"):
        raise ValueError(f"calibration kind must be 'scale' or 'offset', got {kind!r}")
    if samples not in SAMPLE_RULES:
        raise ValueError(f"calibration samples must be 'all' or 'one', got {samples!r}")
    pos = np.full(lam0.size, -1, dtype=np.int64)
    pos[states] = np.arange(states.size)
    keep = pos[sample_state] >= 0
    group, norm = pos[sample_state[keep]], sample_norm[keep]
    count = np.bincount(group, minlength=states.size)
    if np.any(count == 0):
        raise ValueError(f"calibration: state {states[np.argmax(count == 0)]} has no sample")
    if kind == "scale" and np.any(lam0[states] <= 0):
        bad = int(np.argmax(lam0[states] <= 0))
        raise ValueError(
            f"calibration: Lambda_0 = {lam0[states][bad]:.3g} <= 0 at calibration state "
            f"{states[bad]}; a scale cannot calibrate it (use kind='offset')"
        )
    if samples == "one":
        order = np.argsort(group, kind="stable")
        first = np.concatenate([[0], np.cumsum(count)[:-1]])
        # One uniform per grid state, indexed by the state: a state's pick depends on the seed
        # and the state only, so calibration cells draw independently of one another and a
        # state picks the same sample pooled or within its cell.
        u = np.random.default_rng(np.random.SeedSequence([seed])).uniform(size=lam0.size)[states]
        pick = order[first + np.minimum(np.floor(u * count).astype(np.int64), count - 1)]
        group, norm = group[pick], norm[pick]
    lam = lam0[states][group]
    return (norm / lam if kind == "scale" else norm - lam), group


def calibrate(
    lam0: np.ndarray,
    states: np.ndarray,
    sample_state: np.ndarray,
    sample_norm: np.ndarray,
    alpha: float = 0.05,
    kind: str = "scale",
    samples: str = "all",
    seed: int = 0,
    warn: bool = True,
) -> Calibration:
    """Conformal scale (or offset) of ``Lambda_0`` from the calibration states.

    Parameters
    ----------
    lam0 : ``[M]`` the fitted ``Lambda_0`` at every state.
    states : ``[n]`` distinct indices of the calibration states (not used by the fit).
    sample_state, sample_norm : ``[S]`` state index and ``||z||`` of each accepted sample.
    alpha : miscoverage level in ``(0, 1)``.
    kind : ``"scale"`` (``Lambda = s Lambda_0``) or ``"offset"`` (``Lambda_0 + o``).
    samples : ``"all"`` (state-weighted, every sample) or ``"one"`` (one per state).
    warn : warn when ``n`` is small (:func:`check_calibration_size`).

    Raises
    ------
    ValueError
        ``alpha`` outside ``(0, 1)``, zero or too few calibration states, a calibration state
        without samples, or ``Lambda_0 <= 0`` at a calibration state for a scale.
    """
    states = np.asarray(states, dtype=np.int64)
    check_calibration_size(states.size, alpha, warn)
    scores, group = calibration_scores(
        np.asarray(lam0, dtype=float), states, sample_state, sample_norm, kind, samples, seed
    )
    value = pooled_threshold(scores, group, states.size, alpha)
    return Calibration(kind, value, float(alpha), samples, int(states.size), int(scores.size), seed)


def calibrate_groups(
    lam0: np.ndarray,
    states: np.ndarray,
    state_group: np.ndarray,
    names: Sequence[str],
    sample_state: np.ndarray,
    sample_norm: np.ndarray,
    alpha: float = 0.05,
    kind: str = "scale",
    samples: str = "all",
    seed: int = 0,
) -> Calibration:
    """Group-conditional (Mondrian) conformal scale: one threshold per group, the largest used.

    Each group ``g`` of calibration states gets its own threshold ``s_g`` (:func:`calibrate` on
    its states alone); ``Lambda = s Lambda_0`` with ``s = max_g s_g``. Guarantee: for a new state
    of group ``g``, exchangeable with that group's calibration states,
    ``P(||z|| <= s_g Lambda_0(x)) >= 1 - alpha``, and ``s >= s_g``; so the promise holds within
    every group, not only on average over the grid: a planner that seeks the states of one
    group (where ``Lambda`` is smallest) still gets it there. Groups without calibration states
    are recorded with ``n = 0`` and no value (no promise for their states). No slack warning is
    given per group (cells are small by design; each group's ``n`` is recorded).

    Parameters
    ----------
    lam0 : ``[M]`` the fitted ``Lambda_0`` at every state.
    states : ``[n]`` distinct indices of the calibration states.
    state_group : ``[M]`` group code (``0..len(names)-1``) of every state.
    names : the groups' names (error messages and the record).
    sample_state, sample_norm, alpha, kind, samples, seed : as :func:`calibrate`.

    Raises
    ------
    ValueError
        As :func:`calibrate`, naming the group with too few calibration states; group codes
        that do not index ``names``.
    """
    states = np.asarray(states, dtype=np.int64)
    check_calibration_size(states.size, alpha, warn=False)
    code = np.asarray(state_group, dtype=np.int64)[states]
    if not names or code.min() < 0 or code.max() >= len(names):
        raise ValueError(
            f"calibration groups: codes {code.min()}..{code.max()} do not index the "
            f"{len(names)} group names"
        )
    rule = (alpha, kind, samples, seed)
    groups, total = [], 0
    for g, name in enumerate(names):
        own = states[code == g]
        if own.size == 0:
            groups.append({"name": name, "n": 0, "value": None})
            continue
        try:
            cal = calibrate(lam0, own, sample_state, sample_norm, *rule, warn=False)
        except ValueError as err:
            detail = str(err).removeprefix("calibration: ")
            raise ValueError(
                f"calibration group {name}: {detail}; use fewer cells, a larger calibration "
                "share, or no cells"
            ) from None
        groups.append({"name": name, "n": cal.n, "value": cal.value})
        total += cal.n_samples
    value = max(g["value"] for g in groups if g["n"])
    return Calibration(
        kind, value, float(alpha), samples, int(states.size), total, seed, tuple(groups)
    )
