"""Evaluation of planned trajectories: wiring between the sensors, the estimators and the loop.

Closed loop (the pipeline's default, ``[evaluate] mode = "closed_loop"``): every plan is flown
by :mod:`planner.closed_loop` (truth with disturbances, Kalman filter with innovation gating,
tracking LQR on the estimate). :class:`RenderedMeasure` is its sensor (b): at node ``t`` the true
states of all roll-outs of all plans are rendered as one batch on a persistent pool of the job
engines (:class:`render.batch.BatchRunner`), the keypoint CNN and PnP give ``y``, and a rejected
estimate is a missing measurement. Roll-out ``r`` of plan ``k`` at node ``t`` has
``state_index = k (T+1) + t`` and ``sample_index = r``, with the render seed
``SeedSequence([seed, state_index, r])``, as in the replay job below. :func:`loop_scalars`,
:func:`compare_metric` turn the simulator's metrics into the stage's summary.

Replay (``mode = "replay"``, the earlier evaluation). Two ways of producing the measurements ``y_t`` that drive the Luenberger observer of
:mod:`planner.observer` along each plan ``X: [T+1, 6]`` (the truth follows the plan exactly,
``xhat_0 = x_0``, as in the planner's Monte Carlo):

(a) *envelope*: ``y_t`` uniform in the output ball ``B(h(x_t), Lambda(x_t))`` of the learned
    envelope (:func:`planner.observer.monte_carlo`);
(b) *perception in the loop*: the measurement job of :mod:`perception.measure` (render, keypoint
    CNN, PnP) on the render job machinery, with the plans' nodes as explicit states and one
    sample per roll-out (``samples_per_state = R``), so roll-out ``r`` at node ``t`` of plan ``k``
    is the row with ``state_index = k (T+1) + t`` and ``sample_index = r``; its seed is
    ``SeedSequence([root_seed, state_index, r])`` (fresh attitude, background and noise).

This module only converts between the two layouts: the job's rows into the observer's
measurement array ``Y: [R, T+1, 3]`` (rejected estimates, ``ok = False``, become NaN rows, which
the observer treats as missing), and the observer's estimates into error statistics.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd

from planner.closed_loop import Flight
from planner.model import Model
from planner.observer import (
    MonteCarloResult,
    default_poles,
    error_statistics,
    observer_gains,
    run_observer,
)


def node_states(plans: Sequence[np.ndarray]) -> np.ndarray:
    """The job's explicit states: the nodes of every plan, plan-major. ``[K (T+1), 6]``."""
    lengths = {len(X) for X in plans}
    if len(lengths) != 1:
        raise ValueError(f"plans must have the same number of nodes, got {sorted(lengths)}")
    return np.concatenate([np.asarray(X, dtype=float) for X in plans])


