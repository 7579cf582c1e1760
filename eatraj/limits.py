"""Limits on the planning commands' parameters, checked before anything is solved or written.

The observer Monte Carlo holds every roll-out's states and measurements (``R x (T+1)`` of
each), so ``rollouts`` is bounded by :data:`MAX_ROLLOUTS` (10^6 roll-outs of the Dubins plan
are about 5 GB). ``gamma`` (the total deviation of BTR, state units) and ``lambda_obs`` (the
SCvx observability weight) enter the conic subproblems as parameters: far beyond any value that
changes the plan they only ruin the solver's scaling (``gamma = 1e300`` keeps SCS busy for
minutes), so they are bounded by :data:`MAX_GAMMA` and :data:`MAX_LAMBDA_OBS`. At the bounds
both still solve in the time of the defaults (measured on a loaded machine: ``eatraj plan dubins
--gamma 10000 --rollouts 100`` 7.8 s in all; ``eatraj plan rendezvous --lambda-obs 10000
--rollouts 10`` converged in 11 SCvx iterations, 1.6 s); a ``gamma`` of 1e4 already exceeds the
largest total deviation the Dubins car can reach.

Like the job limits of :mod:`render.limits`, they are lifted by ``EATRAJ_ALLOW_LARGE=1`` or
``eatraj --allow-large ...``.
"""

from __future__ import annotations

from collections.abc import Sequence

from render.limits import ALLOW_LARGE_ENV, allow_large

MAX_ROLLOUTS = 1_000_000
"""Most Monte Carlo roll-outs per plan."""
MAX_GAMMA = 1e4
"""Largest BTR exploration bound ``gamma`` (state units)."""
MAX_LAMBDA_OBS = 1e4
"""Largest SCvx observability weight ``lambda_obs``."""


def _refuse(message: str) -> None:
    raise ValueError(f"{message} (set {ALLOW_LARGE_ENV}=1 or run `eatraj --allow-large ...`)")


def check_rollouts(rollouts: int, limit: int = MAX_ROLLOUTS) -> None:
    """Raise ``ValueError`` for more than ``limit`` roll-outs (unless the limits are lifted)."""
    if rollouts > limit and not allow_large():
        _refuse(f"rollouts is {rollouts:,}, above the limit of {limit:,}")


def check_sweep_bound(key: str, values: Sequence[float], limit: float) -> None:
    """Raise ``ValueError`` when a swept parameter ``key`` exceeds ``limit``."""
    above = [v for v in values if v > limit]
    if above and not allow_large():
        _refuse(f"{key} {above[0]:g} is above the limit of {limit:g}")
