"""Figures of the planning commands ``eatraj plan dubins`` and ``eatraj plan rendezvous``.

Each function writes its PNG files through the command's run directory (``run.path(name)``);
matplotlib with the Agg backend, imported when a figure is drawn.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from report.document import RunDirectory
from report.figures import (
    draw_keepout_and_sun,
    plan_colors,
    plot_scvx_history,
    save_error_figures,
)


def _error_figures(
    run: RunDirectory, time: np.ndarray, labels: list[str], colors: Any, results: list[Any]
) -> None:
    """``errors.png`` and ``covariance.png``: the Monte Carlo statistics of every plan over
    ``time: [T+1]`` seconds (:func:`report.figures.save_error_figures`)."""
    curves = list(zip(labels, colors, results, strict=True))
    save_error_figures(run.path("errors.png"), run.path("covariance.png"), time, curves)


def dubins_figures(run: RunDirectory, sc: Any, runs: Sequence[Any]) -> None:
    """``trajectories.png`` (over the sensor field ``Lambda``), ``errors.png``,
    ``covariance.png`` and ``btr_history.png`` of the Dubins sweep (Figs. dubin, BTR).

    ``sc`` is the :class:`planner.dubins_scenario.DubinsScenario`, ``runs`` the
    :class:`planner.dubins_plan.SweepRun` of each ``gamma`` (the nominal first).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sensor = sc.sensor()
    colors = plan_colors(len(runs))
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

    _error_figures(run, time, labels, colors, [r.mc for r in runs])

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


def rendezvous_figures(run: RunDirectory, sc: Any, plans: Sequence[Any]) -> None:
    """``trajectories.png`` (3D, keep-out sphere and Sun), ``errors.png``, ``covariance.png``
    and ``scvx_history.png`` of the rendezvous sweep (Figs. sat, satstat).

    ``sc`` is the :class:`planner.rendezvous_scenario.RendezvousScenario`, ``plans`` the
    :class:`planner.rendezvous.RendezvousPlan` of each ``lambda_obs`` (with their ``mc``).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colors = plan_colors(len(plans))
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

    _error_figures(run, time, labels, colors, [plan.mc for plan in plans])

    histories = [
        (lab, c, plan.scvx.history) for plan, c, lab in zip(plans, colors, labels, strict=True)
    ]
    plot_scvx_history(run.path("scvx_history.png"), histories, dpi=120)
