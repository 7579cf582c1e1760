"""The calibrated envelope: a central convex fit on training states, scaled on calibration states.

Problem: from per-state sizes ``L: [M]`` (the per-state ``1 - alpha`` quantile of ``||z||``, the
estimator matched to the promise) and the accepted samples, build ``Lambda(x)`` with
``P(||z|| <= Lambda(x)) >= 1 - alpha`` for a state drawn like the measured ones
(:mod:`envelope.conformal` states what is and is not covered).

Steps, on the states ``rows`` available to the fit (the caller's held-out states excluded):

1. :func:`calibration_split`: a random share ``calibration`` of ``rows`` calibrates, the rest fits
   (``SeedSequence([seed, 1])``, a split *by state*: all samples of a state go to one side);
2. :func:`envelope.fit.fit_envelope` with ``upper=False`` (``lsq``): the convex quadratic that
   fits the training sizes in least squares, ``Lambda_0(x_i) >= 0``, declared symmetries imposed.
   Not an upper envelope: forcing ``Lambda_0`` above every state's size is what made the old
   envelope 2.5-2.9 times the per-state 95 % quantile (the worst state sets it everywhere);
3. :func:`envelope.conformal.calibrate` on the calibration states: ``Lambda = s Lambda_0``;
   with groups of states (``state_group``), :func:`envelope.conformal.calibrate_groups`: the
   largest of the groups' scales, so that the promise holds within every group.

``Q, b, c`` of the result are those of ``Lambda`` (same quadratic family and file format as the
uncalibrated envelope), so the planner's surrogate and Lipschitz constant apply unchanged.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np

from envelope.conformal import (
    SAMPLE_RULES,
    Calibration,
    calibrate,
    calibrate_groups,
    check_alpha,
)
from envelope.fit import EnvelopeFit, FitOptions, fit_envelope


@dataclass(frozen=True)
class CalibrationOptions:
    """Options of :func:`fit_calibrated`.

    Attributes
    ----------
    alpha : miscoverage level in ``(0, 1)`` (the promise is ``1 - alpha``).
    calibration : share of the available states used for calibration, in ``(0, 1)``.
    kind : ``"scale"`` (default) or ``"offset"`` calibration.
    samples : ``"all"`` (default; every accepted sample, states weighted equally) or ``"one"``
        (one sample per state, the classical rule).
    seed : seed of the split and of the per-state sample draw.
    """

    alpha: float = 0.05
    calibration: float = 0.5
    kind: Literal["scale", "offset"] = "scale"
    samples: Literal["all", "one"] = "all"
    seed: int = 0

    def __post_init__(self) -> None:
        check_alpha(self.alpha)
        if not 0.0 <= self.calibration < 1.0:
            raise ValueError(f"calibration share must lie in [0, 1), got {self.calibration}")
        if self.samples not in SAMPLE_RULES:
            raise ValueError(f"calibration samples must be 'all' or 'one', got {self.samples!r}")
        if self.kind not in ("scale", "offset"):
            raise ValueError(f"calibration kind must be 'scale' or 'offset', got {self.kind!r}")


@dataclass(frozen=True)
class CalibratedFit:
    """A calibrated envelope.

    Attributes
    ----------
    fit : the calibrated envelope (``Q, b, c`` of ``Lambda``; ``info["calibration"]`` set).
    base : the central fit ``Lambda_0``.
    calibration : the :class:`envelope.conformal.Calibration`.
    fit_states, calibration_states : indices (into the states) of both sides of the split.
    """

    fit: EnvelopeFit
    base: EnvelopeFit
    calibration: Calibration
    fit_states: np.ndarray
    calibration_states: np.ndarray


def range_sun_groups(
    range_m: np.ndarray,
    sun_angle_rad: np.ndarray,
    range_edges_m: Sequence[float],
    sun_edges_deg: Sequence[float],
) -> tuple[np.ndarray, list[str]]:
    """Group the states by range and Sun angle: the cells of the interior edges.

    ``range_m, sun_angle_rad: [M]``; ``range_edges_m`` and ``sun_edges_deg`` are increasing
    interior edges (empty: one bin); a bin holds its lower edge (values rounded to 1e-6 first).
    Returns ``code: [M]`` (``0..len(names)-1``, row-major over
    range bins then Sun bins) and the cells' names, e.g. ``"range 13.8-21.2 m, Sun 60-120 deg"``.
    """
    r_edges = [0.0, *range_edges_m, np.inf]
    s_edges = [0.0, *sun_edges_deg, 180.0]
    # Rounded first: grid states that lie on an edge (a Sun angle of 90 deg computed as
    # 89.99999999999999) fall in the bin above it on every platform.
    r_bin = np.digitize(np.round(range_m, 6), range_edges_m)
    s_bin = np.digitize(np.round(np.degrees(sun_angle_rad), 6), sun_edges_deg)
    names = [
        f"range {r_edges[i]:g}-{r_edges[i + 1]:g} m, Sun {s_edges[j]:g}-{s_edges[j + 1]:g} deg"
        for i in range(len(r_edges) - 1)
        for j in range(len(s_edges) - 1)
    ]
    return r_bin * (len(s_edges) - 1) + s_bin, names


def calibration_split(
    rows: np.ndarray, calibration: float, seed: int
) -> tuple[np.ndarray, np.ndarray]:
    """Split the state indices ``rows: [m]`` into sorted fit and calibration indices.

    ``round(calibration * m)`` states calibrate, drawn with ``SeedSequence([seed, 1])``.

    Raises
    ------
    ValueError
        When the split leaves zero calibration states.
    """
    rows = np.asarray(rows, dtype=np.int64)
    n_cal = int(round(calibration * rows.size))
    if n_cal == 0:
        raise ValueError(
            f"calibration: zero calibration states (share {calibration} of {rows.size} states)"
        )
    if n_cal == rows.size:
        raise ValueError(f"calibration: share {calibration} leaves no state for the fit")
    perm = np.random.default_rng(np.random.SeedSequence([seed, 1])).permutation(rows.size)
    return np.sort(rows[perm[n_cal:]]), np.sort(rows[perm[:n_cal]])


def fit_calibrated(
    X: np.ndarray,
    L: np.ndarray,
    sample_state: np.ndarray,
    sample_norm: np.ndarray,
    rows: np.ndarray | None = None,
    coords: Sequence[int] | None = None,
    weights: np.ndarray | None = None,
    options: FitOptions | None = None,
    calibration: CalibrationOptions | None = None,
    state_group: np.ndarray | None = None,
    group_names: Sequence[str] = (),
) -> CalibratedFit:
    """Fit ``Lambda_0`` on part of ``rows`` and calibrate it on the rest (module docstring).

    Parameters
    ----------
    X : ``[M, n]`` all states; L : ``[M]`` their sizes (fit targets).
    sample_state, sample_norm : ``[S]`` state index (into ``X``) and ``||z||`` of each accepted
        sample.
    rows : indices of the states available (default all; pass the training states when some
        are held out for evaluation).
    coords, weights : as :func:`envelope.fit.fit_envelope` (``weights: [M]``).
    options : fit options; default ``FitOptions(form="lsq", upper=False)``.
    calibration : :class:`CalibrationOptions`.
    state_group : ``[M]`` group code (``0..len(group_names)-1``) of every state, or ``None``
        (one group: the plain split-conformal scale).
    group_names : the groups' names.

    Raises
    ------
    ValueError
        Bad ``alpha``, zero or too few calibration states (in a group, naming it), or bad fit
        options.
    """
    calibration = calibration or CalibrationOptions()
    options = options or FitOptions(form="lsq", upper=False)
    X = np.asarray(X, dtype=float)
    rows = np.arange(X.shape[0]) if rows is None else np.asarray(rows, dtype=np.int64)
    fit_rows, cal_rows = calibration_split(rows, calibration.calibration, calibration.seed)
    w = None if weights is None else np.asarray(weights, dtype=float)[fit_rows]
    base = fit_envelope(X[fit_rows], np.asarray(L)[fit_rows], coords, w, options)
    rule = (calibration.alpha, calibration.kind, calibration.samples, calibration.seed)
    if state_group is None:
        cal = calibrate(base(X), cal_rows, sample_state, sample_norm, *rule)
    else:
        cal = calibrate_groups(
            base(X), cal_rows, state_group, group_names, sample_state, sample_norm, *rule
        )
    Q, b, c = cal.apply(base.Q, base.b, base.c)
    fit = dataclasses.replace(base, Q=Q, b=b, c=c, info=base.info | {"calibration": cal.to_dict()})
    return CalibratedFit(fit, base, cal, fit_rows, cal_rows)
