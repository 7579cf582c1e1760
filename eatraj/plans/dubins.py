"""``eatraj plan dubins``: estimation-aware Dubins-car trajectories (sec:case1, Figs. dubin, BTR).

Runs the LQ-tracking nominal, Algorithm 1 (alg:BTR) for each ``gamma`` (0, the nominal, always
included) and the observer Monte Carlo of each plan; writes ``summary.json``,
``trajectories.parquet`` (:mod:`planner.trajectories`: ``run, gamma, t, x0..x5, u0..u1``, ``t``
in seconds) and four figures into ``--out``.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass, field

from eatraj import package_version
from eatraj.config import to_dict
from eatraj.limits import MAX_GAMMA
from eatraj.plans import add_plan_command, check_plan, resolve_plan
from planner.dubins_scenario import DubinsScenario
from planner.trajectories import write_trajectories


@dataclass(frozen=True)
class DubinsPlanConfig:
    """Options of ``eatraj plan dubins`` (TOML keys; defaults are the embedded default).

    ``scenario`` is a TOML table with the fields of
    :class:`planner.dubins_scenario.DubinsScenario`, and ``[scenario.btr]`` one with those of
    :class:`planner.btr_settings.BTRSettings`.
    """

    gamma: list[float] = field(default_factory=lambda: [0.0, 5.0, 10.0, 15.0])
    rollouts: int = 10_000
    seed: int = 0
    figures: bool = True
    scenario: DubinsScenario = field(default_factory=DubinsScenario)

    def __post_init__(self) -> None:
        check_plan("gamma", self.gamma, MAX_GAMMA, self.rollouts, self.seed)


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``dubins`` scenario parser."""
    add_plan_command(
        subparsers,
        "dubins",
        handle,
        "Dubins car: nominal vs estimation-aware trajectories (BTR) and observer MC",
        "Plan the LQ-tracking nominal from (1, 1) to (0, 0) and estimation-aware deviations for "
        "each exploration bound gamma with the light source at (1, 0), then evaluate each plan "
        "with a Luenberger-observer Monte Carlo.",
        "gamma",
        "exploration bounds",
    )


def handle(args: argparse.Namespace) -> int:
    """Resolve the config, run the sweep, write the run directory."""
    import logging

    from render.outputs import RunWriter

    cfg = resolve_plan(DubinsPlanConfig, args)
    log = logging.getLogger("eatraj.plan.dubins")

    from planner.dubins_plan import sweep

    sc = cfg.scenario
    gammas = sorted(set([0.0, *cfg.gamma]))
    Xbar, Ubar, nominal_stats, runs, build_s = sweep(sc, gammas, cfg.rollouts, cfg.seed)
    summary = {
        "scenario": "dubins",
        "sensor": sc.sensor().params(),
        "epsilon": sc.btr.eps,
        "bound": {"form": sc.btr.form, "lipschitz": sc.btr.lipschitz},
        "gamma_units": "sum over nodes of ||x_t - xbar_t||_2 (state units)",
        "nominal": nominal_stats,
        "subproblem_build_seconds": build_s,
        "runs": [r.summary() for r in runs],
        "config": to_dict(cfg),
        "version": package_version(),
    }
    for entry in summary["runs"]:
        log.info(
            "gamma %g: D_lower %.4g, mean integrated error %.3g",
            entry["gamma"],
            entry["D_lower"],
            entry["mc"]["mean_integrated_error"],
        )
    with RunWriter(args.out) as run:
        run.write_json("summary.json", summary)
        write_trajectories(
            run.path("trajectories.parquet"),
            [(r.btr.X, r.btr.U) for r in runs],
            sc.dt,
            {"gamma": [r.btr.gamma for r in runs]},
        )
        if cfg.figures:
            from report.plans import dubins_figures

            dubins_figures(run, sc, runs)
    return 0
