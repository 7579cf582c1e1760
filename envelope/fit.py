"""Fit a convex quadratic upper envelope ``Lambda(x) = x' Q x + b' x + c`` to per-state sizes.

Given grid states ``X: [M, n]`` and their estimated sizes ``L: [M]`` (a size estimator of
:mod:`envelope.statistics`), :func:`fit_envelope` solves eq:envqp / eq:envlp in one of two forms
(paper-notes.md section 6):

- ``lp`` (default): minimize the weighted total gap ``sum w (Lambda(x_i) - L_i)`` subject to
  ``Lambda(x_i) >= L_i + margin`` with ``Q`` symmetric diagonally dominant (:mod:`fit_lp`);
- ``lsq``: minimize ``sum w (Lambda(x_i) - L_i)^2`` under the same constraints with the exact
  PSD cone ``Q >= 0`` (:mod:`fit_lsq`).

Only the selected coordinates ``coords`` enter (the others get zero rows and columns in ``Q``
and zeros in ``b``); selected coordinates that are constant in the data are dropped too,
because their coefficients cannot be identified (``EnvelopeFit.dropped``).

The problem is solved in standardized coordinates ``u = (x - mu) / s`` with sizes divided by
``ell`` (:mod:`envelope.features`). Diagonal dominance is imposed on ``Q_u``, the quadratic
form in those coordinates: that keeps the condition independent of units (metres against
metres per second) and ``Q = ell S^-1 Q_u S^-1`` is PSD by congruence ("scaled diagonally
dominant"). For large ``M`` the solve uses constraint generation
(:mod:`envelope.constraint_generation`), which gives the full problem's optimum.

With ``upper=False`` (``lsq`` only) the fit is *central*: the constraints become
``Lambda(x_i) >= 0`` (a size is not negative) and the least-squares objective makes ``Lambda`` a
convex fit through the sizes rather than above them; :mod:`envelope.conformal` then scales it to
a stated coverage. Declared mirror symmetries (``symmetry``, :mod:`envelope.symmetry`) fix the
odd coefficients at zero, so the fit is exactly mirror-invariant.

After the solve, tiny negative eigenvalues of ``Q_u`` from the solver tolerance are clipped
(``psd_clip``) and ``c`` is raised by the largest remaining shortfall on the training points
plus a rounding cushion of ``1e-12`` of the largest term (``c_shift``, of the order of the
solver tolerance), so the returned envelope is convex and lies on or above every training
lower target exactly (``L_i + margin``, or ``0`` for a central fit), however it is evaluated.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from envelope.constraint_generation import SolveReport, solve_constraint_generation, solve_direct
from envelope.envelope_file import QuadraticEnvelope
from envelope.features import (
    Standardization,
    n_features,
    q_to_quadratic,
    quadratic_features,
    quadratic_to_q,
    varying_coordinates,
)
from envelope.fit_lp import SOLVER as LP_SOLVER
from envelope.fit_lp import LpEnvelopeModel
from envelope.fit_lsq import LsqEnvelopeModel, gram_factor
from envelope.symmetry import odd_features, parse_symmetry, reflection_signs

ACTIVE_TOL = 1e-7
"""Slack (standardized units, sizes divided by ``ell``) under which a point counts as active."""

DIRECT_MAX_POINTS = 2000
"""``method="auto"`` solves directly up to this many points and by constraint generation above."""


@dataclass(frozen=True)
class FitOptions:
    """Options of :func:`fit_envelope`.

    Attributes
    ----------
    form : ``"lp"`` or ``"lsq"``.
    method : ``"direct"``, ``"cg"`` (constraint generation) or ``"auto"``.
    margin : metres added to every target: ``Lambda(x_i) >= L_i + margin``.
    max_gap : optional cap, ``Lambda(x_i) <= L_i + max_gap`` (can make the problem infeasible).
    lsq_solver : conic solver of the ``lsq`` form, ``"CLARABEL"`` or ``"SCS"``.
    cg_tol : constraint-generation violation tolerance (standardized units).
    box : bound on the standardized coefficients (keeps relaxations bounded).
    upper : ``True``: an upper envelope, ``Lambda(x_i) >= L_i + margin``; ``False``: a central
        least-squares fit with ``Lambda(x_i) >= 0`` (``form="lsq"`` only, ``margin`` and
        ``max_gap`` unused), to be calibrated by :mod:`envelope.conformal`.
    symmetry : declared mirror axes (``"x"``, ``"y"``, ``"z"``) the fit is made invariant under.
    ridge : ``lsq`` only: adds ``ridge * sum(w) * ||q_quad||^2`` to the objective, ``q_quad``
        the standardized quadratic coefficients (a pull towards an affine envelope).
    """

    form: str = "lp"
    method: str = "auto"
    margin: float = 0.0
    max_gap: float | None = None
    lsq_solver: str = "CLARABEL"
    cg_tol: float = 1e-8
    box: float = 1e4
    upper: bool = True
    symmetry: tuple[str, ...] = ()
    ridge: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "symmetry", parse_symmetry(self.symmetry))
        if not self.upper and self.form != "lsq":
            raise ValueError("a central fit (upper=False) needs form='lsq'")
        if self.form not in ("lp", "lsq"):
            raise ValueError(f"form must be 'lp' or 'lsq', got {self.form!r}")
        if self.method not in ("auto", "direct", "cg"):
            raise ValueError(f"method must be 'auto', 'direct' or 'cg', got {self.method!r}")
        if not (np.isfinite(self.margin) and self.margin >= 0):
            raise ValueError(f"margin must be a finite number >= 0, got {self.margin}")
        if not (np.isfinite(self.ridge) and self.ridge >= 0):
            raise ValueError(f"ridge must be a finite number >= 0, got {self.ridge}")
        if self.ridge > 0 and self.form != "lsq":
            raise ValueError("ridge needs form='lsq'")
        if self.max_gap is not None and not self.max_gap > self.margin:
            raise ValueError(
                f"infeasible options: max_gap={self.max_gap} must exceed margin={self.margin}"
            )


@dataclass(frozen=True)
class EnvelopeFit:
    """A fitted envelope and how it was obtained.

    Attributes
    ----------
    Q : ``[n, n]`` PSD, ``b : [n]``, ``c`` : the physical envelope.
    coords : state coordinates that entered; ``dropped`` : selected but constant in the data.
    objective : the form's objective at the solver's optimum (metres, resp. metres^2).
    active : ``[k]`` indices of the training points on the envelope (slack < ``ACTIVE_TOL``).
    info : solver, method, iterations, working-set size, seconds, rank, ``c_shift``,
        ``psd_clip``, ``box_active``.
    """

    Q: np.ndarray
    b: np.ndarray
    c: float
    form: str
    coords: tuple[int, ...]
    dropped: tuple[int, ...]
    objective: float
    active: np.ndarray
    info: dict[str, Any] = field(default_factory=dict)

    def __call__(self, X: np.ndarray) -> np.ndarray:
        """``Lambda(X)``. ``X: [M, n] -> [M]``."""
        return np.einsum("mi,ij,mj->m", X, self.Q, X) + X @ self.b + self.c

    def envelope(
        self, estimator: str, fit_info: dict[str, Any], provenance: dict[str, Any]
    ) -> QuadraticEnvelope:
        """The conventions.md envelope (``fit`` and ``provenance`` metadata supplied)."""
        return QuadraticEnvelope(
            Q=self.Q, b=self.b, c=self.c, estimator=estimator, fit=fit_info, provenance=provenance
        )


def _check_inputs(X: np.ndarray, L: np.ndarray, w: np.ndarray) -> None:
    if X.ndim != 2 or L.shape != (X.shape[0],) or w.shape != L.shape:
        raise ValueError(f"fit: X must be [M, n] and L, w [M], got {X.shape}, {L.shape}, {w.shape}")
    if X.shape[0] == 0:
        raise ValueError("fit: no training points")
    for name, arr in (("states", X), ("sizes", L), ("weights", w)):
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"fit: {name} contain NaN or inf")
    if np.any(w < 0) or not np.any(w > 0):
        raise ValueError("fit: weights must be >= 0 with at least one positive")


def _psd_clip(q_u: np.ndarray, d: int) -> tuple[np.ndarray, float]:
    """Clip negative eigenvalues of ``Q_u`` (solver round-off); return ``q_u`` and the clip."""
    Q_u, b_u, c_u = q_to_quadratic(q_u, d)
    eig, V = np.linalg.eigh(Q_u)
    clip = float(max(-eig.min(initial=0.0), 0.0))
    if clip == 0.0:
        return q_u, 0.0
    Q_u = (V * np.maximum(eig, 0.0)) @ V.T
    return quadratic_to_q(Q_u, b_u, c_u), clip


def fit_envelope(
    X: np.ndarray,
    L: np.ndarray,
    coords: Sequence[int] | None = None,
    weights: np.ndarray | None = None,
    options: FitOptions | None = None,
) -> EnvelopeFit:
    """Fit the convex quadratic upper envelope of the sizes ``L`` over the states ``X``.

    Parameters
    ----------
    X : ``[M, n]`` training states (the rendezvous: ``n = 6``, ``[p (m), v (m/s)]``).
    L : ``[M]`` estimated sizes (metres).
    coords : indices of the coordinates that enter the quadratic (default all ``n``).
    weights : ``[M]`` non-negative weights of the points in the objective (default ones).
    options : :class:`FitOptions`.

    Raises
    ------
    ValueError
        Bad input, too few points for the coefficients, or an infeasible option set.
    RuntimeError
        The solver failed.
    """
    options = options or FitOptions()
    X = np.asarray(X, dtype=float)
    L = np.asarray(L, dtype=float)
    w = np.ones_like(L) if weights is None else np.asarray(weights, dtype=float)
    _check_inputs(X, L, w)
    n = X.shape[1]
    coords = tuple(range(n)) if coords is None else tuple(int(k) for k in coords)
    if not coords or len(set(coords)) != len(coords) or not all(0 <= k < n for k in coords):
        raise ValueError(f"fit: coords must be distinct indices in 0..{n - 1}, got {coords}")
    varying = varying_coordinates(X[:, list(coords)])
    used = tuple(k for k, v in zip(coords, varying, strict=True) if v)
    dropped = tuple(k for k, v in zip(coords, varying, strict=True) if not v)
    if not used:
        raise ValueError("fit: none of the selected coordinates varies over the training states")
    d, p = len(used), n_features(len(used))
    M = X.shape[0]
    if M < p:
        raise ValueError(f"fit: {d} coordinates need at least {p} training states, got {M}")

    start = time.perf_counter()
    signs = reflection_signs(options.symmetry, n)[list(used)]
    std = Standardization.from_data(X[:, list(used)], L, uncentred=signs < 0)
    F = quadratic_features(std.apply(X[:, list(used)]))
    zero = odd_features(signs)
    Ls = L / std.ell
    if options.upper:
        lo = Ls + options.margin / std.ell
        hi = np.full(M, np.inf) if options.max_gap is None else Ls + options.max_gap / std.ell
    else:
        lo, hi = np.zeros(M), np.full(M, np.inf)
    if options.form == "lp":
        model = LpEnvelopeModel(d, F.T @ w, box=options.box, zero=zero)
    else:
        R, r = gram_factor(F, Ls, w)
        if options.ridge > 0:
            n_quad = d * (d + 1) // 2
            penalty = np.sqrt(options.ridge * w.sum()) * np.eye(p)[:n_quad]
            R, r = np.vstack([R, penalty]), np.concatenate([r, np.zeros(n_quad)])
        model = LsqEnvelopeModel(
            d,
            R,
            r,
            upper=options.upper and options.max_gap is not None,
            solver=options.lsq_solver,
            zero=zero,
        )
    method = options.method
    if method == "auto":
        method = "direct" if M <= DIRECT_MAX_POINTS else "cg"
    try:
        if method == "direct":
            report: SolveReport = solve_direct(model, F, lo, hi)
        else:
            report = solve_constraint_generation(model, F, lo, hi, tol=options.cg_tol)
    except ValueError as exc:
        raise ValueError(
            f"the {options.form} envelope is infeasible with margin={options.margin} m and "
            f"max_gap={options.max_gap} m ({exc})"
        ) from exc
    solver = LP_SOLVER if options.form == "lp" else f"cvxpy {model.solver_used}"
    q_u = np.where(zero, 0.0, report.q)
    fit_u = F @ q_u
    residual = fit_u - Ls
    scale = std.ell if options.form == "lp" else std.ell**2
    objective = float(scale * (w @ (residual if options.form == "lp" else residual**2)))
    active = np.flatnonzero(fit_u - lo <= ACTIVE_TOL)
    box_active = bool(np.any(np.abs(q_u) >= options.box * (1 - 1e-6)))

    q_u, clip = _psd_clip(q_u, d)
    Q_sub, b_sub, c = std.to_physical(q_u)
    Q = np.zeros((n, n))
    Q[np.ix_(used, used)] = Q_sub
    b = np.zeros(n)
    b[list(used)] = b_sub
    quad = np.einsum("mi,ij,mj->m", X, Q, X)
    lin = X @ b
    # Raise c by the largest shortfall plus a cushion of 1e-12 of the largest term, so that
    # rounding in any later evaluation of Lambda cannot put a training point above it.
    cushion = 1e-12 * float(np.max(np.abs(quad) + np.abs(lin) + abs(c)))
    target = L + options.margin if options.upper else np.zeros(M)
    c_shift = float(max(np.max(target - (quad + lin + c)), 0.0)) + cushion
    seconds = time.perf_counter() - start
    info = {
        "solver": solver,
        "method": report.method,
        "iterations": report.iterations,
        "working_set": int(report.working_set.size),
        "seconds": seconds,
        "rank_X": int(np.linalg.matrix_rank(F.T @ F)),
        "n_coefficients": p,
        "c_shift": c_shift,
        "psd_clip": clip,
        "box_active": box_active,
        "upper": options.upper,
        "symmetry": list(options.symmetry),
    }
    if options.form == "lsq" and model.failures:
        info["solver_failures"] = list(model.failures)
    return EnvelopeFit(
        Q=Q,
        b=b,
        c=c + c_shift,
        form=options.form,
        coords=used,
        dropped=dropped,
        objective=objective,
        active=active,
        info=info,
    )
