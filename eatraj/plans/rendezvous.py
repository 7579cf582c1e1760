"""``eatraj plan rendezvous``: estimation-aware rendezvous with a keep-out sphere (sec:sat).

Plans one SCvx trajectory per ``lambda_obs`` of Eq:sat_obs (Clohessy-Wiltshire dynamics
Eq:HCWx-Eq:HCWz, keep-out eq:constraint) on the same compiled subproblem, evaluates each with
the observer Monte Carlo, and writes ``summary.json``, ``trajectories.parquet``
(:mod:`planner.trajectories`, ``t`` in seconds), ``monte_carlo.parquet`` and four figures into
``--out`` (see docs/rendezvous.md).
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from eatraj import package_version
from eatraj.config import to_dict
from eatraj.limits import MAX_LAMBDA_OBS
from eatraj.plans import add_plan_command, check_plan, resolve_plan
from planner.rendezvous_scenario import RENDEZVOUS_SCVX, RendezvousScenario
from planner.scvx_settings import SCvxSettings
from planner.trajectories import write_columns, write_trajectories

DEFAULT_ENVELOPE = Path(__file__).resolve().parents[2] / "data" / "envelope_default.json"
"""The shipped default envelope (Sun along ``-x``; see ``planner.rendezvous.default_envelope``)."""


@dataclass(frozen=True)
class RendezvousPlanConfig:
    """Options of ``eatraj plan rendezvous`` (TOML keys; defaults are the embedded default).

    ``scenario`` and ``scvx`` are TOML tables with the fields of
    :class:`planner.rendezvous.RendezvousScenario` and :class:`planner.scvx.SCvxSettings`.
    """

    lambda_obs: list[float] = field(default_factory=lambda: [0.0, 1.0, 2.0, 3.0])
    envelope: Path = DEFAULT_ENVELOPE
    rollouts: int = 1000
    seed: int = 0
    figures: bool = True
    scenario: RendezvousScenario = field(default_factory=RendezvousScenario)
    scvx: SCvxSettings = field(default_factory=lambda: RENDEZVOUS_SCVX)

    def __post_init__(self) -> None:
        check_plan("lambda_obs", self.lambda_obs, MAX_LAMBDA_OBS, self.rollouts, self.seed)


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``rendezvous`` scenario parser."""
    p = add_plan_command(
        subparsers,
        "rendezvous",
        handle,
        "spacecraft rendezvous: estimation-aware SCvx with a keep-out sphere, observer MC",
        "Plan Clohessy-Wiltshire rendezvous trajectories from [7, 20, 10] m to the 10 m keep-out "
        "sphere of the target with SCvx, one per observability weight lambda_obs, with the "
        "sensor-size envelope of an envelope file (default: Sun along -x), then evaluate each "
        "plan with a Luenberger-observer Monte Carlo.",
        "lambda_obs",
        "observability weights",
    )
    p.add_argument("--envelope", type=Path, default=None, help="envelope JSON file")


def handle(args: argparse.Namespace) -> int:
    """Resolve the config, plan and evaluate every ``lambda_obs``, write the run directory."""
    import logging

    from envelope.envelope_file import file_sha256, load_envelope
    from render.outputs import RunWriter

    log = logging.getLogger("eatraj.plan.rendezvous")
    cfg = resolve_plan(RendezvousPlanConfig, args)
    from planner.evaluation import monte_carlo_columns  # cvxpy: after the input checks
    from planner.rendezvous import Rendezvous

    sc = cfg.scenario
    envelope = load_envelope(cfg.envelope, state_dim=6)
    rz = Rendezvous(sc, envelope, cfg.scvx)
    rz.check_start(np.asarray(sc.x0))
    plans = []
    for i, lam in enumerate(cfg.lambda_obs):
        plan = rz.plan(lam)
        rz.evaluate(plan, cfg.rollouts, cfg.seed, i)
        plans.append(plan)
        level = logging.INFO if plan.converged else logging.WARNING
        log.log(
            level,
            "lambda_obs %g: %s after %d iterations (%.2f s), final Sun angle %.1f deg, "
            "mean integrated error %.3g",
            lam,
            "converged" if plan.converged else f"NOT converged ({plan.scvx.reason})",
            plan.scvx.iterations,
            plan.scvx.seconds,
            plan.final_sun_angle_deg,
            plan.mc.mean_integrated_error,
        )
    summary = {
        "scenario": "rendezvous",
        "envelope": {"path": str(cfg.envelope), "sha256": file_sha256(cfg.envelope)},
        "keepout_radius": sc.keepout_radius,
        "sun": sc.sun_unit.tolist(),
        "sensor": rz.sensor.params(),
        "compile_seconds": rz.solver.compile_seconds,
        "runs": [plan.summary() for plan in plans],
        "config": to_dict(cfg),
        "version": package_version(),
    }
    with RunWriter(args.out) as run:
        run.write_json("summary.json", summary)
        write_trajectories(run.path("trajectories.parquet"), [(p.X, p.U) for p in plans], sc.dt)
        write_columns(
            run.path("monte_carlo.parquet"), monte_carlo_columns([p.mc for p in plans], sc.dt)
        )
        if cfg.figures:
            from report.plans import rendezvous_figures

            rendezvous_figures(run, rz.scenario, plans)
    return 0
