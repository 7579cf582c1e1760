"""Pipeline stage ``plan``: one SCvx rendezvous plan per ``lambda_obs`` with the learned envelope.

Each plan solves Eq:sat_obs (cost minus ``lambda_obs D_lower``; CW dynamics Eq:HCWx-Eq:HCWz,
keep-out eq:constraint, within the measured range when ``[plan] within_measured_range``).

Writes ``plan/trajectories.parquet`` (:mod:`eatraj.trajectories`, label column ``lambda_obs``)
and ``plan/plans.json`` (the planner's summaries with the SCvx histories); its summary holds one
entry per plan with the fuel ``sum_t ||u_t||``, the delta-v, the largest range and whether the
plan leaves the measured ranges (where the envelope is an extrapolation).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from eatraj.outputs import RunWriter
from eatraj.pipeline.context import Context
from eatraj.stages import Stage
from eatraj.trajectories import write_trajectories
from planner.rendezvous_scenario import RendezvousScenario
from planner.scvx_settings import SCvxSettings


@dataclass(frozen=True)
class PlanKey:
    """The plan stage's own settings (the envelope enters through the chained key)."""

    lambda_obs: list[float]
    scenario: RendezvousScenario
    scvx: SCvxSettings


def _entry(plan: Any, dt: float, range_m: list[float]) -> dict[str, Any]:
    """The stage summary's entry of one plan (``X: [T+1, 6]``, ``U: [T, 3]``)."""
    lo, hi = range_m
    fuel = float(np.linalg.norm(plan.U, axis=1).sum())
    ranges = np.linalg.norm(plan.X[:, :3], axis=1)
    entry = {k: v for k, v in plan.summary().items() if k not in ("history", "mc")}
    return entry | {
        "fuel": fuel,
        "delta_v_mps": fuel * dt,
        "max_range_m": float(ranges.max()),
        "leaves_measured_ranges": bool(ranges.min() < lo - 1e-6 or ranges.max() > hi + 1e-6),
    }


def _run(ctx: Context, stage_dir: Path, results: dict[str, Any]) -> dict[str, Any]:
    from envelope.envelope_file import load_envelope
    from planner.rendezvous import Rendezvous

    scenario = ctx.scenario
    env = load_envelope(ctx.out / results["envelope"]["envelope_file"], state_dim=6)
    problem = Rendezvous(scenario, env, ctx.cfg.plan.scvx)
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
    return {"plans": [_entry(p, scenario.dt, range_m) for p in plans]}


def stage(ctx: Context) -> Stage:
    """The plan stage of ``ctx`` (see the module docstring)."""
    plan = ctx.cfg.plan
    key = PlanKey(list(plan.lambda_obs), ctx.scenario, plan.scvx)
    return Stage("plan", key, lambda d, r: _run(ctx, d, r))
