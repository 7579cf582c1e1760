"""Figure of an envelope against the data, in the spirit of Fig. sun (fig:sunb).

Left: size against the Sun angle; for each range group the binned maximum of the estimated
sizes (solid) and of the envelope at the same states (dashed), with the states as dots.
Right: the same against the range. Matplotlib with the Agg backend.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

MAX_GROUPS = 6


def range_groups(range_m: np.ndarray) -> tuple[np.ndarray, list[str]]:
    """Group label ``[M]`` per state and the group names: the distinct ranges when there are at
    most ``MAX_GROUPS`` of them, else quantile bins."""
    levels = np.unique(np.round(range_m, 6))
    if levels.size <= MAX_GROUPS:
        labels = np.searchsorted(levels, np.round(range_m, 6))
        return labels, [f"{v:g} m" for v in levels]
    edges = np.quantile(range_m, np.linspace(0, 1, 5))
    labels = np.clip(np.searchsorted(edges, range_m, side="right") - 1, 0, 3)
    return labels, [f"{edges[k]:.3g}-{edges[k + 1]:.3g} m" for k in range(4)]


def _binned_max(x: np.ndarray, y: np.ndarray, edges: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    idx = np.clip(np.searchsorted(edges, x, side="right") - 1, 0, edges.size - 2)
    centers, values = [], []
    for k in range(edges.size - 1):
        sel = idx == k
        if sel.any():
            centers.append(0.5 * (edges[k] + edges[k + 1]))
            values.append(y[sel].max())
    return np.array(centers), np.array(values)


def plot_envelope(
    path: Path,
    sun_angle_rad: np.ndarray,
    range_m: np.ndarray,
    L: np.ndarray,
    Lam: np.ndarray,
    title: str,
) -> Path:
    """Write the figure to ``path`` (PNG). All arrays ``[M]``: per-state Sun angle, range,
    estimated size ``L`` and envelope ``Lambda(x)``."""
    labels, names = range_groups(range_m)
    deg = np.degrees(sun_angle_rad)
    fig, (ax_sun, ax_range) = plt.subplots(1, 2, figsize=(11, 4.2), constrained_layout=True)
    colors = plt.get_cmap("viridis")(np.linspace(0.05, 0.9, len(names)))
    sun_edges = np.linspace(0.0, 180.0, 19)
    for k, name in enumerate(names):
        sel = labels == k
        ax_sun.scatter(deg[sel], L[sel], s=5, color=colors[k], alpha=0.35)
        c, v = _binned_max(deg[sel], L[sel], sun_edges)
        ax_sun.plot(c, v, "-", color=colors[k], label=f"{name}: data max")
        c, v = _binned_max(deg[sel], Lam[sel], sun_edges)
        ax_sun.plot(c, v, "--", color=colors[k], label=f"{name}: envelope")
    ax_sun.set(xlabel="Sun angle (deg)", ylabel="size (m)", title=f"{title}: against Sun angle")
    ax_sun.legend(fontsize=7, ncol=2)
    range_edges = np.linspace(range_m.min(), range_m.max() + 1e-9, 13)
    ax_range.scatter(range_m, L, s=5, color="tab:blue", alpha=0.3, label="estimated size")
    ax_range.scatter(range_m, Lam, s=5, color="tab:red", alpha=0.3, label="envelope at state")
    c, v = _binned_max(range_m, L, range_edges)
    ax_range.plot(c, v, "-", color="tab:blue", label="data max")
    c, v = _binned_max(range_m, Lam, range_edges)
    ax_range.plot(c, v, "--", color="tab:red", label="envelope max")
    ax_range.set(xlabel="range (m)", ylabel="size (m)", title=f"{title}: against range")
    ax_range.legend(fontsize=7)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)
