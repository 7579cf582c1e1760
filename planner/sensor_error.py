"""The rendered sensor's error along the line of sight: a bias and a spread relative to Lambda.

Problem. The chance margin of :mod:`planner.margin` models the measurement error ``z = y - p``
as the envelope's uniform-ball noise, white in time, ``cov(z) = (Lambda^2 / 5) I``. The PnP
errors of the rendered sensor are not that: they lie almost entirely along the line of sight
``n = p / ||p||`` (range error), and their mean at a state (over the attitudes, backgrounds and
pixel noise a measurement draws) is not zero. Because the mean is a smooth function of the
state and the state moves slowly, it is the same at neighbouring nodes: a time-correlated,
systematic error that no filter averages out.

Model (notation of the paper: ``Lambda(x)`` the envelope; ``u = n' z / Lambda`` the radial
error in units of Lambda)::

    z_t = beta_t Lambda(x_t) n_t + eps_t,     |beta_t| <= c_b,
    cov(eps_t) = Lambda(x_t)^2 (kappa_r n_t n_t' + kappa_l (I - n_t n_t'))

``beta_t`` is a deterministic (unknown, possibly slowly varying) radial bias bounded by
``c_b``, ``eps_t`` zero-mean noise, independent from node to node (every node's render draws a
fresh attitude, background and noise). The envelope's ball model is the special case
``c_b = 0``, ``kappa_r = kappa_l = 1/5`` (:data:`BALL`).

Calibration (:func:`calibrate`) from the measure stage's samples (``N`` accepted samples at
``S`` grid states, each with its true position, its error ``z_i`` and ``Lambda`` at its state):

* ``kappa_r``: the pooled within-state variance of ``u`` (``sum (u_i - ubar_s)^2 / (N - S)``),
  ``kappa_l``: the mean of ``||z_i - (n' z_i) n||^2 / (2 Lambda^2)``; neither is trimmed, so the
  rare gross PnP errors the filter's innovation gate removes are counted (conservative).
* ``c_b``: states are grouped in cells (the grid's range and Sun-angle levels, on which PnP
  quality depends); in each cell the mean of the per-state means ``ubar_s`` has the one-sided
  upper confidence bound ``|mean| + t_{level, k-1} sd / sqrt(k)`` (``k`` states; per-state
  means are independent, the t interval is asymptotically exact); ``c_b`` is the largest over
  the cells. Claim: at confidence about ``level`` per cell, the cell's average radial bias is
  at most ``c_b Lambda`` (it bounds the bias averaged over a cell, not at each state: finer
  variation than the grid is what the filter averages over anyway).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.stats import t as student_t

DEFAULT_LEVEL = 0.95
"""Confidence level of the per-cell bias bound."""


@dataclass(frozen=True)
class RadialError:
    """The error model of the module docstring.

    Attributes
    ----------
    bias : ``c_b``, the bound on the radial bias in units of Lambda (>= 0).
    radial_var : ``kappa_r``, the radial variance of the noise in units of Lambda^2 (>= 0).
    lateral_var : ``kappa_l``, the per-axis lateral variance in units of Lambda^2 (>= 0).
    """

    bias: float = 0.0
    radial_var: float = 0.2
    lateral_var: float = 0.2

    def __post_init__(self) -> None:
        values = (self.bias, self.radial_var, self.lateral_var)
        if not all(np.isfinite(v) and v >= 0 for v in values):
            raise ValueError(f"sensor error terms must be finite and >= 0, got {values}")

    def covariance(self, Lambda: np.ndarray, normals: np.ndarray) -> np.ndarray:
        """``cov(eps_t): [T+1, 3, 3]`` from ``Lambda: [T+1]`` and unit ``normals: [T+1, 3]``."""
        nn = np.einsum("ti,tj->tij", normals, normals)
        shape = self.radial_var * nn + self.lateral_var * (np.eye(3) - nn)
        return np.asarray(Lambda, dtype=float)[:, None, None] ** 2 * shape

    def filter_covariance(self, Lambda: np.ndarray, normals: np.ndarray) -> np.ndarray:
        """The Kalman filter's model of this error, ``[N, 3, 3]`` from ``Lambda: [N]`` and unit
        ``normals: [N, 3]``: the noise's covariance with the bias bound added as radial
        variance, ``Lambda^2 ((kappa_r + c_b^2) n n' + kappa_l (I - n n'))`` (a white-noise
        filter cannot follow a slowly varying bias; counting its bound as variance keeps the
        filter from trusting the range more than the sensor allows)."""
        without_bias = RadialError(0.0, self.radial_var + self.bias**2, self.lateral_var)
        return without_bias.covariance(Lambda, normals)

    def summary(self) -> dict[str, float]:
        """JSON-ready terms."""
        return {"bias": self.bias, "radial_var": self.radial_var, "lateral_var": self.lateral_var}


BALL = RadialError()
"""The envelope's uniform-ball noise (``c_b = 0``, ``kappa = 1/5``): the margin of the ball
model."""


def line_of_sight(P: np.ndarray) -> np.ndarray:
    """Unit vectors ``n = p / ||p||`` of positions ``P: [..., 3]`` (``[..., 3]``)."""
    return P / np.maximum(np.linalg.norm(P, axis=-1, keepdims=True), 1e-300)


def radial_components(P: np.ndarray, Z: np.ndarray, Lambda: np.ndarray) -> tuple[np.ndarray, ...]:
    """``u = n' z / Lambda`` and ``w = ||z - (n' z) n||^2 / (2 Lambda^2)``, each ``[N]``, from
    true positions ``P: [N, 3]``, errors ``Z: [N, 3]`` and ``Lambda: [N]`` (> 0)."""
    n = line_of_sight(P)
    zr = np.einsum("ni,ni->n", n, Z)
    lateral = Z - zr[:, None] * n
    return zr / Lambda, np.einsum("ni,ni->n", lateral, lateral) / (2.0 * Lambda**2)


def calibrate(
    P: np.ndarray,
    Z: np.ndarray,
    Lambda: np.ndarray,
    state: np.ndarray,
    cell: np.ndarray,
    level: float = DEFAULT_LEVEL,
) -> RadialError:
    """The error model of accepted measure samples (module docstring, "Calibration").

    Parameters
    ----------
    P : ``[N, 3]`` true positions; Z : ``[N, 3]`` errors ``y - p``; Lambda : ``[N]`` the
        envelope at each sample's state (> 0).
    state : ``[N]`` state labels; cell : ``[N]`` cell labels (constant within a state).
    level : confidence level of the per-cell upper bound on the mean radial bias, in (0, 1).

    Raises
    ------
    ValueError
        On a nonpositive Lambda, a level outside (0, 1), or no cell with two states.
    """
    Lambda = np.asarray(Lambda, dtype=float)
    if not np.all(Lambda > 0):
        raise ValueError("sensor error calibration: the envelope must be positive at every state")
    if not 0.0 < level < 1.0:
        raise ValueError(f"sensor error calibration: level must lie in (0, 1), got {level}")
    u, w = radial_components(np.asarray(P, float), np.asarray(Z, float), Lambda)
    _, s_idx = np.unique(state, return_inverse=True)
    S = int(s_idx.max()) + 1
    count = np.bincount(s_idx, minlength=S)
    ubar = np.bincount(s_idx, weights=u, minlength=S) / count
    radial_var = float(np.sum((u - ubar[s_idx]) ** 2) / max(u.size - S, 1))
    state_cell = np.zeros(S, dtype=np.asarray(cell).dtype)
    state_cell[s_idx] = cell
    bounds = []
    for c in np.unique(state_cell):
        means = ubar[state_cell == c]
        if means.size >= 2:
            se = means.std(ddof=1) / np.sqrt(means.size)
            bounds.append(abs(means.mean()) + student_t.ppf(level, means.size - 1) * se)
    if not bounds:
        raise ValueError("sensor error calibration: no cell has two states with samples")
    return RadialError(float(max(bounds)), radial_var, float(w.mean()))
