"""Receding-horizon replanning: every ``N`` nodes SCvx re-solves the rendezvous from the estimate.

Problem and notation. A rendezvous plan ``xbar: [T+1, 6]``, ``ubar: [T, 3]`` (Eq:sat_obs,
:mod:`planner.rendezvous`) is flown in closed loop by ``R`` roll-outs (:mod:`planner.closed_loop`),
each with its own nominal ``xbar^r, ubar^r`` (at first the plan). With the replanning interval
``N``, at the nodes ``t = N, 2N, ...`` with ``t <= T - 2`` every roll-out re-solves Eq:sat_obs
over the remaining nodes ``t..T`` (``T' = T - t`` steps) from its estimate ``x_0' = xhat_t^r``
(after the correction with ``y_t``), with the plan's ``lambda_obs``, the same task weights,
keep-out sphere (its between-node margin, and the chance margin where the scenario has one),
``max_range`` and envelope cost, warm-started from the rest of its current nominal
``(xbar^r_{t:T}, ubar^r_{t:T-1})``. The new nominal, the exact rollout of the new inputs from
``xhat_t^r``, replaces ``xbar^r, ubar^r`` from ``t`` on; the tracking LQR then commands
``u_t = ubar'_0`` at ``t`` (``xbar'_0 = xhat_t``).

* Gains. The LQR of :mod:`planner.lqr` runs backward from ``P_T = Q_T``; the model (CW, time
  invariant) and the weights are unchanged by a replan and the end node stays ``T``, so the
  gains of the remaining horizon are the tail ``K_{t:T-1}`` of the original recursion (test):
  a flight keeps its gains.
* Start node. ``x_0' = xhat_t`` is a datum and may lie within the keep-out margin (plans ride
  the sphere for most of the approach, and the estimate is off by centimetres): the keep-out is
  imposed from node 1 on (``Rendezvous(free_start=True)``, :func:`planner.scvx.free_start`);
  otherwise the row of node 0 keeps a slack no input can remove and SCvx never certifies.
* Chance margin (``keepout_delta``). The replan's margin continues the plan's recursion of
  :mod:`planner.margin` instead of restarting it from ``P0`` at ``t``: its start
  (:meth:`Replanner.start`, :func:`planner.margin.loop_start`) is the state after the correction
  at ``t`` predicted along the nominal the roll-out has flown (the covariance of the deviation
  and the estimation error, the filter's covariance, the response to the biases so far), with
  Boole's allocation of the whole plan (planner.margin, "Replans", for why the prediction). A
  replan from the plan's own node with no error so has the plan's margin from ``t + 1`` on and
  returns the rest of the plan (test; restarted from ``P0`` the default plans' inputs moved by
  up to 0.16 m/s^2). The sensor error model is the ``sensor_error`` option, the plan stage's.
* Objective. The task cost is a sum over nodes, so with no disturbance and a perfect sensor a
  ``lambda_obs = 0`` replan returns the rest of the plan (to SCvx's tolerance, test). The
  observability bound is not: ``D_lower`` of the remaining horizon from ``xhat_t`` is another
  function than the tail of the whole plan's, so an estimation-aware replan re-optimizes what
  is left to observe and may leave the old plan even without disturbance.
* DPP. One remaining-horizon problem per replanning node ``t`` (a :class:`Rendezvous` with
  ``nodes = T - t + 1`` and the original problem's variable scales, so that the trust region
  and tolerances mean the same), compiled once and shared by every plan (``lambda_obs`` is its
  parameter; ``0`` its lean task-only subproblem) and every roll-out: a replan only writes new
  values (``x_init``, the reference) into the compiled parameters.
* Adoption. A replan is adopted when SCvx certifies convergence or returns a keep-out slack
  within ``tol_feasibility``; otherwise, or when no solver solves a subproblem, the roll-out
  keeps its nominal. Every replan's wall time, SCvx iterations and outcome are recorded
  (:func:`planner.closed_loop.replan_cost`).
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any

import numpy as np

from envelope.envelope_file import QuadraticEnvelope
from planner.closed_loop import check_replan_interval
from planner.margin import LoopStart, loop_start
from planner.rendezvous import Rendezvous
from planner.rendezvous_scenario import RendezvousScenario, scales


class Replanner:
    """The remaining-horizon problems of one scenario, compiled on first use per node ``t``.

    Parameters
    ----------
    scenario, envelope : those of the plans' :class:`Rendezvous`.
    options : its other keyword arguments (``settings``, ``loop``, ...), the plans' own.
    """

    def __init__(
        self, scenario: RendezvousScenario, envelope: QuadraticEnvelope, **options: Any
    ) -> None:
        self.scenario, self.envelope, self.options = scenario, envelope, options
        self.T = scenario.nodes - 1
        self._scales = scales(scenario)
        self._problems: dict[int, Rendezvous] = {}

    def problem(self, t: int) -> Rendezvous:
        """The problem over nodes ``t..T`` (``T - t`` steps, ``0 < t <= T - 2``)."""
        if not 0 < t <= self.T - 2:
            raise ValueError(f"replanning node {t} outside 1..{self.T - 2}")
        if t not in self._problems:
            L_p, L_v, L_u = self._scales
            sc = dataclasses.replace(
                self.scenario,
                nodes=self.T - t + 1,
                position_scale=L_p,
                velocity_scale=L_v,
                input_scale=L_u,
            )
            self._problems[t] = Rendezvous(sc, self.envelope, free_start=True, **self.options)
        return self._problems[t]

    def start(self, t: int, X: np.ndarray, U: np.ndarray) -> LoopStart | None:
        """The chance margin's start at node ``t`` (:func:`planner.margin.loop_start`) along the
        nominal a roll-out has flown, ``X: [T+1, 6]``, ``U: [T, 3]``; ``None`` without
        ``keepout_delta``."""
        if self.scenario.keepout_delta is None:
            return None
        return loop_start(self.problem(t).margin_loop, X, U, t)

    def resolve(
        self,
        t: int,
        lambda_obs: float,
        x0: np.ndarray,
        X: np.ndarray,
        U: np.ndarray,
        start: LoopStart | None = None,
    ) -> tuple[np.ndarray | None, np.ndarray | None, dict[str, Any]]:
        """One replan at node ``t`` from ``x0: [6]``, warm-started from ``X: [T-t+1, 6]``,
        ``U: [T-t, 3]``, its chance margin from ``start`` (:meth:`start`; ``None``: from ``P0``
        at ``t``, as a fresh plan).

        Returns
        -------
        X_new : ``[T-t+1, 6]`` rollout of ``U_new`` from ``x0``, or ``None`` (not adopted).
        U_new : ``[T-t, 3]`` or ``None``.
        record : ``t``, ``iterations``, ``seconds`` (wall), ``converged``, ``adopted``.
        """
        problem = self.problem(t)
        clock = time.perf_counter()
        problem.lambda_obs.value = float(lambda_obs)
        problem.loop_start = start
        try:
            result = problem.solver_for(float(lambda_obs)).solve(x0, X, U)
        except RuntimeError:  # no solver solved a subproblem: keep the nominal
            record = {"t": t, "iterations": 0, "converged": False, "adopted": False}
            return None, None, record | {"seconds": time.perf_counter() - clock}
        adopted = result.converged or result.max_slack <= problem.settings.tol_feasibility
        X_new = problem.model.rollout(x0, result.U) if adopted else None
        record = {
            "t": t,
            "iterations": result.iterations,
            "seconds": time.perf_counter() - clock,
            "converged": bool(result.converged),
            "adopted": bool(adopted),
        }
        return X_new, result.U if adopted else None, record

    def policy(self, lambda_obs: float, interval: int) -> ReplanPolicy:
        """The replanning policy of one plan (its ``lambda_obs``) for :class:`Flight`."""
        return ReplanPolicy(self, float(lambda_obs), check_replan_interval(interval))


@dataclasses.dataclass
class ReplanPolicy:
    """Replans of one plan's roll-outs every ``interval`` nodes (module docstring); the
    ``replan`` argument of :class:`planner.closed_loop.Flight`."""

    replanner: Replanner
    lambda_obs: float
    interval: int

    def __call__(
        self, t: int, xhat: np.ndarray, Xnom: np.ndarray, Unom: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, list[dict[str, Any]]]:
        """Replan every roll-out at node ``t``: ``xhat: [R, 6]``, the nominals
        ``Xnom: [R, T+1, 6]``, ``Unom: [R, T, 3]`` -> the new rest ``[R, T-t+1, 6]``,
        ``[R, T-t, 3]`` (unchanged rows where a replan is not adopted) and one record per
        roll-out (with its index ``rollout``). Each replan's margin starts from the state its
        roll-out's nominal predicts at ``t`` (:meth:`Replanner.start`)."""
        X, U = Xnom[:, t:].copy(), Unom[:, t:].copy()
        records = []
        for r in range(xhat.shape[0]):
            start = self.replanner.start(t, Xnom[r], Unom[r])
            Xr, Ur, rec = self.replanner.resolve(t, self.lambda_obs, xhat[r], X[r], U[r], start)
            if Xr is not None:
                X[r], U[r] = Xr, Ur
            records.append(rec | {"rollout": r})
        return X, U, records
