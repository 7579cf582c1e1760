"""Closed-loop guidance along a plan: truth, estimator and tracking LQR, step-synchronous.

Problem and notation. A rendezvous plan ``xbar: [T+1, 6]``, ``ubar: [T, 3]`` is flown by ``R``
roll-outs at once (arrays ``[R, T+1, 6]``) on the exact-ZOH Clohessy-Wiltshire model
(:mod:`planner.cw`) with the disturbances of :mod:`planner.disturbances`. At every node ``t``:

1. the sensor measures at the **true** state: ``Y_t = measure(t, X_t)``, ``X_t: [R, 6]``,
   ``Y_t: [R, 3]`` (a NaN row is a missing measurement, e.g. a rejected PnP estimate);
2. the estimator corrects with ``Y_t`` (the Kalman filter of :mod:`planner.kalman`, with
   ``R_t = (Lambda(xpred)^2 / 5) I`` (``filter_noise = "ball"``, the envelope's uniform-ball
   noise) or the rendered sensor's calibrated error model with ``n`` the predicted line of sight
   (``"calibrated"``, :meth:`planner.sensor_error.RadialError.filter_covariance`) and
   innovation gating, or the Luenberger observer of
   :mod:`planner.observer`, predictor form, gains by pole placement, no gate);
3. the controller commands ``u_t = sat(ubar_t - K_t (xhat_t - xbar_t))`` (:mod:`planner.lqr`,
   Bryson weights, terminal weight ``terminal_weight * Q``);
4. the thrusters apply ``u_act_t`` (execution error) and the truth steps with the process noise
   ``w_t``; the estimator predicts with the command ``u_t``.

Because the sensor is a callback that sees the true states of one node, a caller can render
those states (all roll-outs of all plans of a node as one batch, :func:`fly`) before the loop
goes on. The initial truth is ``x_0 = xbar_0 + e_0``, ``e_0 ~ N(0, P0)``, and
``xhat_0 = xbar_0``, ``P_0 = P0``. With no disturbance and a perfect sensor the truth is the plan.

Replanning (optional, off by default): a policy (:mod:`planner.replan`) called every
``replan_interval`` nodes between steps 1 and 2 re-solves the plan from each roll-out's estimate;
each roll-out then has its own nominal ``xbar^r: [T+1, 6]``, ``ubar^r: [T, 3]`` (the plan until
its first replan), which the LQR tracks with the gains of the original recursion (the remaining
horizon's gains are their tail). The metrics still measure against the plan (its end, its
delta-v) and add the cost per replan (:func:`replan_cost`).

Keep-out between nodes: within each step the truth is also propagated to ``substeps - 1``
interior instants ``t + j dt / substeps`` (exact ZOH over ``j dt / substeps`` with the same
held acceleration), so a roll-out that dips into the sphere between two nodes is counted.

Metrics (:meth:`Flight.metrics`; every mean has its standard error over roll-outs,
``std / sqrt(R)``): terminal position and velocity error against ``xbar_T`` (and the position
estimation error at the last node, which bounds how well any controller can arrive), minimum true
distance to the target and keep-out violations (number of roll-outs, depth ``d - min ||p||``),
delta-v used (``dt sum ||u_act||``) against planned, mean (over nodes) and max estimation error
``||xhat_t - x_t||`` over the full state (m and m/s, as :mod:`planner.observer`), Kalman NEES
(average and its 95 % chi-square band for ``R`` roll-outs), share of the measurements inside the
predicted set (``||y - p|| <= Lambda(x)`` at the true state), gated and missing counts.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal, Protocol

import numpy as np

from planner import kalman
from planner.cw import ClohessyWiltshire, cw_continuous, zoh
from planner.disturbances import (
    Disturbances,
    apply_execution_error,
    draw,
    execution_covariance,
)
from planner.lqr import bryson_weights, lqr_control, lqr_gains
from planner.observer import default_poles, observer_gains
from planner.sensor_error import RadialError, line_of_sight
from planner.sensors import Sensor
from planner.sets import unit_ball_from_normals

Measure = Callable[[int, np.ndarray], np.ndarray]
"""``measure(t, X_true: [R, 6]) -> Y: [R, 3]`` (NaN row: missing)."""

ESTIMATORS = ("kalman", "luenberger")
FILTER_NOISES = ("ball", "calibrated")


class Replan(Protocol):
    """A replanning policy (:class:`planner.replan.ReplanPolicy`): every ``interval`` nodes
    ``(t, xhat: [R, 6], Xnom: [R, T+1, 6], Unom: [R, T, 3])`` (the nominals flown so far and
    their rest) -> the nominals' new rest ``[R, T-t+1, 6]``, ``[R, T-t, 3]`` and one record per
    roll-out (``seconds``, ``iterations``, ``converged``, ``adopted``)."""

    interval: int

    def __call__(
        self, t: int, xhat: np.ndarray, Xnom: np.ndarray, Unom: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, list[dict[str, Any]]]: ...


def check_replan_interval(value: Any) -> int:
    """``value`` as a replanning interval (a positive integer number of nodes), else one
    ``ValueError`` line naming ``replan_interval``."""
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 1:
        raise ValueError(
            f"replan_interval must be a positive integer number of nodes, got {value!r} "
            "(leave it out for no replanning)"
        )
    return int(value)


def replan_cost(records: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Cost per replan over ``records``: count, wall seconds and SCvx iterations (median, max),
    the shares converged and adopted (JSON-ready; no records give the count only)."""
    out: dict[str, Any] = {"replans": len(records)}
    if not records:
        return out
    seconds = np.array([r["seconds"] for r in records])
    iterations = np.array([r["iterations"] for r in records])
    return out | {
        "replan_seconds_median": float(np.median(seconds)),
        "replan_seconds_max": float(seconds.max()),
        "replan_seconds_total": float(seconds.sum()),
        "replan_iterations_median": float(np.median(iterations)),
        "replan_iterations_max": int(iterations.max()),
        "replan_converged_share": float(np.mean([r["converged"] for r in records])),
        "replan_adopted_share": float(np.mean([r["adopted"] for r in records])),
    }


