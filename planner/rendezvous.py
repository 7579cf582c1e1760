"""Estimation-aware rendezvous with a keep-out sphere (sec:sat, solved as in sec:scvx_imp).

Problem (Eq:sat_obs). Clohessy-Wiltshire dynamics (:mod:`planner.cw`, exact ZOH) in the
target's Hill frame, state ``x = [p, v]: [6]``, input ``u: [3]`` (m/s^2), output ``y = p``,
``T + 1 = nodes`` nodes ``x_0 .. x_T`` with ``x_0`` fixed::

    min_u   lambda1 * sum_t c(x_t, u_t)  -  lambda2 * lambda_obs * Dhat_O^l(x_{0:T})
    s.t.    x_{t+1} = A x_t + B u_t,      ||p_t|| >= d   (t = 0..T, keep-out sphere)

* Task cost, quadratic towards the target (the origin)::

      c(x_t, u_t) = p_t' diag(q_position) p_t + q_velocity ||v_t||^2 + r_input ||u_t||^2

  (no input on the last node). The default ``q_position = (3, 1, 3) 1e-3 / m^2`` weighs the
  radial and cross-track offsets three times the along-track one: without the observability
  term the Ego settles at the along-track (V-bar) point of the sphere, the usual approach axis,
  which in CW is also an equilibrium that needs no thrust to hold. The anisotropy is what
  makes the task optimum isolated on the sphere; with an isotropic weight every point of the
  sphere costs the same and SCvx creeps along it for a hundred iterations.
* Observability: the sensor-size envelope ``Lambda(x) = x' Q x + b' x + c`` from an envelope
  file (:class:`planner.sensors.QuadraticSensor`). Default (``bound_form = "certificate"``):
  the certified lower bound of :mod:`planner.certificate` is reported as ``D_lower`` and the
  planner maximizes its concave surrogate (form (b) over every node, itself a valid bound).
  ``"stacked"`` / ``"paper"``: the bound ``D_O^l`` of Eq:Obs_lb2 and its concave
  surrogate ``Dhat_O^l`` (eq:cost1, and eq:cost2 with the affine part, exact Lipschitz
  constant; :mod:`planner.observability`). For CW the linearization is the model, so
  ``Phi_t = A^t`` and ``s1 = sigma_min(O_T)``, ``s2(t) = sigma_max(A^t)`` are constants computed
  once: the surrogate is concave in the trajectory as it stands, and only the keep-out
  constraint needs linearizing.
* Keep-out (:mod:`planner.keepout`): ``g(x) = 1 - ||C x|| / d <= 0`` (dimensionless),
  linearized by SCvx around each iterate as ``g(xbar) + G (x - xbar) <= slack``
  (:mod:`planner.scvx`). ``g`` is concave, so the linearization over-estimates it: every
  subproblem solution with zero slack is outside the sphere (the tangent half-space lies
  outside the sphere). Between the nodes the continuous-time ZOH trajectory is kept out too:
  each node is held outside the sphere by a margin of 1.5 times the inter-sample dip of the
  CW propagation of its steps (``keepout_between_nodes``, on by default), and the plan's
  ``min_intersample_margin`` is measured on a 100-point-per-step propagation. With the
  scenario's ``keepout_delta`` each node is also held out by the chance margin of
  :mod:`planner.margin` (the predicted closed-loop dispersion along the plan), recomputed at
  every SCvx reference.
* Scaling: the subproblem variables are ``x / x_scale``, ``u / u_scale`` with scales derived
  from the problem (:func:`planner.rendezvous_scenario.scales`: initial state, keep-out radius,
  horizon and the time constants of the task weights), so the trust region (in units of
  ``u_scale``), the penalties and the tolerances mean the same at any length or time scale.
* Weights (sec:scvx_imp): ``lambda1 = 0.1``, ``lambda2 = 0.1``, and ``lambda3 = 1e3`` is the
  SCvx penalty on virtual control and slack (:data:`RENDEZVOUS_SCVX`).

Defaults (documented choices where the paper gives none): 150 nodes at ``dt = 2 s`` (a 298 s
approach); ``x_0 = [7, 20, 10] m`` (the paper's) with velocity ``[0.1, -0.05, -0.05] m/s``: the
paper prints ``[10, -5, -5] m/s``, which would carry the Ego kilometres away within the horizon,
so its direction is kept at 1/100 of the magnitude (read as cm/s); ``d = 10 m`` (paper-notes
erratum: the text says 5 m, the figures a 10 m sphere); ``eps = 1`` for the
initial-state sphere of ``D_O`` (see :class:`RendezvousScenario`). The initial SCvx reference holds ``x_0`` at every node with
zero inputs (``initial_reference = "hold"``; ``"drift"``, the unforced rollout, is the other
choice), which assumes nothing about the answer.

Evaluation: the returned trajectory is the exact rollout of the planned inputs
(``model.rollout``), so it satisfies the discrete dynamics to round-off; its distance from the
SCvx iterate is reported. Observer Monte Carlo (:func:`planner.observer.monte_carlo`) draws the
measurements uniformly from the output balls of radius ``Lambda(x_t)``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import cvxpy as cp
import numpy as np

from envelope.envelope_file import QuadraticEnvelope
from envelope.sun import sun_angle
from planner.certificate import CertificateSurrogate, certified_D_lower
from planner.closed_loop import ClosedLoopConfig
from planner.cw import ClohessyWiltshire
from planner.keepout import intersample_margin, intersample_tightening, keepout_constraint
from planner.margin import LoopStart, MarginLoop, chance_tightening, margin_terms
from planner.observability import (
    D_lower,
    observability_factors,
    surrogate_cvx,
    uncertainty_terms,
)
from planner.observer import MonteCarloResult, monte_carlo
from planner.rendezvous_scenario import RENDEZVOUS_SCVX, RendezvousScenario, scales
from planner.scvx import ConvexCost, SCvx, SCvxResult, free_start
from planner.scvx_settings import SCvxSettings
from planner.sensor_error import BALL, RadialError
from planner.sensors import QuadraticSensor
from planner.stage_cost import StageCost


def default_envelope(
    sun: tuple[float, float, float] = (-1.0, 0.0, 0.0),
    curvature: float = 3e-4,
    centre_range: float = 12.0,
    floor: float = 0.05,
) -> QuadraticEnvelope:
    """The shipped default envelope (``data/envelope_default.json``) for a Sun along ``sun``.

    ``Lambda(x) = curvature * ||p - p_*||^2 + floor`` with ``p_* = centre_range * s``: a convex
    quadratic in position only (``Q = curvature [I 0; 0 0]`` is PSD), smallest on the Sun
    side. It stands in for the envelope that the perception pipeline fits, with the shape the
    PnP study in baselines.md reports (error about proportional to range, larger when the
    visible faces are unlit). How the numbers were chosen:

    * ``centre_range = 12 m``, just outside the 10 m keep-out sphere, so that on the sphere
      ``Lambda`` falls monotonically with the Sun angle (``||p - p_*||^2 = d^2 + 144 - 24 d
      cos(angle)``) and is smallest at Sun angle 0, while at a fixed Sun angle it grows with
      range beyond 12 m.
    * ``floor = 0.05 m`` and ``curvature = 3e-4 1/m`` give 5 cm (0.5 % of range) at the lit
      point of the sphere, 19.5 cm (2 %) at the dark point and 31 cm (1.3 %) at the start
      ``[7, 20, 10] m``, the range of relative errors in baselines.md for 0.5-1 px keypoint
      noise at 10-30 m. With the scenario's task weights this makes the sweep
      ``lambda_obs = 0, 1, 2, 3`` end at Sun angles of about 90, 66, 29 and 0 degrees.

    Parameters
    ----------
    sun : ``[3]`` direction from the target to the Sun.
    curvature : ``a`` in 1/m.
    centre_range : ``|p_*|`` in metres.
    floor : ``Lambda(p_*)`` in metres.
    """
    s = np.asarray(sun, dtype=float) / np.linalg.norm(sun)
    p_star = centre_range * s
    Q = np.zeros((6, 6))
    Q[:3, :3] = curvature * np.eye(3)
    b = np.zeros(6)
    b[:3] = -2.0 * curvature * p_star
    c = curvature * float(p_star @ p_star) + floor
    return QuadraticEnvelope(
        Q=Q,
        b=b,
        c=c,
        estimator="hand-set default",
        fit={
            "objective": None,
            "max_violation": None,
            "min_eig_Q": 0.0,
            "n_points": 0,
            "coverage_train": None,
            "coverage_holdout": None,
            "solver": None,
            "seconds": 0.0,
        },
        provenance={
            "dataset": None,
            "manifest_hash": None,
            "created": "planner.rendezvous.default_envelope",
            "version": None,
            "formula": "curvature * ||p - centre_range * sun||^2 + floor",
            "curvature": curvature,
            "centre_range": centre_range,
            "floor": floor,
            "sun": s.tolist(),
        },
    )


@dataclass
class RendezvousPlan:
    """One planned trajectory and its checks.

    Attributes
    ----------
    lambda_obs : weight of the observability term.
    X : ``[T+1, 6]`` rollout of ``U`` from ``x0`` (exact discrete dynamics).
    U : ``[T, 3]`` planned inputs.
    scvx : the SCvx result (its ``X`` is the last iterate).
    rollout_gap : ``max |X - scvx.X|``, how far the iterate is from the exact rollout.
    min_keepout_margin : ``min_t ||p_t|| - d`` on ``X`` (m).
    min_intersample_margin : ``min ||p(t)|| - d`` on the continuous-time ZOH trajectory,
        propagated at 100 instants per step (m).
    final_position : ``p_T`` (m).
    final_sun_angle_deg : Sun angle of ``p_T``.
    D_lower : ``D_O^l`` of ``X`` (Eq:Obs_lb2, with the outer max).
    D_lower_surrogate : the surrogate ``Dhat_O^l`` (eq:cost1, no max) that the planner maximizes.
    task_cost : ``sum_t c(x_t, u_t)`` (unweighted).
    mc : the observer Monte Carlo (:meth:`Rendezvous.evaluate`), or ``None``.
    margin_tolerance : keep-out and rollout-gap tolerance of :attr:`converged` (``1e-7 d``: 1e-6 m for the
        default 10 m sphere).
    between_nodes : whether :attr:`converged` asks the ZOH trajectory between the nodes to stay
        out too (the scenario's ``keepout_between_nodes``).
    margin_terms : the dispersion and bias parts (m), ``[T+1]`` each, of the chance margin of
        :mod:`planner.margin` on ``X`` (the scenario's ``keepout_delta``;
        :func:`planner.margin.margin_terms`), or ``None`` without one.
    """

    lambda_obs: float
    X: np.ndarray
    U: np.ndarray
    scvx: SCvxResult
    rollout_gap: float
    min_keepout_margin: float
    min_intersample_margin: float
    final_position: np.ndarray
    final_sun_angle_deg: float
    D_lower: float
    D_lower_surrogate: float
    task_cost: float
    mc: MonteCarloResult | None = field(default=None)
    margin_tolerance: float = 1e-6
    between_nodes: bool = True
    margin_terms: tuple[np.ndarray, np.ndarray] | None = field(default=None)

    @property
    def chance_margin(self) -> np.ndarray | None:
        """``m_t: [T+1]`` (m), the sum of :attr:`margin_terms`, or ``None``."""
        if self.margin_terms is None:
            return None
        dispersion, bias = self.margin_terms
        return dispersion + bias

    @property
    def converged(self) -> bool:
        """SCvx converged, and the rollout meets the dynamics and the keep-out sphere (at the
        nodes, and between them where the scenario asks for it) to ``margin_tolerance`` m."""
        margin = self.min_keepout_margin
        if self.between_nodes:
            margin = min(margin, self.min_intersample_margin)
        tol = self.margin_tolerance
        return self.scvx.converged and margin >= -tol and self.rollout_gap <= tol

    def summary(self) -> dict[str, Any]:
        """The per-run entry of summary.json (see docs/rendezvous.md)."""
        r = self.scvx
        return {
            "lambda_obs": self.lambda_obs,
            "converged": self.converged,
            "reason": r.reason,
            "iterations": r.iterations,
            "seconds": r.seconds,
            "solve_seconds": r.solve_seconds,
            "compile_seconds": r.compile_seconds,
            "max_virtual_control": r.max_virtual_control,
            "max_keepout_slack": r.max_slack,
            "rollout_gap": self.rollout_gap,
            "min_keepout_margin": self.min_keepout_margin,
            "min_intersample_margin": self.min_intersample_margin,
            "final_position": self.final_position.tolist(),
            "final_sun_angle_deg": self.final_sun_angle_deg,
            "D_lower": self.D_lower,
            "D_lower_surrogate": self.D_lower_surrogate,
            "task_cost": self.task_cost,
            "chance_margin_final": (
                None if self.chance_margin is None else float(self.chance_margin[-1])
            ),
            "history": r.history,
            "mc": None if self.mc is None else self.mc.scalars(),
        }


class Rendezvous:
    """The rendezvous problem with its SCvx subproblem compiled once for every ``lambda_obs``.

    ``lambda_obs`` is a nonnegative ``cp.Parameter`` of the subproblem, so a sweep and repeated
    plans from other initial states re-solve the same compiled problem; ``lambda_obs = 0`` uses
    a leaner task-only subproblem, compiled on first use (:meth:`solver_for`).

    Parameters
    ----------
    scenario : :class:`RendezvousScenario`.
    envelope : the sensor-size envelope (``state_dim`` 6).
    settings : SCvx settings (default :data:`RENDEZVOUS_SCVX`).
    loop : the closed loop whose dispersion sizes the chance margin (``keepout_delta``;
        default :class:`planner.closed_loop.ClosedLoopConfig`).
    free_start : the initial state is a datum that may lie within the keep-out margin (a replan
        from an estimate, :mod:`planner.replan`): the keep-out is imposed from node 1 on
        (:func:`planner.scvx.free_start`).
    sensor_error : the sensor's error model for the chance margin
        (:class:`planner.sensor_error.RadialError`; default the envelope's ball noise).

    Attribute ``loop_start``: ``None`` (the margin's recursion starts from ``P0`` at node 0), or a
    replan's :class:`planner.margin.LoopStart`, set by :mod:`planner.replan` before each solve.
    Attribute ``margin_loop``: the :class:`planner.margin.MarginLoop` of ``loop`` and
    ``sensor_error`` (both read-only properties of it), whose LQR gains are cached per horizon.
    """

    def __init__(
        self,
        scenario: RendezvousScenario,
        envelope: QuadraticEnvelope,
        settings: SCvxSettings = RENDEZVOUS_SCVX,
        loop: ClosedLoopConfig | None = None,
        free_start: bool = False,
        sensor_error: RadialError = BALL,
    ) -> None:
        if envelope.state_dim != 6:
            raise ValueError(f"envelope: state_dim is {envelope.state_dim}, the rendezvous needs 6")
        self.scenario = sc = scenario
        self.model = ClohessyWiltshire(sc.dt, sc.mean_motion)
        self.sensor = QuadraticSensor.from_envelope(envelope)
        self.T = sc.nodes - 1
        self._A = np.broadcast_to(self.model.A, (self.T, 6, 6))
        # bound_form "certificate" (planner.certificate): the surrogate is the certified bound's
        # form (b) over every node; "stacked" / "paper": Eq:Obs_lb2 with CW's constant s1, s2.
        self._certificate = None
        if sc.bound_form == "certificate":
            self._certificate = CertificateSurrogate(self.model, self.sensor, self.T, sc.eps)
        else:
            self._factors = factors = observability_factors(self._A, self.model.C, sc.bound_form)
            self._s1_eps = factors.s1 * sc.eps
            self._r = factors.s2 * sc.eps  # [T+1] radii of the Lipschitz term
        self._W = np.diag([*sc.q_position, sc.q_velocity, sc.q_velocity, sc.q_velocity])
        self.lambda_obs = cp.Parameter(nonneg=True, value=0.0, name="lambda_obs")
        self.settings = settings
        self.margin_loop = MarginLoop(
            self.model, self.sensor, ClosedLoopConfig() if loop is None else loop, sensor_error
        )
        self.free_start = free_start
        self.loop_start: LoopStart | None = None  # a replan's margin start (planner.replan)
        # the full cost is stage-wise with the certificate surrogate (the other bound forms sum
        # per-node norms, which RICCATI does not take)
        stage = self._stage_cost if self._certificate is not None else None
        self.solver = self._make_solver(self._cost_cvx, stage)
        self._task_solver: SCvx | None = None

    @property
    def loop(self) -> ClosedLoopConfig:
        """The closed loop of the chance margin, :attr:`margin_loop`'s (read-only, so that its
        cached LQR gains are always this loop's)."""
        return self.margin_loop.cfg

    @property
    def sensor_error(self) -> RadialError:
        """The sensor's error model of the chance margin, :attr:`margin_loop`'s."""
        return self.margin_loop.error

    def _make_solver(self, cost: ConvexCost, stage_cost: Callable[[], StageCost] | None) -> SCvx:
        """SCvx on this scenario with the convex cost ``cost`` (cvxpy) and its stage-wise form
        ``stage_cost`` where it has one (``None``: the cvxpy path only)."""
        sc = self.scenario
        L_p, L_v, L_u = scales(sc)
        tighten = intersample_tightening(self.model, sc.keepout_radius)
        chance = None
        if sc.keepout_delta is not None:
            chance = chance_tightening(
                self.margin_loop, sc.keepout_radius, sc.keepout_delta, lambda: self.loop_start
            )
        keepout = keepout_constraint(
            sc.keepout_radius, tighten if sc.keepout_between_nodes else None, chance
        )
        if self.free_start:
            keepout = free_start(keepout)
        return SCvx(
            self.model,
            self.T,
            cost,
            self._cost_value,
            [keepout],
            self.settings,
            x_scale=np.array([L_p] * 3 + [L_v] * 3),
            u_scale=np.full(3, L_u),
            stage_cost=stage_cost,
        )

    def _task_stage_cost(self) -> StageCost:
        """:meth:`_task_cvx` stage-wise (:class:`planner.stage_cost.StageCost`)."""
        sc = self.scenario
        bound = None if sc.max_range is None else (np.eye(3, 6), float(sc.max_range))
        return StageCost(
            Q=2.0 * sc.lambda1 * self._W,
            q=np.zeros(6),
            R=2.0 * sc.lambda1 * sc.r_input * np.eye(3),
            norm_bound=bound,
        )

    def _stage_cost(self) -> StageCost:
        """:meth:`_cost_cvx` stage-wise for ``bound_form = "certificate"`` at the current
        ``lambda_obs``: ``-lambda2 lambda_obs Dhat`` adds ``2 w Lambda(x_t)`` per node (``Q = F F'``
        of the sensor's convex form) and ``w s eps max_t(||g_y(x_t)|| + reach_t)``, with
        ``w = lambda2 lambda_obs``."""
        sc, cert, sensor = self.scenario, self._certificate, self.sensor
        task = self._task_stage_cost()
        w = sc.lambda2 * float(self.lambda_obs.value)
        if w == 0.0:  # no weight: the epigraph would be free (solver_for(0) avoids this case)
            return task
        Q_s = sensor.F @ sensor.F.T
        sep_eps = cert.separation * cert.eps
        return StageCost(
            Q=task.Q + 4.0 * w * Q_s,
            q=2.0 * w * sensor.b,
            R=task.R,
            constant=2.0 * w * (self.T + 1) * sensor.c - w * sep_eps,
            M=2.0 * cert.Q_y.T @ cert.C,
            m0=np.asarray(cert.b_y, dtype=float),
            reach=cert.reach,
            c_mu=w * sep_eps,
            norm_bound=task.norm_bound,
        )

    def solver_for(self, lambda_obs: float) -> SCvx:
        """The compiled SCvx for a weight: :attr:`solver` (with the observability term, the
        weight a parameter), or for ``lambda_obs = 0`` a leaner one without it, compiled on
        first use: at weight 0 the full subproblem keeps 150 observability cones whose
        epigraph variables are free, on which QOCO failed (and the task-only subproblem is a
        QP)."""
        if lambda_obs > 0:
            return self.solver
        if self._task_solver is None:
            self._task_solver = self._make_solver(self._task_cvx, self._task_stage_cost)
        return self._task_solver

    # -------------------------------------------------------------- costs
    def task_cost(self, X: np.ndarray, U: np.ndarray) -> float:
        """``sum_t c(x_t, u_t)``; ``X: [T+1, 6]``, ``U: [T, 3]``."""
        return float(np.sum(X * (X @ self._W)) + self.scenario.r_input * np.sum(U**2))

    def D_lower_surrogate(self, X: np.ndarray) -> float:
        """``Dhat_O^l(X)`` (eq:cost1, no max), the value of the surrogate in the objective
        (equal to ``D_lower(..., clip=False)``, with the constant ``s1``, ``s2`` of CW; for
        ``bound_form = "certificate"``, :class:`planner.certificate.CertificateSurrogate`)."""
        if self._certificate is not None:
            return self._certificate.value(X)
        terms = uncertainty_terms(
            self.sensor, X, self._factors.s2, self.scenario.eps, self.scenario.lipschitz
        )
        return float(np.sum(self._s1_eps) - np.sum(terms))

    def D_lower(self, X: np.ndarray, U: np.ndarray) -> float:
        """The valid bound reported for a plan: :func:`planner.certificate.certified_D_lower`
        (weighted nodes, forms (a) and (b)) for ``bound_form = "certificate"``, else Eq:Obs_lb2."""
        sc = self.scenario
        if self._certificate is not None:
            return certified_D_lower(self.model, self.sensor, X, U, sc.eps).value
        return D_lower(self.sensor, X, self._A, self.model.C, sc.eps, sc.bound_form, sc.lipschitz)

    def _task_cvx(self, X: cp.Expression, U: cp.Expression) -> tuple[cp.Expression, list]:
        """``lambda1`` times the task cost, and the ``max_range`` constraints if any."""
        sc = self.scenario
        task = (
            cp.sum(cp.square(X[:, :3]) @ np.asarray(sc.q_position))
            + sc.q_velocity * cp.sum_squares(X[:, 3:])
            + sc.r_input * cp.sum_squares(U)
        )
        aux = [] if sc.max_range is None else [cp.norm(X[:, :3], 2, axis=1) <= sc.max_range]
        return sc.lambda1 * task, aux

    def _cost_cvx(self, X: cp.Expression, U: cp.Expression) -> tuple[cp.Expression, list]:
        sc = self.scenario
        task, aux = self._task_cvx(X, U)
        if self._certificate is not None:
            D_hat, obs_aux = self._certificate.cvx(X), []
        else:
            D_hat, obs_aux = surrogate_cvx(self.sensor, X, self._s1_eps, self._r, sc.lipschitz)
        return task - sc.lambda2 * self.lambda_obs * D_hat, [*obs_aux, *aux]

    def _cost_value(self, X: np.ndarray, U: np.ndarray) -> float:
        sc = self.scenario
        value = sc.lambda1 * self.task_cost(X, U)
        lam = float(self.lambda_obs.value)
        return value - sc.lambda2 * lam * self.D_lower_surrogate(X) if lam else value

    # -------------------------------------------------------------- planning
    def check_start(self, x0: np.ndarray) -> np.ndarray:
        """Validate an initial state (finite, 6 entries, outside the keep-out sphere, within
        ``max_range``)."""
        x0 = np.asarray(x0, dtype=float)
        if x0.shape != (6,) or not np.all(np.isfinite(x0)):
            raise ValueError(f"initial state must be 6 finite numbers, got {x0.tolist()}")
        rng = float(np.linalg.norm(x0[:3]))
        d, R = self.scenario.keepout_radius, self.scenario.max_range
        if rng <= d:
            raise ValueError(
                f"initial position {x0[:3].tolist()} is inside the keep-out sphere "
                f"(range {rng:.3g} m <= radius {d:.3g} m)"
            )
        if R is not None and rng > R:
            raise ValueError(
                f"initial position {x0[:3].tolist()} is beyond max_range (range {rng:.3g} m > "
                f"{R:.3g} m)"
            )
        return x0

    def initial_reference(self, x0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The first SCvx reference from ``x0: [6]`` (the scenario's ``initial_reference``):
        ``X_ref: [T+1, 6]``, ``x0`` at every node (``"hold"``) or its unforced rollout
        (``"drift"``), and ``U_ref: [T, 3]``, zero."""
        U_ref = np.zeros((self.T, 3))
        if self.scenario.initial_reference == "hold":
            return np.tile(x0, (self.T + 1, 1)), U_ref
        return self.model.rollout(x0, U_ref), U_ref

    def plan(self, lambda_obs: float, x0: np.ndarray | None = None) -> RendezvousPlan:
        """Plan with SCvx from the scenario's initial reference; ``x0`` defaults to its own.

        Raises
        ------
        ValueError
            For a bad ``lambda_obs`` or initial state (non-finite, inside the sphere).
        RuntimeError
            When no solver solves a subproblem.
        """
        if not (math.isfinite(lambda_obs) and lambda_obs >= 0):
            raise ValueError(f"lambda_obs must be finite and >= 0, got {lambda_obs}")
        x0 = self.check_start(self.scenario.x0 if x0 is None else x0)
        self.lambda_obs.value = float(lambda_obs)
        result = self.solver_for(float(lambda_obs)).solve(x0, *self.initial_reference(x0))
        X = self.model.rollout(x0, result.U)
        P = X[:, :3]
        return RendezvousPlan(
            lambda_obs=float(lambda_obs),
            X=X,
            U=result.U,
            scvx=result,
            rollout_gap=float(np.abs(X - result.X).max()),
            min_keepout_margin=float(
                np.min(np.linalg.norm(P, axis=1)) - self.scenario.keepout_radius
            ),
            min_intersample_margin=intersample_margin(
                self.model, X, result.U, self.scenario.keepout_radius
            ),
            final_position=P[-1].copy(),
            final_sun_angle_deg=float(np.degrees(sun_angle(P[-1], self.scenario.sun_unit))),
            D_lower=self.D_lower(X, result.U),
            D_lower_surrogate=self.D_lower_surrogate(X),
            task_cost=self.task_cost(X, result.U),
            margin_tolerance=1e-7 * self.scenario.keepout_radius,
            between_nodes=self.scenario.keepout_between_nodes,
            margin_terms=self.margin_terms(X, result.U),
        )

    def margin_terms(self, X: np.ndarray, U: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """The dispersion and bias parts (m), ``[T+1]`` each, of the chance margin of
        :mod:`planner.margin` on ``X: [T+1, 6]``, ``U: [T, 3]`` for the scenario's
        ``keepout_delta`` (from :attr:`loop_start`), or ``None`` when it has none."""
        delta = self.scenario.keepout_delta
        if delta is None:
            return None
        return margin_terms(self.margin_loop, X, U, delta, self.loop_start)

    def chance_margin(self, X: np.ndarray, U: np.ndarray) -> np.ndarray | None:
        """``m_t: [T+1]`` (m), the sum of :meth:`margin_terms`, or ``None``."""
        terms = self.margin_terms(X, U)
        return None if terms is None else terms[0] + terms[1]

    def evaluate(self, plan: RendezvousPlan, rollouts: int, seed: int, run_index: int) -> None:
        """Observer Monte Carlo along ``plan`` (:func:`planner.observer.monte_carlo`, stored in
        ``plan.mc``): the truth follows the plan, ``xhat_0 = x_0``, the default poles,
        measurements uniform in the balls of radius ``Lambda(x_t)`` from the stream
        ``SeedSequence([seed, run_index])``.

        Raises
        ------
        ValueError
            When the envelope is negative somewhere on the plan (not a size).
        """
        sizes = self.sensor.size(plan.X)
        if np.min(sizes) < 0:
            t = int(np.argmin(sizes))
            raise ValueError(
                f"envelope is negative ({sizes[t]:.3g} m) at node {t} of the "
                f"lambda_obs = {plan.lambda_obs:g} plan; it must bound a set size"
            )
        plan.mc = monte_carlo(self.model, self.sensor, plan.X, plan.U, rollouts, seed, run_index)
