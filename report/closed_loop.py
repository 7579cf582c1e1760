"""The closed-loop part of the pipeline's report (``[evaluate] mode = "closed_loop"``).

Reads ``evaluate/series.parquet`` and ``evaluate/terminal.parquet`` and the evaluate stage's
summary, and adds to the report (:class:`report.document.Report`): the lambda_obs comparison of
the terminal position error and of the mean estimation error with their standard errors, in
plain sentences (and, when the estimation-aware plans do not arrive more precisely, what the
terminal error is made of), the gating result, a metrics table per plan and source, and the
figures: terminal dispersion (scatter with 95 % covariance ellipses), distance to the keep-out
sphere over time, estimation error and NEES over time. Called by
:func:`report.pipeline.write_report`.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
from matplotlib.patches import Ellipse  # noqa: E402
from scipy.stats import chi2  # noqa: E402

from planner.evaluation import Z_95, lower_level  # noqa: E402
from planner.kalman import gate_threshold  # noqa: E402
from report.figures import plan_colors  # noqa: E402
from report.format import fmt  # noqa: E402
from report.verdicts import VERDICTS  # noqa: E402

SOURCES = {"envelope": "(a) envelope sets", "perception": "(b) rendered sensor"}
ELLIPSE_LEVEL = 0.95


def _ellipse(ax: Any, P: np.ndarray, color: Any, style: str) -> None:
    """The ``ELLIPSE_LEVEL`` ellipse of the 2D sample ``P: [R, 2]`` (Gaussian approximation)."""
    if len(P) < 3:
        return
    w, V = np.linalg.eigh(np.cov(P.T))
    scale = math.sqrt(chi2.ppf(ELLIPSE_LEVEL, 2))
    width, height = 2 * scale * np.sqrt(np.maximum(w[::-1], 0.0))
    angle = math.degrees(math.atan2(V[1, -1], V[0, -1]))
    ax.add_patch(
        Ellipse(P.mean(axis=0), width, height, angle=angle, fill=False, color=color, ls=style)
    )


def plot_terminal(path: Path, terminal: pd.DataFrame, dpi: int) -> None:
    """Terminal deviation from the plan's end per plan: rendered-sensor roll-outs (dots) with
    their 95 % ellipse (solid) and the envelope roll-outs' ellipse (dashed); x-y and y-z."""
    lambdas = sorted(terminal["lambda_obs"].unique())
    colors = plan_colors(len(lambdas))
    fig, axes = plt.subplots(
        2, len(lambdas), figsize=(3.4 * len(lambdas), 6.4), constrained_layout=True, squeeze=False
    )
    for col, (lam, color) in enumerate(zip(lambdas, colors, strict=True)):
        for row, (a, b) in enumerate((("dx", "dy"), ("dy", "dz"))):
            ax = axes[row, col]
            for source, style in (("perception", "-"), ("envelope", "--")):
                part = terminal[(terminal["lambda_obs"] == lam) & (terminal["source"] == source)]
                P = part[[a, b]].to_numpy(float) * 100.0  # cm
                if source == "perception":
                    ax.scatter(P[:, 0], P[:, 1], s=6, color=color, alpha=0.7)
                _ellipse(ax, P, color if source == "perception" else "gray", style)
            ax.axhline(0, color="k", lw=0.5)
            ax.axvline(0, color="k", lw=0.5)
            ax.set(xlabel=f"{a} (cm)", ylabel=f"{b} (cm)")
            ax.set_aspect("equal", adjustable="datalim")
        axes[0, col].set_title(f"lambda_obs = {lam:g}")
    fig.suptitle(
        "terminal deviation x_T - xbar_T: (b) dots and 95% ellipse (solid), (a) ellipse (dashed)"
    )
    fig.savefig(path, dpi=dpi)
    plt.close(fig)


def plot_keepout(path: Path, series: pd.DataFrame, dpi: int) -> None:
    """``||p_t|| - d`` over time: mean over roll-outs (solid) and the minimum (dotted, including
    the between-node sub-steps), per source."""
    fig, axes = plt.subplots(1, 2, figsize=(12, 4), constrained_layout=True, sharey=True)
    lambdas = sorted(series["lambda_obs"].unique())
    colors = dict(zip(lambdas, plan_colors(len(lambdas)), strict=True))
    for ax, (source, title) in zip(axes, SOURCES.items(), strict=True):
        part = series[series["source"] == source]
        for lam, group in part.groupby("lambda_obs", sort=True):
            ax.plot(group["t"], group["keepout_distance_mean"], color=colors[lam])
            ax.plot(
                group["t"],
                group["keepout_distance_min"],
                ":",
                color=colors[lam],
                label=f"lambda_obs = {lam:g}",
            )
        ax.axhline(0, color="tab:red", lw=1)
        ax.set(xlabel="t (s)", ylabel="||p_t|| - d (m)", yscale="symlog", title=title)
        ax.set_yscale("symlog", linthresh=0.05)
        ax.legend(fontsize=7)
    fig.suptitle("distance to the keep-out sphere (mean solid, min over roll-outs dotted)")
    fig.savefig(path, dpi=dpi)
    plt.close(fig)


