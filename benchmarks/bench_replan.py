"""Receding-horizon replanning (planner/replan.py): cost per replan and its effect, printed.

The plans, envelope and scenario of a default pipeline run directory (``--run``; its
``plan/trajectories.parquet`` and ``envelope/envelope.json``) are flown in closed loop
(:mod:`planner.closed_loop`, the default ``[evaluate.loop]``; with the plan stage's
``keepout_delta``, the replans' chance margin has its calibrated sensor error model from the
run's measure dataset and starts from the loop's predicted state at the replanning node,
:func:`planner.margin.loop_start`) with envelope measurements (a), for
the ``lambda_obs`` of ``--lambdas``, without replanning and with replanning every ``N`` nodes for
each ``N`` of ``--intervals``. Every configuration of a seed shares the disturbance and
measurement draws (common random numbers), so each effect is a paired difference per roll-out
with its standard error. ``N`` is chosen on ``--validation-seed`` (the smallest mean terminal
position error over the plans) and reported on ``--test-seed``. Usage::

    .venv/bin/python benchmarks/bench_replan.py --run data/runs/h24b/seed2
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import numpy as np

from eatraj.pipeline.plan import sensor_error_of
from eatraj.pipeline_config import PipelineConfig
from eatraj.stages import read_marker
from envelope.envelope_file import load_envelope
from planner.closed_loop import EnvelopeMeasure, Flight, fly, replan_cost
from planner.cw import ClohessyWiltshire
from planner.replan import Replanner
from planner.sensors import QuadraticSensor
from planner.trajectories import read_trajectories


def per_rollout(f: Flight) -> dict[str, np.ndarray]:
    """Terminal position error (against the plan's end, and against the roll-out's own nominal's
    end), the shift of the nominal's end, keep-out violation and depth, delta-v: ``[R]`` each
    (the paired differences need the roll-outs: :meth:`Flight.per_rollout`'s, and the nominals'
    ends, which :meth:`Flight.metrics` does not measure)."""
    T, m = f.T, f.per_rollout()
    depth = f.d - m["min_distance_m"]
    return {
        "terminal_m": m["terminal_position_error_m"],
        "terminal_to_nominal_m": np.linalg.norm(f.X_true[:, T, :3] - f.Xnom[:, T, :3], axis=-1),
        "end_shift_m": np.linalg.norm(f.Xnom[:, T, :3] - f.Xbar[T, :3], axis=-1),
        "violated": (depth > 0).astype(float),
        "depth_m": np.maximum(depth, 0.0),
        "delta_v_mps": m["delta_v_mps"],
    }


def mean_se(v: np.ndarray) -> str:
    return f"{v.mean():.4f} +- {v.std(ddof=1) / np.sqrt(v.size):.4f}"


def flights(args, runs, model, sensor, cfg, replanner, seed: int, N: int | None) -> list[Flight]:
    out = []
    for k, run in runs:
        lam = run.labels["lambda_obs"]
        policy = None if N is None else replanner.policy(lam, N)
        d = replanner.scenario.keepout_radius
        f = Flight(model, run.X, run.U, sensor, cfg, args.rollouts, seed, k, d, replan=policy)
        fly([f], EnvelopeMeasure(sensor, args.rollouts, run.X.shape[0], seed, k))
        out.append(f)
    return out


def evaluate_seed(args, runs, model, sensor, cfg, replanner, seed: int, intervals) -> dict:
    """Per ``N`` (``None``: no replanning): the flights of every plan and the wall time."""
    out = {}
    for N in (None, *intervals):
        start = time.perf_counter()
        fs = flights(args, runs, model, sensor, cfg, replanner, seed, N)
        out[N] = (fs, time.perf_counter() - start)
    return out


def cost_line(label: str, records: list[dict]) -> str:
    c = replan_cost(records)
    return (
        f"  cost per replan, {label} ({c['replans']}): wall median "
        f"{c['replan_seconds_median']:.3f} s, max {c['replan_seconds_max']:.3f} s; SCvx iterations "
        f"median {c['replan_iterations_median']:.0f}, max {c['replan_iterations_max']}; converged "
        f"{c['replan_converged_share']:.3f}, adopted {c['replan_adopted_share']:.3f}"
    )


def report(runs, results: dict, seed: int) -> None:
    base = results[None][0]
    for N, (fs, seconds) in results.items():
        records = [r for f in fs for r in f.replans]
        print(f"seed {seed}, replan_interval {N}: {seconds:.1f} s wall")
        if records:
            print(cost_line("all plans", records))
            for (_, run), f in zip(runs, fs, strict=True):
                print(cost_line(f"lambda_obs {run.labels['lambda_obs']:g}", f.replans))
        for (_, run), f, f0 in zip(runs, fs, base, strict=True):
            m, m0 = per_rollout(f), per_rollout(f0)
            line = f"  lambda_obs {run.labels['lambda_obs']:g}:"
            for key in m:
                line += f" {key} {mean_se(m[key])}"
                if N is not None:
                    line += f" (diff {mean_se(m[key] - m0[key])})"
            print(line)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--run", type=Path, required=True)
    p.add_argument("--lambdas", type=float, nargs="+", default=[0.0, 3.0])
    p.add_argument("--intervals", type=int, nargs="+", default=[25, 50, 75])
    p.add_argument("--rollouts", type=int, default=10)
    p.add_argument("--validation-seed", type=int, default=11)
    p.add_argument("--test-seed", type=int, default=12)
    args = p.parse_args()
    cfg = PipelineConfig()
    # A run directory of an earlier version (stage.json without a checksum) is read as it is.
    plan_summary = read_marker(args.run / "plan", accept_unchecked=True)["summary"]
    scenario = dataclasses.replace(cfg.scenario, keepout_delta=plan_summary.get("keepout_delta"))
    env = load_envelope(args.run / "envelope" / "envelope.json", state_dim=6)
    every = read_trajectories(args.run / "plan" / "trajectories.parquet")
    runs = [(k, r) for k, r in enumerate(every) if r.labels["lambda_obs"] in args.lambdas]
    model = ClohessyWiltshire(scenario.dt, scenario.mean_motion)
    sensor = QuadraticSensor.from_envelope(env)
    loop = cfg.evaluate.loop
    options: dict = {"settings": cfg.plan.scvx, "loop": loop}
    if scenario.keepout_delta is not None:  # the plan stage's calibrated error model
        measure = read_marker(args.run / "measure", accept_unchecked=True)["summary"]
        error = sensor_error_of(args.run / measure["dataset"], env, loop.min_Lambda)
        if error.summary() != plan_summary["sensor_error"]:
            raise SystemExit(f"sensor error {error.summary()} is not the plan stage's")
        options["sensor_error"] = error
    replanner = Replanner(scenario, env, **options)
    print(
        f"run {args.run}, scenario keepout_delta {scenario.keepout_delta}, sensor error "
        f"{plan_summary.get('sensor_error')}, {args.rollouts} roll-outs per plan, envelope "
        f"measurements (a)"
    )
    start = time.perf_counter()
    nodes = sorted({t for N in args.intervals for t in range(N, scenario.nodes - 2, N)})
    for t in nodes:
        replanner.problem(t)
    print(
        f"compile: {len(nodes)} remaining-horizon problems in "
        f"{time.perf_counter() - start:.1f} s (lambda_obs = 0's task solver on first use)"
    )
    val = evaluate_seed(
        args, runs, model, sensor, loop, replanner, args.validation_seed, args.intervals
    )
    report(runs, val, args.validation_seed)
    score = {
        N: float(np.mean([f.metrics()["terminal_position_error_m"] for f in val[N][0]]))
        for N in args.intervals
    }
    chosen = min(score, key=score.get)
    print(f"validation: mean terminal error per N {score}; chosen N = {chosen}")
    test = evaluate_seed(args, runs, model, sensor, loop, replanner, args.test_seed, [chosen])
    report(runs, test, args.test_seed)


if __name__ == "__main__":
    main()
