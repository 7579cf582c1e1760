"""The safe keep-out trade (docs/rendezvous.md, "Safe keep-out"): plans with and without the
chance margin of :mod:`planner.margin`, flown in closed loop.

Usage::

    python benchmarks/keepout_margin_table.py plans SEED ROLLOUTS
    python benchmarks/keepout_margin_table.py pipeline RUN_DIR [RUN_DIR ...]
    python benchmarks/keepout_margin_table.py time RUN_DIR

``plans``: the default scenario with ``data/envelope_default.json``, ``lambda_obs = 0, 1, 2, 3``,
``keepout_delta`` none and 0.01; each plan flown by :func:`planner.closed_loop.fly` with the
Kalman filter and envelope measurements (a) (``ClosedLoopConfig()`` defaults, ``ROLLOUTS``
roll-outs, disturbance and measurement streams ``SEED`` with ``run_index = k`` for the k-th
weight). ``pipeline``: the rows of pipeline runs (``plan/plans.json`` and ``plan/stage.json`` for the
margin's dispersion and bias parts, ``evaluate/stage.json``), both sources. Each row: final range, margin at the last node, planned / used delta-v, terminal
position error (mean and standard error), violations, share with its 95 % Clopper-Pearson
interval, deepest violation. ``time``: the pipeline's four default plans with the run's
learned envelope and sensor error model (``plan/stage.json``), with and without the margin,
alternating twice in one process (wall seconds and SCvx iterations).
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

from eatraj.stages import read_marker
from envelope.diagnostics import clopper_pearson
from envelope.envelope_file import load_envelope
from planner.closed_loop import ClosedLoopConfig, EnvelopeMeasure, Flight, fly
from planner.rendezvous import Rendezvous
from planner.rendezvous_scenario import RendezvousScenario

WEIGHTS = (0.0, 1.0, 2.0, 3.0)
PARTS = ("margin_dispersion_final", "margin_bias_final")


def row(label: str, plan: dict, m: dict) -> str:
    """One markdown row from a plan summary and closed-loop metrics."""
    R, v = m["rollouts"], m["keepout_violations"]
    lo, hi = clopper_pearson(v, R)
    iters = f"{plan['iterations']}" + ("" if plan["converged"] else " (cap)")
    margin = f"{plan.get('chance_margin_final') or 0:.4f}"
    if plan.get("margin_bias_final") is not None:
        margin += f" ({plan['margin_dispersion_final']:.4f} + {plan['margin_bias_final']:.4f})"
    return (
        f"| {plan['lambda_obs']:g} | {label} | {iters} | "
        f"{np.linalg.norm(plan['final_position']):.4f} | {margin} | "
        f"{m['planned_delta_v_mps']:.3f} / {m['delta_v_mps']:.3f} | "
        f"{m['terminal_position_error_m']:.4f} +- {m['terminal_position_error_m_se']:.4f} | "
        f"{v} / {R} | {v / R:.4f} [{lo:.4f}, {hi:.4f}] | {m['keepout_depth_max_m']:.3f} |"
    )


def plans(seed: int, rollouts: int) -> None:
    """The ``plans`` table (module docstring)."""
    env = load_envelope(Path("data/envelope_default.json"), 6)
    cfg = ClosedLoopConfig()
    for delta in (None, 0.01):
        rz = Rendezvous(RendezvousScenario(keepout_delta=delta), env, loop=cfg)
        for k, lam in enumerate(WEIGHTS):
            p = rz.plan(lam)
            d = rz.scenario.keepout_radius
            f = Flight(rz.model, p.X, p.U, rz.sensor, cfg, rollouts, seed, k, d)
            fly([f], EnvelopeMeasure(rz.sensor, rollouts, p.X.shape[0], seed, k))
            print(row(f"{delta} (a) envelope", p.summary(), f.metrics()), flush=True)


def timing(run: str) -> None:
    """The ``time`` rows (module docstring)."""
    from eatraj.pipeline_config import PipelineConfig
    from planner.sensor_error import RadialError

    env = load_envelope(Path(run, "envelope", "envelope.json"), 6)
    stage = read_marker(Path(run, "plan"), accept_unchecked=True)["summary"]
    error = RadialError(**stage["sensor_error"])
    cfg = PipelineConfig()
    for rep in range(2):
        for delta in (cfg.scenario.keepout_delta, None):
            t0 = time.perf_counter()
            scenario = dataclasses.replace(cfg.scenario, keepout_delta=delta)
            rz = Rendezvous(
                scenario, env, cfg.plan.scvx, loop=cfg.evaluate.loop, sensor_error=error
            )
            iters = [rz.plan(lam).summary()["iterations"] for lam in cfg.plan.lambda_obs]
            print(
                f"{rep} keepout_delta {delta}: {time.perf_counter() - t0:.1f} s, {iters}",
                flush=True,
            )


def pipeline(runs: list[str]) -> None:
    """The ``pipeline`` table (module docstring)."""
    for run in runs:
        summaries = json.loads(Path(run, "plan", "plans.json").read_text())
        entries = read_marker(Path(run, "plan"), accept_unchecked=True)["summary"]["plans"]
        summaries = [
            s | {k: e.get(k) for k in PARTS} for s, e in zip(summaries, entries, strict=True)
        ]
        stage = read_marker(Path(run, "evaluate"), accept_unchecked=True)
        for p, e in zip(summaries, stage["summary"]["plans"], strict=True):
            for src in ("perception", "envelope"):
                print(row(f"{run} {src}", p, e["closed_loop"][src]))


if __name__ == "__main__":
    if len(sys.argv) == 4 and sys.argv[1] == "plans":
        plans(int(sys.argv[2]), int(sys.argv[3]))
    elif len(sys.argv) >= 3 and sys.argv[1] == "pipeline":
        pipeline(sys.argv[2:])
    elif len(sys.argv) == 3 and sys.argv[1] == "time":
        timing(sys.argv[2])
    else:
        sys.exit(
            "usage: keepout_margin_table.py plans SEED ROLLOUTS | pipeline RUN_DIR ... | time RUN_DIR"
        )
