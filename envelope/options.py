"""Options of an envelope fit of a measurement dataset (:func:`envelope.fit_dataset.fit_dataset`).

One plain frozen dataclass, :class:`EnvelopeOptions`: the TOML keys of ``eatraj envelope fit``
(which adds ``data`` and ``out``) and of the pipeline's ``[envelope]`` table. A new option is a
new field with its default and, where it can be wrong, a check in ``__post_init__``.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field
from typing import Literal

COORDS = tuple(f"x{i}" for i in range(6))
"""The state coordinates the quadratic may use."""

ESTIMATOR_NAMES = ("paper", "subgaussian", "max", "quantile", "bound", "psi2")
"""The per-state size estimators of :mod:`envelope.statistics`."""


@dataclass(frozen=True)
class EnvelopeOptions:
    """How to fit ``Lambda(x) = x' Q x + b' x + c`` to a dataset (see docs/envelope.md).

    Attributes
    ----------
    form : ``lp`` (total gap, diagonally dominant ``Q``, HiGHS) or ``lsq`` (squared gap, PSD
        cone; eq:envqp).
    estimators : size estimators, the first one is the primary (``envelope.json``).
    coords : state coordinates in the quadratic.
    holdout : share of states held out of the fit (for the coverage diagnostics).
    margin : metres added to every target.
    max_gap : cap on ``Lambda - L`` at every training state (metres), or none.
    weight : per-state weight in the objective (``samples``: accepted sample count;
        ``relative``: ``1 / L_i^2``, so the ``lsq`` fit minimizes the squared relative gap
        ``((Lambda - L) / L)^2``, the quantity a calibration scale corrects).
    empty_states : grid states whose samples were all rejected: an ``error`` or ``drop``ped.
    method : direct solve or constraint generation (``auto``: cg above 2000 states).
    compare : also fit the other form and compare.
    seed : seed of the holdout split.
    lsq_solver : conic solver of the lsq form.
    quantile_level : level of the quantile estimator.
    bound_level, bound_confidence : quantile level the bound estimator covers, and the
        probability with which the bound holds.
    figures : write the figures.
    calibrate : calibrate the fitted envelope by split conformal (:mod:`envelope.conformal`):
        the ``lsq`` form becomes a central fit scaled on calibration states, the ``lp`` form's
        upper envelope is scaled; promise ``P(||z|| <= Lambda(x)) >= 1 - alpha``.
    alpha : miscoverage level of the calibration, in ``(0, 1)``.
    calibration : share of the training states that calibrate (the rest fit), in ``(0, 1)``.
    calibration_samples : ``all`` (every accepted sample, states weighted equally) or ``one``
        (one sample per state).
    calibration_range_edges_m, calibration_sun_edges_deg : interior edges (increasing) of the
        range and Sun-angle bins whose cells calibrate separately (group-conditional conformal,
        :func:`envelope.conformal.calibrate_groups`: the largest cell scale applies, so the
        promise holds in every cell); both empty (default): one scale over all states.
    symmetry : declared mirror axes (``x``, ``y``, ``z``) imposed on the fit.
    """

    form: Literal["lp", "lsq"] = "lp"
    estimators: list[str] = field(default_factory=lambda: ["max"])
    coords: list[str] = field(default_factory=lambda: list(COORDS))
    holdout: float = 0.2
    margin: float = 0.0
    max_gap: float | None = None
    weight: Literal["uniform", "samples", "relative"] = "uniform"
    empty_states: Literal["error", "drop"] = "error"
    method: Literal["auto", "direct", "cg"] = "auto"
    compare: bool = True
    seed: int = 0
    lsq_solver: Literal["CLARABEL", "SCS"] = "CLARABEL"
    quantile_level: float = 0.95
    bound_level: float = 0.95
    bound_confidence: float = 0.95
    figures: bool = True
    calibrate: bool = False
    alpha: float = 0.05
    calibration: float = 0.5
    calibration_samples: Literal["all", "one"] = "all"
    calibration_range_edges_m: list[float] = field(default_factory=list)
    calibration_sun_edges_deg: list[float] = field(default_factory=list)
    symmetry: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        from envelope.symmetry import parse_symmetry

        parse_symmetry(self.symmetry)
        if not 0.0 < self.alpha < 1.0:
            raise ValueError(f"alpha must lie in (0, 1), got {self.alpha}")
        if not 0.0 < self.calibration < 1.0:
            raise ValueError(f"calibration must lie in (0, 1), got {self.calibration}")
        _check_edges("calibration_range_edges_m", self.calibration_range_edges_m, 0.0, math.inf)
        _check_edges("calibration_sun_edges_deg", self.calibration_sun_edges_deg, 0.0, 180.0)
        if not self.estimators:
            raise ValueError("estimators: give at least one")
        for name in self.estimators:
            if name not in ESTIMATOR_NAMES:
                raise ValueError(
                    f"estimators: unknown '{name}' (known: {', '.join(ESTIMATOR_NAMES)})"
                )
        if len(set(self.estimators)) != len(self.estimators):
            raise ValueError("estimators: each estimator once")
        if not self.coords or len(set(self.coords)) != len(self.coords):
            raise ValueError("coords: give distinct coordinates")
        for name in self.coords:
            if name not in COORDS:
                raise ValueError(f"coords: unknown '{name}' (known: {', '.join(COORDS)})")
        if not 0.0 <= self.holdout < 1.0:
            raise ValueError(f"holdout must lie in [0, 1), got {self.holdout}")
        if self.margin < 0:
            raise ValueError(f"margin must be >= 0, got {self.margin}")
        if self.max_gap is not None and self.max_gap <= self.margin:
            raise ValueError(
                f"infeasible options: max_gap={self.max_gap} must exceed margin={self.margin}"
            )
        for name in ("quantile_level", "bound_level", "bound_confidence"):
            if not 0.0 < getattr(self, name) < 1.0:
                raise ValueError(f"{name} must lie in (0, 1), got {getattr(self, name)}")


def _check_edges(name: str, edges: list[float], lo: float, hi: float) -> None:
    """Raise ``ValueError`` unless ``edges`` increase strictly inside ``(lo, hi)``."""
    e = [lo, *edges, hi]
    if any(b <= a for a, b in itertools.pairwise(e)):
        raise ValueError(
            f"{name} must increase strictly inside ({lo:g}, {hi:g}), got {list(edges)}"
        )