def measurements_from_rows(
    rows: pd.DataFrame, n_plans: int, nodes: int, rollouts: int
) -> np.ndarray:
    """Measurements ``Y: [K, R, T+1, 3]`` from the rows of the perception job.

    Rows with ``ok = False`` (rejected by the PnP outlier rule) give NaN rows: missing
    measurements.

    Raises
    ------
    ValueError
        If the rows do not hold exactly one sample for every (node, roll-out).
    """
    expected = n_plans * nodes * rollouts
    s = rows["state_index"].to_numpy(int)
    r = rows["sample_index"].to_numpy(int)
    in_range = (
        (s >= 0).all() and (s < n_plans * nodes).all() and (r >= 0).all() and (r < rollouts).all()
    )
    if len(rows) != expected or not in_range or np.unique(s * rollouts + r).size != expected:
        raise ValueError(
            f"perception job has {len(rows)} rows, expected {n_plans} plans x {nodes} nodes x "
            f"{rollouts} roll-outs = {expected}"
        )
    y = np.array(rows[["y0", "y1", "y2"]], dtype=float)
    y[~rows["ok"].to_numpy(bool)] = np.nan
    Y = np.full((n_plans, rollouts, nodes, 3), np.nan)
    Y[s // nodes, r, s % nodes] = y
    return Y


@dataclass(frozen=True)
class ClosedLoop:
    """Observer results for one plan and one measurement source.

    Attributes
    ----------
    stats : the planner's error statistics (``err_mean``, ``err_max``, ``cov_trace``: ``[T+1]``).
    rollout_mean_error : ``[R]`` mean over the nodes of ``||xhat_t - x_t||`` per roll-out.
    missing : share of (roll-out, node) pairs without a measurement.
    """

    stats: MonteCarloResult
    rollout_mean_error: np.ndarray
    missing: float

    def scalars(self) -> dict[str, float]:
        """Mean (with its standard error over roll-outs) and max of the estimation error."""
        e = self.rollout_mean_error
        R = e.size
        return {
            "rollouts": int(R),
            "mean_error": float(e.mean()),
            "mean_error_se": float(e.std(ddof=1) / np.sqrt(R)) if R > 1 else float("nan"),
            "max_error": self.stats.max_error,
            "final_cov_trace": self.stats.final_cov_trace,
            "missing_share": self.missing,
        }


def observe(model: Model, X: np.ndarray, U: np.ndarray, Y: np.ndarray) -> ClosedLoop:
    """Run the observer along the plan ``X: [T+1, n]``, ``U: [T, m]`` on ``Y: [R, T+1, p]``.

    Gains by pole placement with the planner's default poles on the linearization along the
    plan, as in :func:`planner.observer.monte_carlo`; NaN rows of ``Y`` are missing
    measurements.
    """
    X = np.asarray(X, dtype=float)
    A, _ = model.jac_f(X[:-1], U)
    C = model.jac_h(X)
    K = observer_gains(A, C, default_poles(model.n))
    Xhat = run_observer(X, model.h(X), A, C, K, Y, X[0])
    norms = np.linalg.norm(Xhat - X[None], axis=-1)  # [R, T+1]
    return ClosedLoop(
        stats=error_statistics(Xhat, X[None], model.dt),
        rollout_mean_error=norms.mean(axis=1),
        missing=float(np.isnan(Y).any(axis=-1).mean()),
    )


def compare_mean_errors(better: ClosedLoop, baseline: ClosedLoop) -> dict[str, float | bool]:
    """Difference of the mean estimation errors ``baseline - better`` and its standard error.

    The roll-outs of two plans are independent (distinct seeds), so the standard error of the
    difference is ``sqrt(se_1^2 + se_2^2)``. ``lower`` says whether ``better`` has the lower mean
    error by more than that standard error.
    """
    a, b = better.scalars(), baseline.scalars()
    diff = b["mean_error"] - a["mean_error"]
    se = float(np.hypot(a["mean_error_se"], b["mean_error_se"]))
    return {
        "difference": diff,
        "standard_error": se,
        "ratio": diff / se if se > 0 else float("nan"),
        "lower_by_more_than_se": bool(diff > se),
    }


def inside_share(rows: pd.DataFrame, Lambda: np.ndarray) -> dict[str, float | int]:
    """Share of accepted perception measurements whose error lies in the predicted set.

    ``Lambda: [len(rows)]`` is the envelope at each row's true state; a measurement is inside
    when ``||z|| <= Lambda(x)``. Rejected rows are counted separately (``acceptance``).
    """
    ok = rows["ok"].to_numpy(bool)
    z = rows["z_norm"].to_numpy(float)[ok]
    inside = z <= np.asarray(Lambda, dtype=float)[ok]
    return {
        "n_measurements": int(len(rows)),
        "n_accepted": int(ok.sum()),
        "acceptance": float(ok.mean()) if len(rows) else float("nan"),
        "inside_share": float(inside.mean()) if inside.size else float("nan"),
        "n_outside": int((~inside).sum()),
    }


log = logging.getLogger(__name__)
PROGRESS_S = 10.0

RENDERED_COLUMNS = ("y0", "y1", "y2", "ok", "z_norm", "range_m", "sun_angle_rad")
"""The measurement task's columns that the closed loop keeps."""


class RenderedMeasure:
    """Sensor (b) of the closed loop: render, CNN, PnP at the true states (module docstring).

    Parameters
    ----------
    runner : an open :class:`render.batch.BatchRunner` of the measurement task, with
        :data:`RENDERED_COLUMNS`.
    n_plans, rollouts, nodes : the layout ``K``, ``R``, ``T+1`` (flights stacked plan-major).
    seed : root seed of the render seeds.
    """

    def __init__(self, runner: Any, n_plans: int, rollouts: int, nodes: int, seed: int) -> None:
        self.runner = runner
        self.K, self.R, self.nodes, self.seed = n_plans, rollouts, nodes, seed
        self._frames: list[pd.DataFrame] = []
        self._start = self._last = time.perf_counter()

    def _progress(self, t: int) -> None:
        """A log line every ``PROGRESS_S`` seconds: node, renders, rate."""
        now = time.perf_counter()
        if now - self._last >= PROGRESS_S or t == self.nodes - 1:
            self._last = now
            n = (t + 1) * self.K * self.R
            log.info(
                "closed loop: node %d/%d, %d renders, %.1f renders/s",
                t + 1,
                self.nodes,
                n,
                n / max(now - self._start, 1e-9),
            )

    def __call__(self, t: int, X: np.ndarray) -> np.ndarray:
        """``Y: [K R, 3]`` at node ``t`` for the true states ``X: [K R, 6]`` (NaN: rejected)."""
        from render.batch import work_items

        k, r = np.divmod(np.arange(self.K * self.R), self.R)
        state_index = k * self.nodes + t
        rows = self.runner.run(work_items(X, state_index, r, self.seed))
        frame = rows.assign(state_index=state_index, sample_index=r)
        frame[[f"x{i}" for i in range(6)]] = X
        self._frames.append(frame)
        Y = np.array(rows[["y0", "y1", "y2"]], dtype=float)
        Y[~rows["ok"].to_numpy(bool)] = np.nan
        self._progress(t)
        return Y

    def rows(self) -> pd.DataFrame:
        """Every rendered measurement so far, in the replay job's row layout and order
        (``state_index``, ``sample_index``, ``x0..x5`` the true state, the task's columns)."""
        frame = pd.concat(self._frames, ignore_index=True)
        return frame.sort_values(["state_index", "sample_index"], ignore_index=True)


def loop_scalars(flight: Flight, metrics: dict[str, Any]) -> dict[str, float]:
    """The replay's per-source scalars (:meth:`ClosedLoop.scalars`) of a flown plan, so that the
    report reads both modes alike: mean error with its standard error, max error, trace of the
    final error covariance, share of missing measurements."""
    E = flight.Xhat[:, -1] - flight.X_true[:, -1]
    R = E.shape[0]
    return {
        "rollouts": int(R),
        "mean_error": metrics["mean_estimation_error"],
        "mean_error_se": metrics["mean_estimation_error_se"],
        "max_error": metrics["max_estimation_error"],
        "final_cov_trace": float(np.sum(np.var(E, axis=0, ddof=1 if R > 1 else 0))),
        "missing_share": metrics["missing"] / metrics["measurements"],
    }


def compare_metric(
    better: dict[str, Any], baseline: dict[str, Any], key: str
) -> dict[str, float | bool]:
    """``baseline[key] - better[key]`` and its standard error ``sqrt(se_1^2 + se_2^2)`` (the
    plans' roll-outs are independent); ``lower_by_more_than_se`` as :func:`compare_mean_errors`."""
    diff = baseline[key] - better[key]
    se = float(np.hypot(better[key + "_se"], baseline[key + "_se"]))
    return {
        "difference": float(diff),
        "standard_error": se,
        "ratio": float(diff / se) if se > 0 else float("nan"),
        "lower_by_more_than_se": bool(diff > se),
    }
