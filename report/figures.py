"""Figures shared by the planning commands and the pipeline report (matplotlib, Agg)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np


def plan_colors(n: int) -> np.ndarray:
    """``[n, 4]`` RGBA colours of ``n`` plans in sweep order: the report's one colour scale
    (``RdPu`` from 0.35 to 1)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt.cm.RdPu(np.linspace(0.35, 1.0, n))


def save_error_figures(
    errors_png: Path,
    covariance_png: Path,
    time: np.ndarray,
    curves: Sequence[tuple[str, Any, Any]],
    title: str = "",
) -> None:
    """Estimation error (max solid, mean dashed) and covariance trace over time, one curve each.

    Parameters
    ----------
    errors_png, covariance_png
        Output paths of the two figures.
    time : ``[T+1]`` seconds.
    curves
        ``(label, colour, mc)`` per run, where ``mc`` has ``err_mean``, ``err_max`` and
        ``cov_trace`` of shape ``[T+1]`` (e.g. :class:`planner.observer.MonteCarloResult`).
    title
        Prefix of both figure titles.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    prefix = f"{title}: " if title else ""
    fig, ax = plt.subplots(figsize=(6, 4))
    for label, color, mc in curves:
        ax.plot(time, mc.err_max, color=color, label=label)
        ax.plot(time, mc.err_mean, "--", color=color)
    ax.set(
        xlabel="t [s]", ylabel="||e_t||", title=f"{prefix}estimation error (max solid, mean dashed)"
    )
    ax.legend(fontsize=7)
    fig.savefig(errors_png, dpi=120, bbox_inches="tight")
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(6, 4))
    for label, color, mc in curves:
        ax.plot(time, mc.cov_trace, color=color, label=label)
    ax.set(xlabel="t [s]", ylabel="trace Cov(e_t)", title=f"{prefix}covariance trace", yscale="log")
    ax.legend(fontsize=7)
    fig.savefig(covariance_png, dpi=120, bbox_inches="tight")
    plt.close(fig)


def draw_keepout_and_sun(ax: Any, radius: float, sun: np.ndarray) -> None:
    """Draw the keep-out sphere (``radius`` m, at the target) and the Sun direction on a 3D axis.

    ``sun: [3]`` is the unit vector from the target towards the Sun (Hill frame).
    """
    u, v = np.meshgrid(np.linspace(0, 2 * np.pi, 40), np.linspace(0, np.pi, 20))
    ax.plot_surface(
        radius * np.cos(u) * np.sin(v),
        radius * np.sin(u) * np.sin(v),
        radius * np.cos(v),
        color="tab:blue",
        alpha=0.15,
        linewidth=0,
    )
    tip = 1.8 * radius * np.asarray(sun)
    ax.quiver(0, 0, 0, *tip, color="orange", linewidth=2, arrow_length_ratio=0.15)
    ax.text(*(1.9 * radius * np.asarray(sun)), "Sun", color="darkorange")


SCVX_PANELS = (
    (("merit",), "merit (cost + penalties)", "symlog"),
    (("trust_region",), "trust region Delta (scaled input)", "log"),
    (("virtual_control",), "max |E v| (virtual control)", "log"),
    (("slack", "violation"), "keep-out: slack (solid), true violation (dotted) [m^2]", "log"),
)
"""The SCvx history panels: history keys, title, y scale."""


def plot_scvx_history(
    path: Path, runs: Sequence[tuple[str, Any, Sequence[dict[str, float]]]], dpi: int
) -> None:
    """SCvx histories (merit, trust region, virtual control, keep-out slack and violation) of
    several plans, one curve each.

    ``runs``: ``(label, colour, history)`` per plan, ``history`` the SCvx iteration records
    (``iteration`` and the keys of :data:`SCVX_PANELS`). Zeros are drawn at ``1e-16`` on the
    log axes.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(11, 7), constrained_layout=True)
    for ax, (keys, title, scale) in zip(axes.ravel(), SCVX_PANELS, strict=True):
        for label, color, history in runs:
            k = [e["iteration"] for e in history]
            for key, style in zip(keys, ("o-", "x:"), strict=False):
                values = [e[key] for e in history]
                if scale == "log":
                    values = [max(v, 1e-16) for v in values]
                ax.plot(k, values, style, color=color, markersize=2.5, label=label)
        ax.set(xlabel="iteration", title=title, yscale=scale)
    axes[0, 0].legend(fontsize=7)
    fig.suptitle("SCvx history")
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
