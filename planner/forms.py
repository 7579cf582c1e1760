"""Names of the observability bound's forms and Lipschitz methods (importable without cvxpy).

``BoundForm`` (:mod:`planner.observability`): ``"stacked"``, the valid bound over the whole
tube with ``s1 = sigma_min(O_T)``, or ``"paper"``, the per-node form as printed (Eq:Obs_lb2).
``LipschitzMethod`` (:mod:`planner.sensors`): ``"ball"``, ``L = 2 M(xbar, r) / r``
(eq:lips2), or ``"exact"``, the centre-relative constant.
"""

from __future__ import annotations

from typing import Literal

BoundForm = Literal["stacked", "paper"]
LipschitzMethod = Literal["ball", "exact"]