def plot_error_nees(path: Path, series: pd.DataFrame, bands: dict[str, list], dpi: int) -> None:
    """Mean estimation error and mean NEES over time per plan; solid (b), dashed (a); the NEES
    panel shows each source's 95 % band for its roll-out count."""
    fig, axes = plt.subplots(1, 2, figsize=(12, 4), constrained_layout=True)
    lambdas = sorted(series["lambda_obs"].unique())
    colors = dict(zip(lambdas, plan_colors(len(lambdas)), strict=True))
    for source, style in (("perception", "-"), ("envelope", "--")):
        part = series[series["source"] == source]
        for lam, group in part.groupby("lambda_obs", sort=True):
            label = f"{SOURCES[source]}, lambda_obs = {lam:g}"
            axes[0].plot(group["t"], group["err_mean"], style, color=colors[lam], label=label)
            axes[1].plot(group["t"], group["nees_mean"], style, color=colors[lam])
        band = bands.get(source)
        if band is not None:
            for v in band:
                axes[1].axhline(v, color="gray", ls=style, lw=0.8)
    axes[0].set(xlabel="t (s)", ylabel="mean ||xhat_t - x_t||", yscale="log")
    axes[0].set_title("estimation error")
    axes[0].legend(fontsize=6, ncol=2)
    axes[1].set(xlabel="t (s)", ylabel="mean NEES", yscale="log")
    axes[1].set_title("Kalman NEES (expected 6; gray: 95% bands)")
    fig.savefig(path, dpi=dpi)
    plt.close(fig)


def _pm(m: dict[str, Any], key: str, digits: int = 3) -> str:
    return f"{fmt(m[key], digits)} +- {fmt(m[key + '_se'], 2)}"


def comparison_sentences(ev: dict[str, Any], source: str) -> list[str]:
    """Plain sentences: each ``lambda_obs`` against the smallest, terminal position error and
    mean estimation error (difference, its standard error, the ratio)."""
    per = {p["lambda_obs"]: p["closed_loop"][source] for p in ev["plans"]}
    out = []
    for c in ev["closed_loop_comparison"][source]:
        lam, base = c["lambda_obs"], c["baseline_lambda_obs"]
        a, b = per[lam], per[base]
        parts = []
        for key, what in (
            ("terminal_position_error_m", "terminal position error (m)"),
            ("mean_estimation_error", "mean estimation error"),
        ):
            d = c[key]
            verdict = VERDICTS[lower_level(d)]
            parts.append(
                f"{what} {_pm(a, key)} against {_pm(b, key)}, difference "
                f"{fmt(d['difference'], 3)} +- {fmt(d['standard_error'], 2)} "
                f"({fmt(d['ratio'], 3)} SE): {verdict}"
            )
        out.append(
            f"lambda_obs = {lam:g} vs {base:g} ({a['rollouts']} roll-outs each): "
            + "; ".join(parts)
        )
    return out


def precision_note(ev: dict[str, Any]) -> str:
    """Whether the largest ``lambda_obs`` arrives more precisely with the rendered sensor; if
    not, what the terminal error is made of (the estimation error at the last node)."""
    comps = ev["closed_loop_comparison"]["perception"]
    if not comps:
        return "Only one lambda_obs was planned: there is nothing to compare."
    c = max(comps, key=lambda c: c["lambda_obs"])
    lam, base = c["lambda_obs"], c["baseline_lambda_obs"]
    per = {p["lambda_obs"]: p["closed_loop"]["perception"] for p in ev["plans"]}
    d = c["terminal_position_error_m"]
    terms = ", ".join(
        f"lambda_obs = {v:g}: terminal error {fmt(per[v]['terminal_position_error_m'], 3)} m, "
        f"position estimation error at the last node "
        f"{fmt(per[v]['terminal_estimation_error_m'], 3)} m"
        for v in (base, lam)
    )
    level = lower_level(d)
    if level != "not_lower":
        how = (
            "significant at 95 %"
            if level == "significant"
            else f"more than one standard error but NOT significant at 95 %, which needs {Z_95:.3g}"
        )
        return (
            f"With the rendered sensor in the loop the lambda_obs = {lam:g} plan arrives more "
            f"precisely than lambda_obs = {base:g} by {fmt(d['difference'], 3)} m "
            f"({fmt(d['ratio'], 3)} SE: {how}) ({terms})."
        )
    return (
        f"With the rendered sensor in the loop the lambda_obs = {lam:g} plan does NOT arrive more "
        f"precisely than lambda_obs = {base:g}: difference {fmt(d['difference'], 3)} m +- "
        f"{fmt(d['standard_error'], 2)} ({fmt(d['ratio'], 3)} SE). The controller acts on the "
        f"estimate, so the terminal error follows the estimation error near the end ({terms})."
    )