@dataclass(frozen=True)
class ClosedLoopConfig:
    """Settings of the closed loop (module docstring).

    Attributes
    ----------
    estimator : ``"kalman"`` or ``"luenberger"``.
    gate_probability : chi-square probability of the Kalman innovation gate, or ``None``
        (no gating; :func:`planner.kalman.gate_threshold`).
    min_Lambda : floor of ``Lambda`` in the Kalman measurement covariance (m).
    filter_noise : the Kalman filter's measurement covariance: ``"ball"`` (the envelope's
        uniform-ball noise, ``(Lambda^2 / 5) I``) or ``"calibrated"`` (the sensor's error model
        :class:`planner.sensor_error.RadialError`, which the flight is then given).
    lqr_position_m, lqr_velocity_mps, lqr_input_mps2 : Bryson deviations of the LQR weights.
    terminal_weight : ``Q_T = terminal_weight * Q``.
    u_max : bound on ``||u||`` (m/s^2) or ``None`` (the default scenario has none).
    substeps : truth sub-steps per step for the keep-out check (>= 1).
    disturbances : :class:`planner.disturbances.Disturbances`.
    """

    estimator: Literal["kalman", "luenberger"] = "kalman"
    gate_probability: float | None = kalman.DEFAULT_GATE_PROBABILITY
    min_Lambda: float = 0.01
    filter_noise: Literal["ball", "calibrated"] = field(
        default="ball",
        metadata={"omit_if_default": True},  # configs and hashes as before it
    )
    lqr_position_m: float = 0.1
    lqr_velocity_mps: float = 0.01
    lqr_input_mps2: float = 1e-3
    terminal_weight: float = 10.0
    u_max: float | None = None
    substeps: int = 10
    disturbances: Disturbances = field(default_factory=Disturbances)

    def __post_init__(self) -> None:
        if self.estimator not in ESTIMATORS:
            raise ValueError(
                f"estimator: unknown estimator {self.estimator!r} (use one of {list(ESTIMATORS)})"
            )
        if self.gate_probability is not None:
            kalman.gate_threshold(self.gate_probability)
        if not (np.isfinite(self.min_Lambda) and self.min_Lambda > 0):
            raise ValueError(f"min_Lambda must be positive, got {self.min_Lambda}")
        if self.filter_noise not in FILTER_NOISES:
            raise ValueError(
                f"filter_noise: unknown model {self.filter_noise!r} (use one of "
                f"{list(FILTER_NOISES)})"
            )
        if self.filter_noise == "calibrated" and self.estimator != "kalman":
            raise ValueError(
                "filter_noise = 'calibrated' is the Kalman filter's measurement covariance; "
                f"the {self.estimator} estimator has none (use estimator = 'kalman')"
            )
        bryson_weights(self.lqr_position_m, self.lqr_velocity_mps, self.lqr_input_mps2)
        if not (np.isfinite(self.terminal_weight) and self.terminal_weight >= 0):
            raise ValueError(f"terminal_weight must be nonnegative, got {self.terminal_weight}")
        if self.u_max is not None and not (np.isfinite(self.u_max) and self.u_max > 0):
            raise ValueError(f"u_max must be positive, got {self.u_max}")
        if self.substeps < 1:
            raise ValueError(f"substeps must be at least 1, got {self.substeps}")

    def lqr_gains(self, model: ClohessyWiltshire, T: int) -> np.ndarray:
        """The tracking LQR's gains ``K: [T, 3, 6]`` over ``T`` steps (:mod:`planner.lqr`, the
        Bryson weights ``Q, R`` of these settings, ``Q_T = terminal_weight Q``)."""
        Q, Rw = bryson_weights(self.lqr_position_m, self.lqr_velocity_mps, self.lqr_input_mps2)
        return lqr_gains(model.A, model.B, Q, Rw, self.terminal_weight * Q, T)[0]


