"""The SCvx step-acceptance rule and the certified stopping rule, as pure functions.

Notation (:mod:`planner.scvx`): ``phi`` is the nonlinear merit, ``L`` the subproblem's optimal
value (its prediction of ``phi``), ``rho = (phi(ref) - phi(new)) / (phi(ref) - L(new))`` the
ratio of actual to predicted decrease and ``Delta`` the trust region.

Step acceptance (Mao, Szmuk & Acikmese's SCvx): ``rho < rho0`` rejects and shrinks ``Delta``;
``rho0 <= rho < rho1`` accepts and shrinks; ``rho1 <= rho < rho2`` accepts and keeps;
``rho >= rho2`` accepts and grows; ``Delta`` is clipped to ``trust_region_max`` above (falling
below ``trust_region_min`` stops the loop).

Stopping rule. After the accepted step ``k`` let ``d_k`` be the largest change of any scaled
variable (``|x_k - x_{k-1}| / x_scale``, ``|u_k - u_{k-1}| / u_scale``) and ``f_k = phi_{k-1} -
phi_k`` the merit decrease. Near a solution SCvx converges linearly (the slide of active nodes
along the keep-out sphere) or faster, so with the observed contraction factor
``theta = max`` of the last two ratios ``d_k / d_{k-1}`` (and ``theta_f`` likewise for ``f``)
the distance to the limit is estimated by the geometric tail

    step_tail = d_k theta / (1 - theta),      cost_tail = f_k theta_f / (1 - theta_f)

(infinite while ``theta >= 1``). The plan is certified converged when the virtual control and
slack are below ``tol_feasibility`` (scaled units), ``step_tail <= tol_step`` (every variable
within ``tol_step`` scales of the limit: the end point too) and ``cost_tail <= tol_cost
|phi_k|``. A value below 1e-3 of its tolerance (the solvers' round-off) counts as a zero tail.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from enum import StrEnum

from planner.scvx_settings import SCvxSettings


class StopReason(StrEnum):
    """Why :meth:`planner.scvx.SCvx.solve` ended."""

    CONVERGED = "converged"
    ITERATION_CAP = "iteration cap reached"
    TRUST_REGION_MIN = "trust region below its minimum"


def accept_step(rho: float, Delta: float, settings: SCvxSettings) -> tuple[bool, float]:
    """The ratio test: ``(accepted, next Delta)`` for ratio ``rho`` and trust region ``Delta``."""
    accepted = rho >= settings.rho0
    if rho < settings.rho1:
        return accepted, Delta / settings.shrink
    if rho >= settings.rho2:
        return accepted, min(Delta * settings.grow, settings.trust_region_max)
    return accepted, Delta


def geometric_tail(values: Sequence[float]) -> float:
    """Estimated remaining sum ``v_k theta / (1 - theta)`` of a linearly shrinking sequence.

    ``values``: the sequence so far (non-negative, newest last); ``theta`` is the larger of the
    last two ratios. Fewer than three values, or ``theta >= 1``: ``inf`` (nothing certified).
    """
    if len(values) < 3:
        return math.inf
    a, b, c = values[-3], values[-2], values[-1]
    if b <= 0 or a <= 0:
        return 0.0 if c <= 0 else math.inf
    theta = max(b / a, c / b)
    return c * theta / (1.0 - theta) if theta < 1.0 else math.inf


def certified(
    steps: Sequence[float],
    decreases: Sequence[float],
    merit: float,
    feasible: bool,
    settings: SCvxSettings,
) -> tuple[bool, float, float]:
    """The stopping rule: ``(converged, step_tail, cost_tail)``.

    Parameters
    ----------
    steps : ``d_k`` of the accepted steps so far (scaled, newest last).
    decreases : ``f_k`` of the accepted steps so far.
    merit : ``phi_k`` of the newest iterate.
    feasible : virtual control and slack below ``tol_feasibility``.
    """
    cost_tol = settings.tol_cost * abs(merit)
    step_tail = tail_or_zero(steps, 1e-3 * settings.tol_step)
    cost_tail = tail_or_zero([max(f, 0.0) for f in decreases], 1e-3 * cost_tol)
    done = feasible and step_tail <= settings.tol_step and cost_tail <= cost_tol
    return done, step_tail, cost_tail


def tail_or_zero(values: Sequence[float], floor: float) -> float:
    """:func:`geometric_tail`, or 0 when the newest value is at most ``floor`` (round-off)."""
    return 0.0 if values and values[-1] <= floor else geometric_tail(values)
