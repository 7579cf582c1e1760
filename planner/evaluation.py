"""Error statistics of flown and replayed plans: the evaluate stage's numbers.

Replay (the pipeline's ``[evaluate] mode = "replay"``). The Luenberger observer of
:mod:`planner.observer` runs along each plan ``X: [T+1, 6]`` on measurements ``y_t`` (the truth
follows the plan exactly, ``xhat_0 = x_0``, as in the planner's Monte Carlo) from one of two
sources: (a) uniform in the output ball ``B(h(x_t), Lambda(x_t))`` of the learned envelope
(:func:`planner.observer.sample_measurements`), or (b) perception in the loop, the rows of a
measurement job on the plans' nodes as explicit states (:func:`node_states`), one sample per
roll-out, so roll-out ``r`` at node ``t`` of plan ``k`` is the row with
``state_index = k (T+1) + t`` and ``sample_index = r``. :func:`measurements_from_rows` turns the
rows into the observer's measurement array ``Y: [K, R, T+1, 3]`` (rejected estimates,
``ok = False``, become NaN rows, which the observer treats as missing), :func:`observe` runs the
observer and gives :class:`ReplayErrors`.

Closed loop (``mode = "closed_loop"``): the plans are flown by :mod:`planner.closed_loop`;
:func:`loop_scalars` turns its metrics into the replay's per-source scalars, so that the report
reads both modes alike. :func:`compare_mean_errors` and :func:`compare_metric` compare a plan
with the baseline (the smallest ``lambda_obs``), :func:`inside_share` scores the perception
measurements against the envelope. :func:`monte_carlo_columns` lays out the planner's Monte Carlo
statistics over time (``eatraj plan rendezvous``'s ``monte_carlo.parquet``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from planner.model import Model
from planner.observer import MonteCarloResult, error_cov_trace, error_statistics, estimate

if TYPE_CHECKING:
    import pandas as pd

    from planner.closed_loop import Flight


def monte_carlo_columns(results: Sequence[MonteCarloResult], dt: float) -> dict[str, np.ndarray]:
    """The Monte Carlo statistics over time of several plans: columns ``run, t, err_mean,
    err_max, cov_trace``, one entry per plan ``run`` and node (``t`` in seconds)."""
    parts = [
        {
            "run": np.full(mc.err_mean.shape[0], i),
            "t": np.arange(mc.err_mean.shape[0]) * dt,
            "err_mean": mc.err_mean,
            "err_max": mc.err_max,
            "cov_trace": mc.cov_trace,
        }
        for i, mc in enumerate(results)
    ]
    return {name: np.concatenate([part[name] for part in parts]) for name in parts[0]}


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
class ReplayErrors:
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


def observe(model: Model, X: np.ndarray, U: np.ndarray, Y: np.ndarray) -> ReplayErrors:
    """Run the observer along the plan ``X: [T+1, n]``, ``U: [T, m]`` on ``Y: [R, T+1, p]``.

    :func:`planner.observer.estimate` with the default poles (the observer of
    :func:`planner.observer.monte_carlo`); NaN rows of ``Y`` are missing measurements.
    """
    X = np.asarray(X, dtype=float)
    Xhat = estimate(model, X, U, Y)
    norms = np.linalg.norm(Xhat - X[None], axis=-1)  # [R, T+1]
    return ReplayErrors(
        stats=error_statistics(Xhat, X[None], model.dt),
        rollout_mean_error=norms.mean(axis=1),
        missing=float(np.isnan(Y).any(axis=-1).mean()),
    )


def compare_mean_errors(better: ReplayErrors, baseline: ReplayErrors) -> dict[str, float | bool]:
    """Difference of the mean estimation errors ``baseline - better`` and its standard error.

    The roll-outs of two plans are independent (distinct seeds), so the standard error of the
    difference is ``sqrt(se_1^2 + se_2^2)``: :func:`compare_metric` of their
    :meth:`ReplayErrors.scalars` (``lower_by_more_than_se``, ``lower_significantly``).
    """
    return compare_metric(better.scalars(), baseline.scalars(), "mean_error")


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


def loop_scalars(flight: Flight, metrics: dict[str, Any]) -> dict[str, float]:
    """The replay's per-source scalars (:meth:`ReplayErrors.scalars`) of a flown plan: mean
    error with its standard error, max error, trace of the final error covariance, share of
    missing measurements."""
    E = flight.Xhat[:, -1] - flight.X_true[:, -1]
    return {
        "rollouts": int(E.shape[0]),
        "mean_error": metrics["mean_estimation_error"],
        "mean_error_se": metrics["mean_estimation_error_se"],
        "max_error": metrics["max_estimation_error"],
        "final_cov_trace": float(error_cov_trace(E)),
        "missing_share": metrics["missing"] / metrics["measurements"],
    }


Z_95 = 1.959964
"""Two-sided 95 % normal quantile: a difference of two roll-out means (each over tens of
independent roll-outs, so nearly normal) larger than ``Z_95`` standard errors is significant."""


def compare_metric(
    better: dict[str, Any], baseline: dict[str, Any], key: str
) -> dict[str, float | bool]:
    """``baseline[key] - better[key]`` and its standard error ``sqrt(se_1^2 + se_2^2)`` (the
    plans' roll-outs are independent, ``key + "_se"`` their standard errors); ``ratio`` is the
    difference in standard errors, ``lower_by_more_than_se`` whether ``better`` is lower by
    more than one, ``lower_significantly`` whether by more than :data:`Z_95`."""
    diff = baseline[key] - better[key]
    se = float(np.hypot(better[key + "_se"], baseline[key + "_se"]))
    return {
        "difference": float(diff),
        "standard_error": se,
        "ratio": float(diff / se) if se > 0 else float("nan"),
        "lower_by_more_than_se": bool(diff > se),
        "lower_significantly": bool(diff > Z_95 * se),
    }


def lower_level(comparison: dict[str, Any]) -> str:
    """How much lower a :func:`compare_metric` result says ``better`` is, from its ``difference``
    and ``standard_error``: ``"significant"`` (more than :data:`Z_95` standard errors),
    ``"one_se"`` (more than one, not significant) or ``"not_lower"``."""
    diff, se = comparison["difference"], comparison["standard_error"]
    if diff > Z_95 * se:
        return "significant"
    return "one_se" if diff > se else "not_lower"
