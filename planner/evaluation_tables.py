"""The evaluate stage's tables: per-node frames, per-plan summary entries, baseline comparisons.

The plans ``X: [T+1, 6]`` of a ``lambda_obs`` sweep are flown (closed loop,
:mod:`planner.closed_loop`) or replayed (:mod:`planner.evaluation`) with measurements from two
sources (:data:`SOURCES`). This module lays their numbers out: the series over time of one plan
and source (:func:`replay_series`, :func:`closed_loop_series`), every roll-out's terminal
deviation (:func:`terminal_frame`), every rendered measurement with ``Lambda`` at its true state
(:func:`measurement_frame`), the summary's entry of every plan (:func:`closed_loop_entries`,
:func:`replay_entries`, which also replays the plans) and each plan against the smallest
``lambda_obs`` (:func:`against_baseline`).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import pandas as pd

from planner import evaluation
from planner.model import Model
from planner.observer import error_cov_trace, sample_measurements
from planner.trajectories import Trajectory

SOURCES = ("envelope", "perception")
"""(a) measurements from the envelope's output sets, (b) perception in the loop."""

LOOP_COMPARED = (
    "terminal_position_error_m",
    "mean_estimation_error",
    "terminal_velocity_error_mps",
)
"""The closed-loop metrics compared against the smallest ``lambda_obs`` (with standard errors)."""


def check_envelope_on_plans(
    env: Callable[[np.ndarray], np.ndarray], lambdas: Sequence[float], Xs: Sequence[np.ndarray]
) -> None:
    """Raise ``ValueError`` naming the plan and node where the envelope ``Lambda(X)`` of a plan
    ``X: [T+1, 6]`` is negative (it is not a set size there)."""
    for lam, X in zip(lambdas, Xs, strict=True):
        sizes = env(X)
        if np.min(sizes) < 0:
            t = int(np.argmin(sizes))
            raise ValueError(
                f"the envelope is negative ({sizes[t]:.3g} m) at node {t} of the lambda_obs = "
                f"{lam:g} plan; it is not a set size there (let the measure grid cover the plans)"
            )


def replay_series(
    lam: float, source: str, t: np.ndarray, loop: evaluation.ReplayErrors
) -> pd.DataFrame:
    """Error and covariance over time ``t: [T+1]`` of one replayed plan and source."""
    return pd.DataFrame(
        {
            "lambda_obs": lam,
            "source": source,
            "t": t,
            "err_mean": loop.stats.err_mean,
            "err_max": loop.stats.err_max,
            "cov_trace": loop.stats.cov_trace,
        }
    )


