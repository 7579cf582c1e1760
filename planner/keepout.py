"""The keep-out sphere ``||p(t)|| >= d`` (eq:constraint) at the nodes and between them.

Node constraint (:func:`keepout_constraint`): ``g(x) = 1 - ||C x|| / d <= 0`` with
``C = [I 0]``, dimensionless so that its slack and penalty mean the same at any length scale.
``g`` is concave, so its linearization at any ``pbar``, ``1 - pbar' p / (d ||pbar||)``,
over-estimates it: the subproblem keeps ``p`` in the supporting half-space of the sphere at
``d pbar / ||pbar||``, which lies outside the sphere.

Between the nodes (a conservative inter-sample margin from the CW propagation). On step ``k``
the input is constant and the ZOH trajectory is known in closed form
(:meth:`planner.cw.ClohessyWiltshire.between`); its range ``r(t) = ||p(t)||`` can fall between
the nodes below ``min(r_k, r_{k+1})``, by the dip

    dip_k = min(r_k, r_{k+1}) - min_{t in step k} r(t)        (>= 0)

(a fly-by's chord: about ``V^2 dt^2 / (8 d)`` for a node pair at speed ``V`` on the sphere).
Each node is held at ``d + delta_t`` with ``delta_t = SAFETY * max(dip_{t-1}, dip_t)``, the dips
of the two steps it ends, evaluated on the SCvx reference at :data:`SAMPLES` instants per step
(SCvx never lets a node's margin shrink, so the iterates settle; at convergence the reference is
the plan, and the factor covers the last step's change). Then ``min r(t) >= d + (SAFETY - 1)
dip >= d`` on the whole trajectory. :func:`intersample_margin` (100 instants per step) verifies
it on the returned plan.

Under estimation error (the scenario's ``keepout_delta``) a chance margin from the plan's
predicted closed-loop dispersion (:mod:`planner.margin`) is added to the node margin; it is
recomputed at every SCvx reference (not ratcheted: it should follow the plan down as well as
up) and widened over each node's steps, so together they keep the ZOH trajectory outside the
tightened sphere between the nodes too.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from planner.cw import ClohessyWiltshire
from planner.scvx import NodeConstraint

SAMPLES = 32
"""Instants per step at which the reference's dip is evaluated."""

SAFETY = 1.5
"""Factor on the dip: the node margin is ``SAFETY`` dips."""


def keepout_constraint(
    radius: float,
    tighten: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None,
    tighten_free: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None,
) -> NodeConstraint:
    """The keep-out eq:constraint as ``g(x) = 1 - ||C x|| / d <= 0`` with ``C = [I 0]``, its
    Jacobian ``-C' p / (d ||p||)``, an optional margin ``tighten(X, U) -> [T+1, 1]``
    (dimensionless, ``delta / d``; the SCvx ratchet keeps it from shrinking) and an optional
    ``tighten_free`` added to it and recomputed at every reference (the chance margin of
    :mod:`planner.margin`)."""

    def g(X: np.ndarray) -> np.ndarray:
        return (1.0 - np.linalg.norm(X[..., :3], axis=-1) / radius)[..., None]

    def jac(X: np.ndarray) -> np.ndarray:
        P = X[..., :3]
        r = np.maximum(np.linalg.norm(P, axis=-1, keepdims=True), 1e-12 * radius)
        J = np.zeros(X.shape[:-1] + (1, X.shape[-1]))
        J[..., 0, :3] = -P / (radius * r)
        return J

    return NodeConstraint(
        g=g,
        jac=jac,
        q=1,
        name="keep-out",
        columns=(0, 1, 2),
        tighten=tighten,
        tighten_free=tighten_free,
        concave=True,
    )


def step_dips(
    model: ClohessyWiltshire, X: np.ndarray, U: np.ndarray, points: int = SAMPLES
) -> np.ndarray:
    """``dip_k`` (m) of each step: ``X: [T+1, 6]``, ``U: [T, 3]`` -> ``[T]``."""
    r = np.linalg.norm(model.between(X, U, points)[..., :3], axis=-1)  # [T, points+1]
    return np.maximum(np.minimum(r[:, 0], r[:, -1]) - r.min(axis=1), 0.0)


def node_margins(model: ClohessyWiltshire, X: np.ndarray, U: np.ndarray) -> np.ndarray:
    """``delta_t`` (m) per node: ``[T+1]``, ``SAFETY`` times the larger dip of its steps."""
    dip = step_dips(model, X, U)
    out = np.zeros(X.shape[0])
    out[:-1] = dip
    out[1:] = np.maximum(out[1:], dip)
    return SAFETY * out


def intersample_tightening(
    model: ClohessyWiltshire, radius: float
) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
    """The ``tighten`` of :func:`keepout_constraint`: ``(X, U) -> [T+1, 1]`` = ``delta / d``."""

    def tighten(X: np.ndarray, U: np.ndarray) -> np.ndarray:
        return (node_margins(model, X, U) / radius)[:, None]

    return tighten


def intersample_margin(
    model: ClohessyWiltshire, X: np.ndarray, U: np.ndarray, radius: float, points: int = 100
) -> float:
    """``min ||p(t)|| - d`` over the ZOH trajectory at ``points`` instants per step (m)."""
    P = model.between(X, U, points)[..., :3]
    return float(np.linalg.norm(P, axis=-1).min() - radius)