class KalmanEstimator:
    """Kalman filter state of ``R`` roll-outs (:mod:`planner.kalman`); ``noise``: the error
    model of ``cfg.filter_noise = "calibrated"`` (unused with ``"ball"``)."""

    def __init__(
        self,
        model: ClohessyWiltshire,
        sensor: Sensor,
        cfg: ClosedLoopConfig,
        xhat0: np.ndarray,
        noise: RadialError | None = None,
    ) -> None:
        R = xhat0.shape[0]
        self.model, self.sensor, self.cfg, self.noise = model, sensor, cfg, noise
        self.dist = cfg.disturbances
        self.gate = (
            None if cfg.gate_probability is None else kalman.gate_threshold(cfg.gate_probability)
        )
        self.xhat = xhat0.copy()
        self.P = np.broadcast_to(self.dist.P0_array, (R, 6, 6)).copy()

    def correct(self, Y: np.ndarray) -> kalman.Update:
        Lam = np.maximum(self.sensor.size(self.xhat), self.cfg.min_Lambda)
        if self.noise is None:
            var = kalman.ball_covariance(Lam)
        else:
            var = self.noise.filter_covariance(Lam, line_of_sight(self.xhat[:, :3]))
        up = kalman.update(self.xhat, self.P, self.model.C, Y, var, self.gate)
        self.xhat, self.P = up.xhat, up.P
        return up

    def propagate(self, t: int, U: np.ndarray) -> None:
        B = self.model.B
        accel = execution_covariance(self.dist, U) + self.dist.accel_sigma**2 * np.eye(3)
        W = B @ accel @ B.T  # [R, 6, 6]
        self.xhat, self.P = kalman.predict(self.xhat, self.P, self.model.A, B, U, W)


class LuenbergerEstimator:
    """Luenberger observer of :mod:`planner.observer` (predictor form), gains ``K: [T, 6, 3]``."""

    def __init__(self, model: ClohessyWiltshire, K: np.ndarray, xhat0: np.ndarray) -> None:
        self.model, self.K = model, K
        self.xhat = xhat0.copy()
        self.P = None
        self._innov = np.zeros((xhat0.shape[0], model.p))

    def correct(self, Y: np.ndarray) -> kalman.Update:
        present = ~np.isnan(Y).any(axis=-1)
        self._innov = np.where(present[:, None], Y - self.xhat @ self.model.C.T, 0.0)
        R = Y.shape[0]
        return kalman.Update(self.xhat, None, np.full(R, np.nan), present, np.zeros(R, bool))

    def propagate(self, t: int, U: np.ndarray) -> None:
        m = self.model
        self.xhat = self.xhat @ m.A.T + U @ m.B.T + self._innov @ self.K[t].T


