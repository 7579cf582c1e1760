"""Cost per rendered measurement: the closed loop's step-synchronous batches against the replay.

On the plans and envelope of a finished pipeline run (``--run DIR``, e.g. the default pipeline's
``data/runs/h3/default``), with the pipeline's default settings otherwise, in the same process
and on the same machine:

1. *replay*: the measurement job on the plans' nodes, ``R`` samples per node, in shards of
   ``[evaluate] shard_size`` (what ``mode = "replay"`` runs; :func:`render.job.run_job`);
2. *closed loop*: every plan flown with the rendered sensor at the true state, all roll-outs of
   all plans rendered per node as one batch on a persistent pool
   (:func:`eatraj.pipeline.evaluate.fly_rendered`), the estimator and LQR in between;
3. the same closed loop with a free sensor (``y = p``): the simulator's own cost.

Prints wall seconds, rendered measurements and seconds per measurement, and the ratio closed loop
/ replay (``--repeats`` alternates the two, for a loaded machine). ``--nodes N`` flies only the
first ``N`` nodes of every plan: the same per-node batch as the pipeline (all plans x ``R``), in
less time. Measures only; asserts nothing.

    python benchmarks/bench_closed_loop.py --run DIR [--rollouts R] [--nodes N] [--workers N]
        [--engine local|dask] [--repeats K]
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time
from pathlib import Path

import numpy as np

from eatraj.pipeline.context import Context
from eatraj.pipeline.evaluate import fly_rendered
from eatraj.pipeline_config import PipelineConfig
from envelope.envelope_file import load_envelope
from planner import evaluation
from planner.closed_loop import Flight, fly
from planner.cw import ClohessyWiltshire
from planner.sensors import QuadraticSensor
from planner.trajectories import read_trajectories


def _flights(ctx: Context, runs: list, sensor: QuadraticSensor, rollouts: int) -> list[Flight]:
    sc, ev = ctx.scenario, ctx.cfg.evaluate
    model = ClohessyWiltshire(sc.dt, sc.mean_motion)
    return [
        Flight(model, r.X, r.U, sensor, ev.loop, rollouts, ev.seed, k, sc.keepout_radius, True)
        for k, r in enumerate(runs)
    ]


def replay(ctx: Context, runs: list, rollouts: int, tmp: Path) -> tuple[float, float, int]:
    """Wall seconds, CPU seconds (workers + this process) and measurements of the replay's
    measurement job."""
    ev = ctx.cfg.evaluate
    states = evaluation.node_states([r.X for r in runs])
    start = time.perf_counter()
    job = ctx.measurement_job(states, rollouts, ev.seed, ev.shard_size, tmp / f"job-{start}")
    return time.perf_counter() - start, job.worker_cpu_seconds + job.cpu_seconds, job.n_rows


def loop(
    ctx: Context, runs: list, sensor: QuadraticSensor, rollouts: int
) -> tuple[float, float, int]:
    """Wall seconds, CPU seconds (workers + this process) and measurements of the closed loop
    with the rendered sensor."""
    flights = _flights(ctx, runs, sensor, rollouts)
    start = time.perf_counter()
    _, timing = fly_rendered(ctx, flights, len(runs[0].X))
    cpu = timing["worker_cpu_seconds"] + timing["cpu_seconds"]
    return time.perf_counter() - start, cpu, timing["rendered"]


def free(ctx: Context, runs: list, sensor: QuadraticSensor, rollouts: int) -> float:
    """Wall seconds of the closed loop with the sensor ``y = p`` (no rendering)."""
    flights = _flights(ctx, runs, sensor, rollouts)
    start = time.perf_counter()
    fly(flights, lambda t, X: X[:, :3].copy())
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", type=Path, required=True, help="a finished pipeline run")
    parser.add_argument("--rollouts", type=int, default=None, help="default: perception_rollouts")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--engine", choices=("local", "dask"), default="local")
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument("--nodes", type=int, default=None, help="first N nodes of every plan")
    args = parser.parse_args()
    cfg = dataclasses.replace(PipelineConfig(), workers=args.workers, engine=args.engine)
    ctx = Context.create(cfg, args.run)
    runs = read_trajectories(args.run / "plan" / "trajectories.parquet")
    if args.nodes is not None:
        n = args.nodes
        runs = [dataclasses.replace(r, t=r.t[:n], X=r.X[:n], U=r.U[: n - 1]) for r in runs]
    env = load_envelope(args.run / "envelope" / "envelope.json", state_dim=6)
    sensor = QuadraticSensor.from_envelope(env)
    R = args.rollouts or cfg.evaluate.perception_rollouts
    print(
        f"{len(runs)} plans x {len(runs[0].X)} nodes x {R} roll-outs, {args.workers} workers, "
        f"engine {args.engine}, chunk_size {cfg.evaluate.chunk_size}, "
        f"shard_size {cfg.evaluate.shard_size}"
    )
    wall, cpu = [], []
    with tempfile.TemporaryDirectory() as tmp:
        for rep in range(args.repeats):
            t_r, c_r, n_r = replay(ctx, runs, R, Path(tmp))
            t_c, c_c, n_c = loop(ctx, runs, sensor, R)
            wall.append((t_c / n_c) / (t_r / n_r))
            cpu.append((c_c / n_c) / (c_r / n_r))
            print(
                f"repeat {rep}: replay {t_r:.1f} s wall, {c_r:.1f} s CPU / {n_r} = "
                f"{1e3 * t_r / n_r:.2f} ms wall, {1e3 * c_r / n_r:.2f} ms CPU; closed loop "
                f"{t_c:.1f} s wall, {c_c:.1f} s CPU / {n_c} = {1e3 * t_c / n_c:.2f} ms wall, "
                f"{1e3 * c_c / n_c:.2f} ms CPU; ratio wall {wall[-1]:.3f}, CPU {cpu[-1]:.3f}"
            )
    t_f = free(ctx, runs, sensor, R)
    print(f"closed loop with a free sensor (simulator only): {t_f:.2f} s")
    print(
        "ratio closed loop / replay per rendered measurement: wall "
        f"{np.mean(wall):.3f} (geometric mean {np.exp(np.mean(np.log(wall))):.3f}), CPU "
        f"{np.mean(cpu):.3f} (geometric mean {np.exp(np.mean(np.log(cpu))):.3f})"
    )


if __name__ == "__main__":
    main()
