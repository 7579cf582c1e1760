"""Parameters of the rendezvous scenario (:mod:`planner.rendezvous`), importable without cvxpy.

They are the ``[scenario]`` and ``[scvx]`` tables of ``eatraj plan rendezvous``; the module
docstring of :mod:`planner.rendezvous` explains the problem and each default.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from planner.chance import check_delta
from planner.scvx_settings import SCvxSettings

RENDEZVOUS_SCVX = SCvxSettings(
    penalty=1e3,
    trust_region=1.0,
    trust_region_max=1e2,
    tol_cost=1e-7,
    tol_step=1e-6,
    max_iterations=200,
    solver="RICCATI",
    fallback_solvers=("QOCO", "CLARABEL", "SCS"),
)
"""SCvx settings of the scenario: ``lambda3 = 1e3``; the trust region is in units of the
input scale (:func:`scales`); ``tol_step = 1e-6`` puts the end point within 1e-6 scales of the
limit (23 um here; 2.3 mm on a task 100 times larger, where 1e-5 left it 8 mm from an
independent optimum). The structured interior-point method ``RICCATI``
(:mod:`planner.riccati_ipm`) first, where the cost comes stage-wise: on the identical
subproblems it took 0.38 of QOCO's time and 0.20 of Clarabel's, with no failures in 114
instances (``benchmarks/bench_solvers.py``). QOCO, Clarabel, then SCS take over when it does
not end ``optimal`` or cannot take the subproblem. ``max_iterations = 200``: with the pipeline's
default envelope (960-state grid, four calibration cells) ``lambda_obs = 3`` settles on the
certified rule at iteration 102, the slow slide along the keep-out sphere (docs/rendezvous.md);
with 100 it stopped two iterations short, feasible but not certified."""


@dataclass(frozen=True)
class RendezvousScenario:
    """Parameters of the rendezvous problem (the choices are explained in :mod:`planner.rendezvous`).

    Attributes
    ----------
    nodes : ``T + 1``, number of trajectory nodes (150 is the reference size).
    dt : step in seconds.
    mean_motion : CW ``n`` in 1/s.
    x0 : initial state ``[p (m), v (m/s)]``.
    keepout_radius : ``d`` in metres.
    max_range : ``R`` in metres, or ``None``: every node keeps ``||p_t|| <= R`` (a convex
        constraint of the subproblem), e.g. the largest range where the sensor envelope was
        measured, so that the plan does not exploit the envelope's extrapolation.
    sun : unit vector from the target towards the Sun (Hill frame); normalized on use.
    q_position : task weights on ``(x, y, z)`` position, 1/m^2.
    q_velocity : task weight on velocity, s^2/m^2.
    r_input : task weight on the input, s^4/m^2.
    lambda1, lambda2 : weights of the task cost and of the observability term.
    eps : radius of the initial-state sphere of ``D_O`` and its bound (state units; m and m/s).
        Default 1: a hand-over uncertainty of 1 m (five times the 0.2 m per axis of
        :data:`planner.disturbances.DEFAULT_P0_DIAG`), at which the certified bound is positive
        on every default plan; the true ``D_O`` is 0 below about 0.3-0.5 (docs/rendezvous.md,
        Certificate).
    lipschitz : ``"exact"`` (closed form of the quadratic envelope) or ``"ball"`` (``2M/r``).
    bound_form : ``"certificate"`` (:mod:`planner.certificate`, the certified bound and its
        concave surrogate), ``"stacked"`` (Eq:Obs_lb2 with ``sigma_min(O_T)``, valid, 0 on the
        plans) or ``"paper"`` (as printed).
    position_scale, velocity_scale, input_scale : variable scaling of the subproblem (m, m/s,
        m/s^2); ``None`` (default) derives each from the problem (:func:`scales`).
    initial_reference : the first SCvx reference, with zero inputs: ``"hold"`` repeats ``x0``
        at every node (not dynamically consistent: the virtual control absorbs that in the
        first iteration), ``"drift"`` is the unforced rollout from ``x0``. Neither assumes
        anything about the answer; ``"hold"`` converged in fewer iterations (10 vs 15 for
        ``lambda_obs = 1``).
    keepout_between_nodes : keep the continuous-time ZOH trajectory outside the sphere, not
        only the nodes (a conservative node margin, :mod:`planner.keepout`); ``False`` imposes
        the keep-out at the nodes only.
    keepout_delta : per-plan probability ``delta`` of entering the sphere in closed loop, or
        ``None`` (default: no margin, the plans of the keep-out alone). With a value in
        ``(0, 1)`` every node is held at ``d + m_t``, the chance margin of the predicted
        closed-loop dispersion (:mod:`planner.margin`, docs/rendezvous.md "Safe keep-out").
    """

    nodes: int = 150
    dt: float = 2.0
    mean_motion: float = 0.00113  # planner.cw.MEAN_MOTION (not imported: keeps this light)
    x0: tuple[float, ...] = (7.0, 20.0, 10.0, 0.1, -0.05, -0.05)
    keepout_radius: float = 10.0
    max_range: float | None = None
    sun: tuple[float, ...] = (-1.0, 0.0, 0.0)
    q_position: tuple[float, ...] = (3e-3, 1e-3, 3e-3)
    q_velocity: float = 1.0
    r_input: float = 1e3
    lambda1: float = 0.1
    lambda2: float = 0.1
    eps: float = 1.0
    lipschitz: Literal["exact", "ball"] = "exact"
    bound_form: Literal["certificate", "stacked", "paper"] = "certificate"
    position_scale: float | None = None
    velocity_scale: float | None = None
    input_scale: float | None = None
    initial_reference: Literal["hold", "drift"] = "hold"
    keepout_between_nodes: bool = True
    keepout_delta: float | None = None

    def __post_init__(self) -> None:
        if self.keepout_delta is not None:
            check_delta(self.keepout_delta)
        if self.nodes < 3:
            raise ValueError(f"nodes must be at least 3, got {self.nodes}")
        if len(self.x0) != 6:
            raise ValueError(f"x0 must have 6 entries [p, v], got {len(self.x0)}")
        if len(self.sun) != 3 or not np.linalg.norm(self.sun) > 0:
            raise ValueError(f"sun must be a nonzero 3-vector, got {list(self.sun)}")
        if len(self.q_position) != 3 or min(self.q_position) < 0:
            raise ValueError(f"q_position must be 3 nonnegative weights, got {self.q_position}")
        positive = {
            "dt": self.dt,
            "mean_motion": self.mean_motion,
            "keepout_radius": self.keepout_radius,
            "r_input": self.r_input,
            "lambda1": self.lambda1,
            "eps": self.eps,
        }
        for key in ("position_scale", "velocity_scale", "input_scale"):
            if getattr(self, key) is not None:
                positive[key] = getattr(self, key)
        for key, value in positive.items():
            if not (isinstance(value, int | float) and np.isfinite(value) and value > 0):
                raise ValueError(f"{key} must be positive, got {value}")
        if self.q_velocity < 0 or self.lambda2 < 0:
            raise ValueError("q_velocity and lambda2 must be nonnegative")
        if self.max_range is not None and not self.max_range > self.keepout_radius:
            raise ValueError(
                f"max_range ({self.max_range}) must exceed keepout_radius ({self.keepout_radius})"
            )

    @property
    def sun_unit(self) -> np.ndarray:
        """``s: [3]``, the Sun direction normalized."""
        s = np.asarray(self.sun, dtype=float)
        return s / np.linalg.norm(s)


def scales(sc: RendezvousScenario) -> tuple[float, float, float]:
    """Position, velocity and input scales ``(L_p, L_v, L_u)`` of the subproblem variables.

    Derived from the problem, each replaced by the scenario's own value where it sets one:

    * ``L_p = max(||p_0||, d)``: the initial range or the keep-out radius;
    * ``tau = min(T dt, (r_input / max q_position)^(1/4), sqrt(r_input / q_velocity))``: the
      horizon, or the time constants of the task weights if shorter (an input ``u`` held for
      ``tau`` costs as much as the offset ``u tau^2`` or the velocity ``u tau`` it makes);
    * ``L_v = max(||v_0||, L_p / tau)``, ``L_u = max(L_v / tau, L_p / tau^2)``.

    The rule is dimensionally consistent, so a task in other units (lengths or times scaled)
    gets scaled variables of the same size. The scenario has no input bound; with one,
    ``L_u`` would be the smaller of the two. For the default: 23.4 m, 0.97 m/s, 0.041 m/s^2.
    """
    p0, v0 = np.asarray(sc.x0[:3]), np.asarray(sc.x0[3:])
    L_p = max(float(np.linalg.norm(p0)), sc.keepout_radius)
    tau = (sc.nodes - 1) * sc.dt
    if max(sc.q_position) > 0:
        tau = min(tau, (sc.r_input / max(sc.q_position)) ** 0.25)
    if sc.q_velocity > 0:
        tau = min(tau, (sc.r_input / sc.q_velocity) ** 0.5)
    L_v = max(float(np.linalg.norm(v0)), L_p / tau)
    L_u = max(L_v / tau, L_p / tau**2)
    return (
        L_p if sc.position_scale is None else sc.position_scale,
        L_v if sc.velocity_scale is None else sc.velocity_scale,
        L_u if sc.input_scale is None else sc.input_scale,
    )


def random_starts(count: int, seed: int) -> np.ndarray:
    """Seeded initial states outside the default 10 m sphere for robustness checks: ``[count, 6]``,
    directions uniform on the sphere, ranges uniform in 12-30 m, velocity components uniform in
    +-0.1 m/s, from ``SeedSequence([seed, 0])`` (tests/test_rendezvous.py,
    benchmarks/bench_solvers.py)."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0]))
    direction = rng.standard_normal((count, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    position = direction * rng.uniform(12.0, 30.0, (count, 1))
    return np.hstack([position, rng.uniform(-0.1, 0.1, (count, 3))])
