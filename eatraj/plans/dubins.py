"""``eatraj plan dubins``: estimation-aware Dubins-car trajectories (sec:case1, Figs. dubin, BTR).

Runs the LQ-tracking nominal, Algorithm 1 (alg:BTR) for each ``gamma`` (0, the nominal, always
included) and the observer Monte Carlo of each plan; writes ``summary.json``,
``trajectories.parquet`` (:mod:`eatraj.trajectories`: ``run, gamma, t, x0..x5, u0..u1``, ``t``
in seconds) and four figures into ``--out``.
"""

from __future__ import annotations

import argparse
import dataclasses
from dataclasses import dataclass, field

import numpy as np

from eatraj.config import check_sweep
from eatraj.limits import MAX_GAMMA, check_rollouts, check_sweep_bound
from eatraj.plans import add_plan_arguments, resolve_plan
from eatraj.trajectories import write_trajectories
from report.figures import save_error_figures


@dataclass(frozen=True)
class DubinsPlanConfig:
    """Options of ``eatraj plan dubins`` (TOML keys; defaults are the embedded default)."""

    gamma: list[float] = field(default_factory=lambda: [0.0, 5.0, 10.0, 15.0])
    rollouts: int = 10_000
    seed: int = 0
    figures: bool = True
    T: int = 50
    dt: float = 0.2
    K: float = 5e-4
    r0: float = 1e-4
    light: list[float] = field(default_factory=lambda: [1.0, 0.0])
    epsilon: float = 0.4
    alpha: float = 0.2
    max_iter: int = 60
    lipschitz: str = "exact"
    lq_Q: list[list[float]] = field(
        default_factory=lambda: np.diag([1.0, 1.0, 0.1, 0.1, 0.1, 0.1]).tolist()
    )
    lq_R: list[list[float]] = field(default_factory=lambda: [[0.1, 0.0], [0.0, 0.1]])
    v_max: float = 1.0
    omega_max: float = 1.5
    u1_max: float = 1.0
    u2_max: float = 1.0

    def __post_init__(self) -> None:
        check_sweep("gamma", self.gamma)
        if self.rollouts < 1:
            raise ValueError(f"rollouts must be >= 1, got {self.rollouts}")
        check_sweep_bound("gamma", self.gamma, MAX_GAMMA)
        check_rollouts(self.rollouts)
        positive = {"dt": self.dt, "epsilon": self.epsilon, "alpha": self.alpha}
        positive |= {"v_max": self.v_max, "omega_max": self.omega_max}
        positive |= {"u1_max": self.u1_max, "u2_max": self.u2_max}
        for key, value in positive.items():
            if value <= 0:
                raise ValueError(f"{key} must be > 0, got {value}")
        if self.K < 0 or self.r0 < 0:
            raise ValueError(f"K and r0 must be >= 0, got K={self.K}, r0={self.r0}")
        if len(self.light) != 2:
            raise ValueError(f"light must be [x, y], got {self.light}")
        if self.lipschitz not in ("ball", "exact"):
            raise ValueError(f"lipschitz must be 'ball' or 'exact', got {self.lipschitz!r}")
        self.scenario()  # validates T, lq_Q (PSD) and lq_R (positive definite)

    def scenario(self):
        """The :class:`planner.dubins_scenario.DubinsScenario` of these options."""
        from planner.btr import BTRSettings
        from planner.dubins_scenario import DubinsScenario

        try:
            return DubinsScenario(
                T=self.T,
                dt=self.dt,
                light=tuple(self.light),
                K=self.K,
                r0=self.r0,
                v_max=self.v_max,
                omega_max=self.omega_max,
                u1_max=self.u1_max,
                u2_max=self.u2_max,
                Q=tuple(map(tuple, self.lq_Q)),
                R=tuple(map(tuple, self.lq_R)),
                btr=BTRSettings(
                    eps=self.epsilon,
                    alpha=self.alpha,
                    max_iter=self.max_iter,
                    lipschitz=self.lipschitz,
                ),
            )
        except ValueError as exc:
            msg = str(exc).replace("Q must", "lq_Q must").replace("and R ", "and lq_R ")
            msg = msg.replace("R must", "lq_R must")
            raise ValueError(msg) from exc


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``dubins`` scenario parser."""
    p = subparsers.add_parser(
        "dubins",
        help="Dubins car: nominal vs estimation-aware trajectories (BTR) and observer MC",
        description="Plan the LQ-tracking nominal from (1, 1) to (0, 0) and estimation-aware "
        "deviations for each exploration bound gamma with the light source at (1, 0), then "
        "evaluate each plan with a Luenberger-observer Monte Carlo.",
    )
    add_plan_arguments(p, "gamma", "exploration bounds", handle)


def handle(args: argparse.Namespace) -> int:
    """Resolve the config, run the sweep, write the run directory."""
    import logging

    from eatraj.config import to_dict
    from eatraj.outputs import RunWriter, package_version

    cfg = resolve_plan(DubinsPlanConfig, args, ("gamma", "rollouts", "seed"))
    log = logging.getLogger("eatraj.plan.dubins")

    from planner.dubins_scenario import sweep

    sc = cfg.scenario()
    gammas = sorted(set([0.0, *cfg.gamma]))
    Xbar, Ubar, nominal_stats, runs, build_s = sweep(sc, gammas, cfg.rollouts, cfg.seed)
    summary = {
        "scenario": "dubins",
        "sensor": sc.sensor().params(),
        "epsilon": cfg.epsilon,
        "bound": {"form": sc.btr.form, "lipschitz": sc.btr.lipschitz},
        "gamma_units": "sum over nodes of ||x_t - xbar_t||_2 (state units)",
        "nominal": nominal_stats,
        "subproblem_build_seconds": build_s,
        "runs": [_run_entry(r) for r in runs],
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
            _figures(run, sc, runs)
    return 0


def _run_entry(r) -> dict:
    res = r.btr
    solves = res.history[1:]
    return {
        "gamma": res.gamma,
        "D_lower": res.D_lower,
        "D_lower_history": res.D_lower_history,
        "iterations": len(solves),
        "accepted": sum(it.accepted for it in solves),
        "max_deviation": res.max_deviation,
        "total_deviation": res.total_deviation,
        "terminal_error": res.terminal_error,
        "converged": res.converged,
        "seconds": res.seconds,
        "solve_seconds": sum(it.solve_seconds for it in solves),
        "compile_seconds": sum(it.compile_seconds for it in solves),
        "history": [dataclasses.asdict(it) for it in res.history],
        "mc": r.mc.scalars(),
    }


def _figures(run, sc, runs) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sensor = sc.sensor()
    colors = plt.cm.RdPu(np.linspace(0.35, 1.0, len(runs)))
    colors[0] = (0, 0, 0, 1)
    labels = [
        f"gamma = {r.btr.gamma:g}" + (" (nominal)" if i == 0 else "") for i, r in enumerate(runs)
    ]
    time = np.arange(runs[0].btr.X.shape[0]) * sc.dt

    fig, ax = plt.subplots(figsize=(6, 5))
    lo, hi = sc.pos_limits
    g = np.linspace(lo, hi, 200)
    PX, PY = np.meshgrid(g, g)
    grid = np.zeros(PX.shape + (6,))
    grid[..., 0], grid[..., 1] = PX, PY
    field_ = ax.pcolormesh(PX, PY, sensor.size(grid), cmap="Greys", shading="auto")
    fig.colorbar(field_, ax=ax, label="Lambda(x) [m]")
    for r, c, lab in zip(runs, colors, labels, strict=True):
        ax.plot(r.btr.X[:, 0], r.btr.X[:, 1], color=c, label=lab)
    ax.plot(*sc.light, "o", color="red", label="light source")
    ax.plot(sc.x0[0], sc.x0[1], "ks")
    ax.plot(sc.goal[0], sc.goal[1], "o", color="green")
    ax.set(xlabel="px [m]", ylabel="py [m]", aspect="equal", title="Trajectories")
    ax.legend(fontsize=7)
    fig.savefig(run.path("trajectories.png"), dpi=120, bbox_inches="tight")
    plt.close(fig)

    save_error_figures(
        run.path("errors.png"),
        run.path("covariance.png"),
        time,
        [(lab, c, r.mc) for r, c, lab in zip(runs, colors, labels, strict=True)],
    )

    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 4))
    for r, c, lab in zip(runs, colors, labels, strict=True):
        acc = [it for it in r.btr.history if it.accepted]
        k = [it.iteration for it in acc]
        a1.plot(k, [it.deviation for it in acc], "o-", color=c, label=lab)
        a2.plot(k, [it.D_lower for it in acc], "o-", color=c, label=lab)
    a1.set(xlabel="iteration", ylabel="total deviation", title="BTR: deviation from nominal")
    a2.set(xlabel="iteration", ylabel="D_O^l", title="BTR: lower bound (accepted iterations)")
    a1.legend(fontsize=7)
    fig.savefig(run.path("btr_history.png"), dpi=120, bbox_inches="tight")
    plt.close(fig)
