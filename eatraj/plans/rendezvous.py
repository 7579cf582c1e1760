"""``eatraj plan rendezvous``: estimation-aware rendezvous with a keep-out sphere (sec:sat).

Plans one SCvx trajectory per ``lambda_obs`` of Eq:sat_obs (Clohessy-Wiltshire dynamics
Eq:HCWx-Eq:HCWz, keep-out eq:constraint) on the same compiled subproblem, evaluates each with
the observer Monte Carlo, and writes ``summary.json``, ``trajectories.parquet``
(:mod:`eatraj.trajectories`, ``t`` in seconds), ``monte_carlo.parquet`` and four figures into
``--out`` (see docs/rendezvous.md).
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from eatraj.config import check_sweep
from eatraj.limits import MAX_LAMBDA_OBS, check_rollouts, check_sweep_bound
from eatraj.plans import add_plan_arguments, resolve_plan
from eatraj.trajectories import write_trajectories
from planner.rendezvous_scenario import RENDEZVOUS_SCVX, RendezvousScenario
from planner.scvx_settings import SCvxSettings
from report.figures import draw_keepout_and_sun, plot_scvx_history, save_error_figures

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
        check_sweep("lambda_obs", self.lambda_obs)
        if self.rollouts < 1:
            raise ValueError(f"rollouts must be >= 1, got {self.rollouts}")
        check_sweep_bound("lambda_obs", self.lambda_obs, MAX_LAMBDA_OBS)
        check_rollouts(self.rollouts)
        if self.seed < 0:
            raise ValueError(f"seed must be >= 0, got {self.seed}")


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``rendezvous`` scenario parser."""
    p = subparsers.add_parser(
        "rendezvous",
        help="spacecraft rendezvous: estimation-aware SCvx with a keep-out sphere, observer MC",
        description="Plan Clohessy-Wiltshire rendezvous trajectories from [7, 20, 10] m to the "
        "10 m keep-out sphere of the target with SCvx, one per observability weight "
        "lambda_obs, with the sensor-size envelope of an envelope file (default: Sun along -x), "
        "then evaluate each plan with a Luenberger-observer Monte Carlo.",
    )
    add_plan_arguments(p, "lambda_obs", "observability weights", handle)
    p.add_argument("--envelope", type=Path, default=None, help="envelope JSON file")


def handle(args: argparse.Namespace) -> int:
    """Resolve the config, plan and evaluate every ``lambda_obs``, write the run directory."""
    import logging

    from eatraj.config import to_dict
    from eatraj.outputs import RunWriter, package_version
    from envelope.envelope_file import file_sha256, load_envelope
    from planner.rendezvous import Rendezvous

    log = logging.getLogger("eatraj.plan.rendezvous")
    cfg = resolve_plan(RendezvousPlanConfig, args, ("lambda_obs", "envelope", "rollouts", "seed"))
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
        _monte_carlo_frame(plans, sc.dt).to_parquet(run.path("monte_carlo.parquet"), index=False)
        if cfg.figures:
            _figures(run, rz, plans)
    return 0


def _monte_carlo_frame(plans: list, dt: float) -> Any:
    """``run, t, err_mean, err_max, cov_trace`` per node."""
    import pandas as pd

    frames = []
    for i, plan in enumerate(plans):
        mc = plan.mc
        T1 = mc.err_mean.shape[0]
        frames.append(
            pd.DataFrame(
                {
                    "run": np.full(T1, i),
                    "t": np.arange(T1) * dt,
                    "err_mean": mc.err_mean,
                    "err_max": mc.err_max,
                    "cov_trace": mc.cov_trace,
                }
            )
        )
    return pd.concat(frames, ignore_index=True)


def _figures(run: Any, rz: Any, plans: list) -> None:
    """Trajectories in 3D, error and covariance over time, SCvx history (Figs. sat, satstat)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sc = rz.scenario
    colors = plt.cm.RdPu(np.linspace(0.35, 1.0, len(plans)))
    labels = [f"lambda_obs = {p.lambda_obs:g}" for p in plans]
    time = np.arange(plans[0].X.shape[0]) * sc.dt

    fig = plt.figure(figsize=(7, 6))
    ax = fig.add_subplot(projection="3d")
    draw_keepout_and_sun(ax, sc.keepout_radius, sc.sun_unit)
    for plan, c, lab in zip(plans, colors, labels, strict=True):
        P = plan.X[:, :3]
        ax.plot(P[:, 0], P[:, 1], P[:, 2], color=c, label=lab)
        ax.scatter(*P[-1], color=c, s=25)
    ax.scatter(*plans[0].X[0, :3], color="black", s=30, label="start")
    ax.scatter(0, 0, 0, color="green", s=30, label="target")
    ax.set(xlabel="x radial [m]", ylabel="y along-track [m]", zlabel="z cross-track [m]")
    ax.set_aspect("equal")
    ax.set_title("Rendezvous trajectories and the keep-out sphere")
    ax.legend(fontsize=7, loc="upper left")
    fig.savefig(run.path("trajectories.png"), dpi=120, bbox_inches="tight")
    plt.close(fig)

    save_error_figures(
        run.path("errors.png"),
        run.path("covariance.png"),
        time,
        [(lab, c, plan.mc) for plan, c, lab in zip(plans, colors, labels, strict=True)],
    )

    histories = [
        (lab, c, plan.scvx.history) for plan, c, lab in zip(plans, colors, labels, strict=True)
    ]
    plot_scvx_history(run.path("scvx_history.png"), histories, dpi=120)