def measurement_frame(
    rows: pd.DataFrame, lambdas: Sequence[float], nodes: int, dt: float, Lambda_rows: np.ndarray
) -> pd.DataFrame:
    """Every perception measurement with its plan, time and ``Lambda`` at its true state.

    ``rows`` are the measurement job's rows (``state_index = k nodes + t``), ``Lambda_rows: [N]``
    the envelope at each row's true state, ``dt`` the node spacing in seconds.
    """
    s = rows["state_index"].to_numpy(int)
    return pd.DataFrame(
        {
            "lambda_obs": np.asarray(lambdas)[s // nodes],
            "t": (s % nodes) * dt,
            "ok": rows["ok"].to_numpy(bool),
            "z_norm": rows["z_norm"].to_numpy(float),
            "Lambda": Lambda_rows,
            "range_m": rows["range_m"].to_numpy(float),
            "sun_angle_rad": rows["sun_angle_rad"].to_numpy(float),
        }
    )


def against_baseline(
    lambdas: Sequence[float], by_source: dict[str, list], compare: Callable[[Any, Any], dict]
) -> dict[str, list[dict]]:
    """Each plan against the smallest ``lambda_obs``'s, per source: ``compare(plan's, base's)``
    of the per-plan items of every source."""
    base = int(np.argmin(lambdas))
    return {
        source: [
            {"lambda_obs": lambdas[k], "baseline_lambda_obs": lambdas[base]}
            | compare(items[k], items[base])
            for k in range(len(lambdas))
            if k != base
        ]
        for source, items in by_source.items()
    }


def closed_loop_series(lam: float, source: str, t: np.ndarray, flight: Any) -> pd.DataFrame:
    """Per-node curves of one flown plan and source (replay's columns plus the loop's); the
    covariance trace is that of the roll-outs' estimation errors ``Xhat - X_true``."""
    curves = flight.series()
    cov_trace = error_cov_trace(flight.Xhat - flight.X_true)
    return pd.DataFrame(
        {"lambda_obs": lam, "source": source, "t": t, "cov_trace": cov_trace} | curves
    )


def terminal_frame(lam: float, source: str, flight: Any) -> pd.DataFrame:
    """Terminal deviation ``x_T - xbar_T`` of every roll-out (position and velocity)."""
    D = flight.X_true[:, -1] - flight.Xbar[-1]
    cols = ("dx", "dy", "dz", "dvx", "dvy", "dvz")
    return pd.DataFrame(
        {"lambda_obs": lam, "source": source, "rollout": np.arange(flight.R)}
        | {c: D[:, i] for i, c in enumerate(cols)}
    )


def compare_loop(metrics: dict[str, Any], base: dict[str, Any]) -> dict[str, Any]:
    """Every metric of :data:`LOOP_COMPARED` of a flown plan against the baseline's."""
    return {key: evaluation.compare_metric(metrics, base, key) for key in LOOP_COMPARED}


def compare_estimation(metrics: dict[str, Any], base: dict[str, Any]) -> dict[str, Any]:
    """The mean estimation error of a flown plan against the baseline's."""
    return evaluation.compare_metric(metrics, base, "mean_estimation_error")


def closed_loop_entries(
    times: Sequence[np.ndarray],
    lambdas: Sequence[float],
    flown: dict[str, list],
    metrics: dict[str, list],
    rows: pd.DataFrame,
    Lambda_rows: np.ndarray,
) -> tuple[list[dict[str, Any]], list[pd.DataFrame], list[pd.DataFrame]]:
    """The summary's entry of every flown plan, and its series and terminal frames per source.

    ``times[k]: [T+1]`` are plan ``k``'s node times in seconds, ``flown[source][k]`` the
    flight of plan ``k``, ``metrics[source][k]`` its metrics, ``rows`` the rendered
    measurements and ``Lambda_rows: [N]`` the envelope at their true states.
    """
    plan_of_row = rows["state_index"].to_numpy(int) // len(times[0])
    series, terminal, per_plan = [], [], []
    for k, lam in enumerate(lambdas):
        entry: dict[str, Any] = {"lambda_obs": lam}
        for source in SOURCES:
            f = flown[source][k]
            entry[source] = evaluation.loop_scalars(f, metrics[source][k])
            series.append(closed_loop_series(lam, source, times[k], f))
            terminal.append(terminal_frame(lam, source, f))
        entry["closed_loop"] = {source: metrics[source][k] for source in SOURCES}
        in_plan = plan_of_row == k
        entry["inside"] = evaluation.inside_share(rows[in_plan], Lambda_rows[in_plan])
        per_plan.append(entry)
    return per_plan, series, terminal


def replay_entries(
    model: Model,
    runs: Sequence[Trajectory],
    lambdas: Sequence[float],
    envelope_source: tuple[Any, int, int],
    Y_b: np.ndarray,
    rows: pd.DataFrame,
    Lambda_rows: np.ndarray,
) -> tuple[list[dict[str, Any]], list[pd.DataFrame], dict[str, list]]:
    """Replay every plan with both sources: the summary's entry of every plan, its series frames
    and the :class:`planner.evaluation.ReplayErrors` per source.

    ``envelope_source = (sensor, rollouts, seed)``: source (a), measurements uniform in the
    sensor's output sets (:func:`planner.observer.sample_measurements`, run index ``k`` per
    plan); ``Y_b: [K, R, T+1, 3]`` the perception measurements (b) of ``rows``
    (:func:`planner.evaluation.measurements_from_rows`), ``Lambda_rows: [N]`` the envelope at the
    rows' true states.
    """
    sensor, rollouts, seed = envelope_source
    plan_of_row = rows["state_index"].to_numpy(int) // len(runs[0].X)
    by_run: dict[str, list] = {source: [] for source in SOURCES}
    series, per_plan = [], []
    for k, run in enumerate(runs):
        Y_a = sample_measurements(model, sensor, run.X, rollouts, seed, k)
        entry: dict[str, Any] = {"lambda_obs": lambdas[k]}
        for source, Y in zip(SOURCES, (Y_a, Y_b[k]), strict=True):
            loop = evaluation.observe(model, run.X, run.U, Y)
            by_run[source].append(loop)
            entry[source] = loop.scalars()
            series.append(replay_series(lambdas[k], source, run.t, loop))
        in_plan = plan_of_row == k
        entry["inside"] = evaluation.inside_share(rows[in_plan], Lambda_rows[in_plan])
        per_plan.append(entry)
    return per_plan, series, by_run
