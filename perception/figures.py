"""Figures of the perception commands: the training history and the held-out errors (Agg)."""

from __future__ import annotations

from pathlib import Path
from typing import Any


def training_figure(history: list[dict], path: Path) -> None:
    """Training loss and held-out keypoint error (median, 90th percentile) per epoch."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    epochs = [h["epoch"] for h in history]
    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(9, 3.5))
    ax0.plot(epochs, [h["train_loss"] for h in history], marker="o")
    ax0.set(xlabel="epoch", ylabel="training loss", yscale="log")
    ax1.plot(epochs, [h["holdout_median_px"] for h in history], marker="o", label="median")
    ax1.plot(epochs, [h["holdout_p90_px"] for h in history], marker="s", label="90th pct")
    ax1.set(xlabel="epoch", ylabel="held-out keypoint error (px)", yscale="log")
    ax1.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def errors_figure(rows: Any, lit_dark_deg: tuple[float, float], path: Path) -> None:
    """Relative position error against range (coloured by Sun angle) and, per Sun-angle bin,
    the PnP acceptance and the median relative error; dashed lines at the well-lit and poorly
    lit thresholds ``lit_dark_deg`` (degrees). ``rows``: the measurement rows."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    ok = rows["ok"].to_numpy(bool)
    rel = rows["z_norm"].to_numpy(float) / rows["range_m"].to_numpy(float)
    sun = np.degrees(rows["sun_angle_rad"].to_numpy(float))
    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(10, 4))
    sc = ax0.scatter(
        rows["range_m"][ok], 100 * rel[ok], c=sun[ok], s=6, cmap="viridis", vmin=0, vmax=180
    )
    ax0.set(xlabel="range (m)", ylabel="||z|| / range (%)", yscale="log", title="accepted")
    fig.colorbar(sc, ax=ax0, label="Sun angle (deg)")
    bins = np.linspace(0, 180, 10)
    idx = np.clip(np.digitize(sun, bins) - 1, 0, len(bins) - 2)
    centres = 0.5 * (bins[1:] + bins[:-1])
    acc = [ok[idx == i].mean() if (idx == i).any() else np.nan for i in range(len(centres))]
    med = [
        np.median(rel[ok & (idx == i)]) if (ok & (idx == i)).any() else np.nan
        for i in range(len(centres))
    ]
    ax1.plot(centres, acc, marker="o", label="acceptance")
    ax1.set(xlabel="Sun angle (deg)", ylabel="PnP acceptance", ylim=(0, 1.05))
    ax2 = ax1.twinx()
    ax2.plot(centres, 100 * np.asarray(med), marker="s", color="C1", label="median ||z||/range")
    ax2.set(ylabel="median ||z|| / range (%)")
    for x in lit_dark_deg:
        ax1.axvline(x, color="gray", lw=0.8, ls="--")
    fig.legend(loc="upper center", ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