def substep_matrices(model: ClohessyWiltshire, substeps: int) -> tuple[np.ndarray, np.ndarray]:
    """Exact ZOH over ``j dt / substeps``, ``j = 1 .. substeps - 1``.

    Returns ``A: [J, 6, 6]``, ``B: [J, 6, 3]`` with ``J = substeps - 1``.
    """
    Ac, Bc = cw_continuous(model.mean_motion)
    pairs = [zoh(Ac, Bc, j * model.dt / substeps) for j in range(1, substeps)]
    if not pairs:
        return np.zeros((0, 6, 6)), np.zeros((0, 6, 3))
    return np.stack([a for a, _ in pairs]), np.stack([b for _, b in pairs])


def _mean_se(v: np.ndarray) -> tuple[float, float]:
    v = np.asarray(v, dtype=float)
    R = v.size
    return float(v.mean()), float(v.std(ddof=1) / np.sqrt(R)) if R > 1 else float("nan")


class Flight:
    """``R`` roll-outs of one plan flown step by step (module docstring).

    Parameters
    ----------
    model : CW model of the plan's step.
    X : ``[T+1, 6]`` plan; U : ``[T, 3]`` planned inputs.
    sensor : the envelope ``Lambda(x)`` (Kalman ``R_t`` and the inside share).
    cfg : :class:`ClosedLoopConfig`.
    rollouts : ``R``; seed, run_index : the disturbance streams
        (:func:`planner.disturbances.draw`).
    keepout_radius : ``d`` (m).
    shadow_ungated : also run a Kalman filter without the gate on the same measurements and
        commands (it does not steer): the max estimation error with and without gating on the
        same roll-outs (:meth:`metrics` ``ungated_*``). Only with the gated Kalman estimator.
    replan : a replanning policy (:class:`Replan`) or ``None`` (the plan is tracked throughout).
    noise : the sensor's error model (:class:`planner.sensor_error.RadialError`), the filter's
        measurement covariance with ``cfg.filter_noise = "calibrated"`` (required then).

    Attributes
    ----------
    Xnom : ``[R, T+1, 6]``, Unom : ``[R, T, 3]`` the nominal each roll-out tracks.
    replans : the policy's records (with ``t`` and ``rollout``).
    """

    def __init__(
        self,
        model: ClohessyWiltshire,
        X: np.ndarray,
        U: np.ndarray,
        sensor: Sensor,
        cfg: ClosedLoopConfig,
        rollouts: int,
        seed: int,
        run_index: int,
        keepout_radius: float,
        shadow_ungated: bool = False,
        replan: Replan | None = None,
        noise: RadialError | None = None,
    ) -> None:
        if rollouts < 1:
            raise ValueError(f"rollouts must be at least 1, got {rollouts}")
        if cfg.filter_noise == "calibrated" and noise is None:
            raise ValueError(
                "filter_noise = 'calibrated' needs the sensor's calibrated error model (the "
                "pipeline's plan stage calibrates it on the measure stage's samples)"
            )
        noise = noise if cfg.filter_noise == "calibrated" else None
        self.model, self.sensor, self.cfg = model, sensor, cfg
        self.Xbar, self.Ubar = np.asarray(X, dtype=float), np.asarray(U, dtype=float)
        T = self.Ubar.shape[0]
        if self.Xbar.shape != (T + 1, 6) or self.Ubar.shape != (T, 3):
            raise ValueError(
                f"plan shapes {self.Xbar.shape}, {self.Ubar.shape}: need [T+1, 6], [T, 3]"
            )
        self.T, self.R, self.d = T, rollouts, float(keepout_radius)
        self.K_lqr = cfg.lqr_gains(model, T)
        self.draws = draw(cfg.disturbances, rollouts, T, seed, run_index)
        self.A_sub, self.B_sub = substep_matrices(model, cfg.substeps)
        self.X_true = np.empty((rollouts, T + 1, 6))
        self.X_true[:, 0] = self.Xbar[0] + self.draws.e0
        self.Xhat = np.empty((rollouts, T + 1, 6))
        self.NEES = np.full((rollouts, T + 1), np.nan)
        self.Y = np.full((rollouts, T + 1, 3), np.nan)
        self.used = np.zeros((rollouts, T + 1), dtype=bool)
        self.gated = np.zeros((rollouts, T + 1), dtype=bool)
        self.d2 = np.full((rollouts, T + 1), np.nan)
        self.U_cmd = np.empty((rollouts, T, 3))
        self.U_act = np.empty((rollouts, T, 3))
        self.min_range_step = np.empty((rollouts, T))  # min ||p|| over [t, t+1], sub-steps included
        self.Xnom = np.broadcast_to(self.Xbar, (rollouts, T + 1, 6)).copy()
        self.Unom = np.broadcast_to(self.Ubar, (rollouts, T, 3)).copy()
        self.replan = replan
        self.replans: list[dict[str, Any]] = []
        xhat0 = np.broadcast_to(self.Xbar[0], (rollouts, 6)).copy()
        if cfg.estimator == "kalman":
            self.est: KalmanEstimator | LuenbergerEstimator = KalmanEstimator(
                model, sensor, cfg, xhat0, noise
            )
        else:
            Kobs = observer_gains(
                np.broadcast_to(model.A, (T, 6, 6)), model.C, default_poles(model.n)
            )
            self.est = LuenbergerEstimator(model, Kobs, xhat0)
        self.shadow: KalmanEstimator | None = None
        if shadow_ungated:
            if cfg.estimator != "kalman" or cfg.gate_probability is None:
                raise ValueError("shadow_ungated needs the Kalman estimator with a gate")
            ungated = dataclasses.replace(cfg, gate_probability=None)
            self.shadow = KalmanEstimator(model, sensor, ungated, xhat0, noise)
            self.Xhat_ungated = np.empty((rollouts, T + 1, 6))

    def truth(self, t: int) -> np.ndarray:
        """True states at node ``t``: ``[R, 6]``."""
        return self.X_true[:, t]

    def step(self, t: int, Y: np.ndarray) -> None:
        """Correct with ``Y: [R, 3]`` measured at node ``t``; for ``t < T`` control and step."""
        Y = np.asarray(Y, dtype=float)
        if Y.shape != (self.R, 3):
            raise ValueError(f"measurements at node {t}: shape {Y.shape}, expected {(self.R, 3)}")
        self.Y[:, t] = Y
        up = self.est.correct(Y)
        self.used[:, t], self.gated[:, t], self.d2[:, t] = up.used, up.gated, up.d2
        self.Xhat[:, t] = self.est.xhat
        if self.est.P is not None:
            self.NEES[:, t] = kalman.nees(self.est.xhat - self.X_true[:, t], self.est.P)
        if self.shadow is not None:
            self.shadow.correct(Y)
            self.Xhat_ungated[:, t] = self.shadow.xhat
        if t == self.T:
            return
        if self.replan is not None and t % self.replan.interval == 0 and 0 < t <= self.T - 2:
            X, U, records = self.replan(t, self.est.xhat, self.Xnom, self.Unom)
            self.Xnom[:, t:], self.Unom[:, t:] = X, U
            self.replans.extend(records)
        m, dr = self.model, self.draws
        u = lqr_control(
            self.Unom[:, t], self.K_lqr[t], self.est.xhat, self.Xnom[:, t], self.cfg.u_max
        )
        u_act = apply_execution_error(self.cfg.disturbances, u, dr.g_mag[:, t], dr.g_dir[:, t])
        a = u_act + dr.w[:, t]
        x = self.X_true[:, t]
        self.X_true[:, t + 1] = m.f(x, a)
        inner = np.einsum("jab,rb->rja", self.A_sub, x) + np.einsum("jab,rb->rja", self.B_sub, a)
        ranges = np.linalg.norm(
            np.concatenate([x[:, None, :3], inner[..., :3], self.X_true[:, t + 1, None, :3]], 1),
            axis=-1,
        )
        self.min_range_step[:, t] = ranges.min(axis=1)
        self.U_cmd[:, t], self.U_act[:, t] = u, u_act
        self.est.propagate(t, u)
        if self.shadow is not None:
            self.shadow.propagate(t, u)

    def _estimation_errors(self) -> np.ndarray:
        """``||xhat_t - x_t||: [R, T+1]`` over the full state."""
        return np.linalg.norm(self.Xhat - self.X_true, axis=-1)

    def per_rollout(self) -> dict[str, np.ndarray]:
        """The per-roll-out values, ``[R]`` each, that :meth:`metrics` averages (module
        docstring): terminal position and velocity error against ``xbar_T``, terminal position
        estimation error, minimum true distance to the target, delta-v used, mean (over nodes)
        and max estimation error."""
        T = self.T
        err = self._estimation_errors()
        return {
            "terminal_position_error_m": np.linalg.norm(
                self.X_true[:, T, :3] - self.Xbar[T, :3], axis=-1
            ),
            "terminal_velocity_error_mps": np.linalg.norm(
                self.X_true[:, T, 3:] - self.Xbar[T, 3:], axis=-1
            ),
            "terminal_estimation_error_m": np.linalg.norm(
                self.Xhat[:, T, :3] - self.X_true[:, T, :3], axis=-1
            ),
            "min_distance_m": (
                self.min_range_step.min(axis=1)
                if T
                else np.linalg.norm(self.X_true[:, 0, :3], axis=-1)
            ),
            "delta_v_mps": self.model.dt * np.linalg.norm(self.U_act, axis=-1).sum(axis=1),
            "mean_estimation_error": err.mean(axis=1),
            "max_estimation_error_per_rollout": err.max(axis=1),
        }

    def metrics(self) -> dict[str, Any]:
        """The per-plan metrics of the module docstring (JSON-ready): the means of
        :meth:`per_rollout` with their standard errors, and the counts and shares."""
        R, dt = self.R, self.model.dt
        per = self.per_rollout()
        min_range = per["min_distance_m"]
        depth = self.d - min_range
        violated = depth > 0
        present = ~np.isnan(self.Y).any(axis=-1)
        Lam = self.sensor.size(self.X_true)
        z = np.linalg.norm(self.Y - self.X_true[..., :3], axis=-1)
        inside = (z <= Lam) & present
        out: dict[str, Any] = {"rollouts": R}
        for key, v in per.items():
            out[key], out[key + "_se"] = _mean_se(v)
        out |= {
            "min_distance_min_m": float(min_range.min()),
            "keepout_violations": int(violated.sum()),
            "keepout_violation_share": float(violated.mean()),
            "keepout_depth_max_m": float(depth.max()) if violated.any() else 0.0,
            "keepout_depth_mean_m": float(depth[violated].mean()) if violated.any() else 0.0,
            "planned_delta_v_mps": float(dt * np.linalg.norm(self.Ubar, axis=-1).sum()),
            "max_estimation_error": float(per["max_estimation_error_per_rollout"].max()),
            "measurements": int(present.size),
            "missing": int((~present).sum()),
            "gated": int(self.gated.sum()),
            "used": int(self.used.sum()),
            "inside_share": float(inside.sum() / present.sum()) if present.any() else float("nan"),
        }
        if self.replan is not None:
            out |= {"replan_interval": self.replan.interval} | replan_cost(self.replans)
        if self.shadow is not None:
            err = self._estimation_errors()
            err_u = np.linalg.norm(self.Xhat_ungated - self.X_true, axis=-1)
            out["ungated_mean_estimation_error"], out["ungated_mean_estimation_error_se"] = (
                _mean_se(err_u.mean(axis=1))
            )
            out["ungated_max_estimation_error"] = float(err_u.max())
            # What the gate changed: the largest difference of the two estimates, and the
            # errors of both at the nodes where a measurement was gated.
            out["gating_effect_max"] = float(
                np.linalg.norm(self.Xhat_ungated - self.Xhat, axis=-1).max()
            )
            at = self.gated
            out["error_at_gated_max"] = float(err[at].max()) if at.any() else float("nan")
            out["ungated_error_at_gated_max"] = float(err_u[at].max()) if at.any() else float("nan")
        used_d2 = self.d2[self.used]
        out["max_used_d2"] = float(used_d2.max()) if used_d2.size else float("nan")
        if self.cfg.estimator == "kalman" and np.isfinite(self.NEES).all():
            nees_r = self.NEES.mean(axis=1)  # per roll-out, over nodes
            lo, hi = kalman.nees_band(R, 6)
            avg, se = _mean_se(nees_r)
            node_avg = self.NEES.mean(axis=0)
            out |= {
                "nees_mean": avg,
                "nees_mean_se": se,
                "nees_band_95": [lo, hi],
                "nees_in_band": bool(lo <= avg <= hi),
                "nees_nodes_in_band_share": float(np.mean((node_avg >= lo) & (node_avg <= hi))),
            }
        return out

    def series(self) -> dict[str, np.ndarray]:
        """Per-node curves ``[T+1]`` for the report: error mean / max, NEES mean, distance to
        the keep-out sphere (``||p|| - d``: mean, min over roll-outs; between-node minimum for
        each step attached to its start node)."""
        err = self._estimation_errors()
        dist = np.linalg.norm(self.X_true[..., :3], axis=-1) - self.d
        dist_min = dist.copy()
        dist_min[:, :-1] = np.minimum(dist[:, :-1], self.min_range_step - self.d)
        return {
            "err_mean": err.mean(axis=0),
            "err_max": err.max(axis=0),
            "nees_mean": self.NEES.mean(axis=0),
            "keepout_distance_mean": dist.mean(axis=0),
            "keepout_distance_min": dist_min.min(axis=0),
        }


