"""The per-plan probability ``delta`` of the chance-constrained keep-out, checked where it is given.

``P( exists t: ||p_t|| < d ) <= delta`` (:mod:`planner.margin`) needs ``delta`` in ``(0, 1)``.
The scenario (:class:`planner.rendezvous_scenario.RendezvousScenario`, importable without cvxpy
and scipy) and the margin both check it with :func:`check_delta`, so this module stays light.
"""

from __future__ import annotations


def check_delta(delta: float) -> float:
    """``delta`` as a float in ``(0, 1)``, else ``ValueError`` naming ``keepout_delta``."""
    if isinstance(delta, bool) or not isinstance(delta, int | float) or not 0.0 < delta < 1.0:
        raise ValueError(f"keepout_delta must lie in (0, 1) (a probability), got {delta!r}")
    return float(delta)