def gating_sentence(ev: dict[str, Any]) -> str:
    """Max estimation error with and without the gate on the same roll-outs, per plan."""
    if ev.get("gate_probability") is None or ev.get("estimator") != "kalman":
        return "No innovation gate (the estimator is not the gated Kalman filter)."
    parts = []
    for p in ev["plans"]:
        m = p["closed_loop"]["perception"]
        parts.append(
            f"lambda_obs = {p['lambda_obs']:g}: {fmt(m['max_estimation_error'], 3)} gated vs "
            f"{fmt(m['ungated_max_estimation_error'], 3)} ungated ({m['gated']} of "
            f"{m['measurements']} measurements gated, {m['missing']} rejected by PnP; at the "
            f"gated nodes {fmt(m.get('error_at_gated_max'), 3)} vs "
            f"{fmt(m.get('ungated_error_at_gated_max'), 3)}; the gate moved the estimate by at "
            f"most {fmt(m.get('gating_effect_max'), 3)}; largest accepted d^2 "
            f"{fmt(m['max_used_d2'], 4)})"
        )
    threshold = gate_threshold(ev["gate_probability"])
    return (
        f"Innovation gate (chi-square 3 dof, probability {ev['gate_probability']:g}, d^2 <= "
        f"{threshold:.4g}), rendered sensor, the same roll-outs and measurements (the ungated "
        "filter runs alongside and does not steer), max estimation error: " + "; ".join(parts) + "."
    )


TABLE_COLUMNS = [
    "lambda_obs",
    "source",
    "terminal pos err (m)",
    "terminal vel err (m/s)",
    "min dist (m)",
    "keep-out violations",
    "max depth (m)",
    "delta-v used / planned (m/s)",
    "mean est err",
    "max est err",
    "max est err ungated",
    "NEES mean [95% band]",
    "inside share",
    "gated",
    "missing",
]


def metrics_rows(ev: dict[str, Any]) -> list[list[Any]]:
    """One table row per plan and source (:data:`TABLE_COLUMNS`)."""
    rows = []
    for p in ev["plans"]:
        for source, label in SOURCES.items():
            m = p["closed_loop"][source]
            band = m.get("nees_band_95")
            nees = (
                f"{fmt(m['nees_mean'], 3)} [{fmt(band[0], 3)}, {fmt(band[1], 3)}]"
                if band
                else "n/a"
            )
            rows.append(
                [
                    p["lambda_obs"],
                    label,
                    _pm(m, "terminal_position_error_m"),
                    _pm(m, "terminal_velocity_error_mps"),
                    fmt(m["min_distance_min_m"], 4),
                    f"{m['keepout_violations']} / {m['rollouts']}",
                    fmt(m["keepout_depth_max_m"], 3),
                    f"{fmt(m['delta_v_mps'], 4)} / {fmt(m['planned_delta_v_mps'], 4)}",
                    _pm(m, "mean_estimation_error"),
                    fmt(m["max_estimation_error"], 3),
                    fmt(m.get("ungated_max_estimation_error"), 3),
                    nees,
                    fmt(m["inside_share"], 4),
                    m["gated"],
                    m["missing"],
                ]
            )
    return rows


def setup_sentence(ev: dict[str, Any]) -> str:
    """How the truth and the estimator ran, for the report's evaluation paragraph."""
    if ev.get("mode") == "closed_loop":
        return (
            "Closed loop: the truth is flown by the LQR on the estimate with disturbances "
            f"(estimator '{ev['estimator']}'); see the closed-loop section."
        )
    return "The truth follows the plan, the observer starts at x_0."


def write_section(
    report: Any, run: Any, out: Path, ev: dict[str, Any], series: pd.DataFrame, dpi: int
) -> None:
    """Append the closed-loop section to ``report``; figures go to ``run.path(...)``.
    ``series`` is ``evaluate/series.parquet`` (the caller has read it)."""
    terminal = pd.read_parquet(out / "evaluate" / "terminal.parquet")
    report.heading("Closed-loop guidance")
    report.paragraph(
        f"Each plan is flown in closed loop: truth on the CW model with process noise, thruster "
        f"magnitude and pointing errors and an initial estimate error drawn from P0; estimator "
        f"'{ev['estimator']}' on the measurements taken at the true state; the tracking LQR "
        "u_t = ubar_t - K_t (xhat_t - xbar_t) on the estimate (docs/closed-loop.md). Keep-out is "
        "checked between the nodes on exact ZOH sub-steps."
    )
    report.paragraph(precision_note(ev))
    for source, label in SOURCES.items():
        report.paragraph(f"{label}: " + " ".join(s + "." for s in comparison_sentences(ev, source)))
    report.paragraph(gating_sentence(ev))
    report.table(TABLE_COLUMNS, metrics_rows(ev))
    path = run.path("terminal_dispersion.png")
    plot_terminal(path, terminal, dpi)
    report.figure(path, "Terminal dispersion per plan with 95% covariance ellipses")
    path = run.path("keepout_distance.png")
    plot_keepout(path, series, dpi)
    report.figure(path, "Distance to the keep-out sphere over time")
    bands = {
        s: ev["plans"][0]["closed_loop"][s].get("nees_band_95") for s in SOURCES if ev["plans"]
    }
    path = run.path("error_nees.png")
    plot_error_nees(path, series, bands, dpi)
    report.figure(path, "Estimation error and NEES over time")