def fly(flights: Sequence[Flight], measure: Measure) -> None:
    """Fly all ``flights`` step-synchronously: at node ``t`` one ``measure`` call gets the true
    states of every roll-out of every flight stacked flight-major (``[sum R, 6]``)."""
    if not flights:
        return
    T = {f.T for f in flights}
    if len(T) != 1:
        raise ValueError(f"flights must have the same number of steps, got {sorted(T)}")
    sizes = np.cumsum([f.R for f in flights])[:-1]
    for t in range(flights[0].T + 1):
        X = np.concatenate([f.truth(t) for f in flights])
        Y = np.asarray(measure(t, X), dtype=float)
        if Y.shape != (X.shape[0], 3):
            raise ValueError(
                f"measure returned shape {Y.shape} at node {t}, expected {(X.shape[0], 3)}"
            )
        for f, Yk in zip(flights, np.split(Y, sizes), strict=True):
            f.step(t, Yk)


class EnvelopeMeasure:
    """Measurements (a): uniform in ``B(p, Lambda(x))`` at the true state ``x``.

    The unit-ball draws of roll-out ``r`` at node ``t`` are row ``r`` of one block from
    ``SeedSequence([seed, run_index])`` (as :func:`planner.observer.sample_measurements`), so they
    do not depend on the number of roll-outs or on the truth.

    Parameters
    ----------
    sensor : the envelope; rollouts, nodes : block shape ``[R, T+1]``; seed, run_index.
    """

    def __init__(self, sensor: Sensor, rollouts: int, nodes: int, seed: int, run_index: int):
        rng = np.random.default_rng(np.random.SeedSequence([seed, run_index]))
        self.sensor = sensor
        self.Z = unit_ball_from_normals(rng.standard_normal((rollouts, nodes, 5)))  # [R, T+1, 3]

    def __call__(self, t: int, X: np.ndarray) -> np.ndarray:
        Lam = np.maximum(self.sensor.size(X), 0.0)
        return X[:, :3] + Lam[:, None] * self.Z[:, t]


def stacked(measures: Sequence[Measure], sizes: Sequence[int]) -> Measure:
    """One callback for flights stacked flight-major: ``measures[k]`` gets its ``sizes[k]`` rows."""
    cuts = np.cumsum(sizes)[:-1]

    def measure(t: int, X: np.ndarray) -> np.ndarray:
        return np.concatenate([m(t, Xk) for m, Xk in zip(measures, np.split(X, cuts), strict=True)])

    return measure
