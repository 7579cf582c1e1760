"""Pipeline stage ``plan``: one SCvx rendezvous plan per ``lambda_obs`` with the learned envelope.

Each plan solves Eq:sat_obs (cost minus ``lambda_obs D_lower``; CW dynamics Eq:HCWx-Eq:HCWz,
keep-out eq:constraint, within the measured range when ``[plan] within_measured_range``).

With the scenario's ``keepout_delta`` (the default through ``[plan] safe_keepout``) every plan
holds the chance margin of :mod:`planner.margin` for the closed loop of ``[evaluate.loop]`` with
the rendered sensor's error model :class:`planner.sensor_error.RadialError`, calibrated on the
measure stage's samples (the accepted errors ``z`` at the grid states, ``Lambda`` of the
learned envelope there, cells of the grid's range and Sun-angle levels; docs/rendezvous.md
"Safe keep-out"). The model is calibrated also for ``[evaluate.loop] filter_noise =
"calibrated"``, whose Kalman filter uses it (docs/closed-loop.md).

Writes ``plan/trajectories.parquet`` (:mod:`planner.trajectories`, label column ``lambda_obs``)
and ``plan/plans.json`` (the planner's summaries with the SCvx histories); its summary holds one
entry per plan with the fuel ``sum_t ||u_t||``, the delta-v, the largest range, its elevations
and whether the plan leaves the measured ranges or elevations (where the envelope is an
extrapolation: the grid must cover the directions the plans fly through), and with a margin its
two parts at the last node; the summary's ``sensor_error`` holds the calibrated model and
``measured_elevation_deg`` the measure grid's elevation range.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from eatraj.pipeline.context import Context
from eatraj.stages import Stage
from planner.closed_loop import ClosedLoopConfig
from planner.rendezvous_scenario import RendezvousScenario
from planner.scvx_settings import SCvxSettings
from planner.trajectories import write_trajectories
from render.outputs import RunWriter


@dataclass(frozen=True)
class PlanKey:
    """The plan stage's own settings (the envelope enters through the chained key)."""

    lambda_obs: list[float]
    scenario: RendezvousScenario
    scvx: SCvxSettings
    loop: ClosedLoopConfig


def elevation_deg(P: np.ndarray) -> np.ndarray:
    """Elevation above the Hill x-y plane (degrees) of the positions ``P: [N, 3]``."""
    return np.degrees(np.arctan2(P[:, 2], np.linalg.norm(P[:, :2], axis=1)))


def _entry(plan: Any, dt: float, range_m: list[float], measured_el: list[float]) -> dict[str, Any]:
    """The stage summary's entry of one plan (``X: [T+1, 6]``, ``U: [T, 3]``; with a chance
    margin, its two parts as the planner computed them, ``RendezvousPlan.margin_terms``)."""
    lo, hi = range_m
    fuel = float(np.linalg.norm(plan.U, axis=1).sum())
    ranges = np.linalg.norm(plan.X[:, :3], axis=1)
    el = elevation_deg(plan.X[:, :3])
    entry = {k: v for k, v in plan.summary().items() if k not in ("history", "mc")}
    if plan.margin_terms is not None:
        dispersion, bias = plan.margin_terms
        entry |= {
            "margin_dispersion_final": float(dispersion[-1]),
            "margin_bias_final": float(bias[-1]),
        }
    return entry | {
        "fuel": fuel,
        "delta_v_mps": fuel * dt,
        "max_range_m": float(ranges.max()),
        "leaves_measured_ranges": bool(ranges.min() < lo - 1e-6 or ranges.max() > hi + 1e-6),
        "elevation_deg": [float(el.min()), float(el.max())],
        "leaves_measured_elevations": bool(
            el.min() < measured_el[0] - 1e-6 or el.max() > measured_el[1] + 1e-6
        ),
    }


def sensor_error_of(dataset: Path, envelope: Any, min_Lambda: float) -> Any:
    """:func:`planner.sensor_error.calibrate` on the accepted samples of the measure dataset
    (``Lambda`` of ``envelope`` at their states, floored at ``min_Lambda`` as in the filter;
    cells of the grid's range and Sun-angle levels)."""
    from envelope.dataset import ERROR_COLUMNS, STATE_COLUMNS, read_dataset
    from planner.sensor_error import calibrate

    frame = read_dataset(dataset, drop_empty_states=True).frame
    frame = frame[frame["ok"].to_numpy(bool)]
    X = frame[list(STATE_COLUMNS)].to_numpy(float)
    levels = np.c_[frame["range_m"].round(6), frame["sun_angle_rad"].round(6)]
    cell = np.unique(levels, axis=0, return_inverse=True)[1].ravel()
    return calibrate(
        X[:, :3],
        frame[list(ERROR_COLUMNS)].to_numpy(float),
        np.maximum(envelope(X), min_Lambda),
        frame["state_index"].to_numpy(int),
        cell,
    )


def _run(ctx: Context, stage_dir: Path, results: dict[str, Any]) -> dict[str, Any]:
    from envelope.envelope_file import load_envelope
    from planner.rendezvous import Rendezvous
    from planner.sensor_error import BALL
    from render.grids import states_from_grid

    scenario = ctx.scenario
    loop = ctx.cfg.evaluate.loop
    env = load_envelope(ctx.out / results["envelope"]["envelope_file"], state_dim=6)
    error = BALL
    calibrate = scenario.keepout_delta is not None or loop.filter_noise == "calibrated"
    if calibrate:
        error = sensor_error_of(ctx.out / results["measure"]["dataset"], env, loop.min_Lambda)
    problem = Rendezvous(scenario, env, ctx.cfg.plan.scvx, loop=loop, sensor_error=error)
    plans = [problem.plan(lam) for lam in ctx.cfg.plan.lambda_obs]
    with RunWriter(stage_dir) as writer:
        write_trajectories(
            writer.path("trajectories.parquet"),
            [(p.X, p.U) for p in plans],
            scenario.dt,
            {"lambda_obs": [p.lambda_obs for p in plans]},
        )
        writer.write_json("plans.json", [p.summary() for p in plans])
    range_m = results["measure"]["range_m"]
    grid_el = elevation_deg(states_from_grid(ctx.cfg.measure.grid)[:, :3])
    measured_el = [float(grid_el.min()), float(grid_el.max())]
    return {
        "plans": [_entry(p, scenario.dt, range_m, measured_el) for p in plans],
        "measured_elevation_deg": measured_el,
        "keepout_delta": scenario.keepout_delta,
        "sensor_error": error.summary() if calibrate else None,
    }


def stage(ctx: Context) -> Stage:
    """The plan stage of ``ctx`` (see the module docstring)."""
    plan = ctx.cfg.plan
    key = PlanKey(list(plan.lambda_obs), ctx.scenario, plan.scvx, ctx.cfg.evaluate.loop)
    return Stage("plan", key, lambda d, r: _run(ctx, d, r))
