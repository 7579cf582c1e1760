"""The pipeline's report: headline numbers, figures, ``report.md`` and ``report.html``.

Reads what the earlier stages wrote under the run directory (``plan/trajectories.parquet``,
``plan/plans.json``, ``evaluate/series.parquet``, ``evaluate/measurements.parquet``, the
envelope stage's figure) and their stage summaries, and writes into the report stage's
directory. Figures: the trajectories with the Sun and the keep-out sphere, the envelope against
Sun angle and range (the envelope stage's figure), the perception errors against the predicted
set size along the plans, the estimation error and covariance over time for both evaluations,
and the SCvx histories. Matplotlib with the Agg backend.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from envelope.sun import sun_angle  # noqa: E402
from planner.evaluation import Z_95, lower_level  # noqa: E402
from planner.rendezvous_scenario import RendezvousScenario  # noqa: E402
from report import closed_loop as closed_loop_report  # noqa: E402
from report import safe_keepout  # noqa: E402
from report.document import Report, RunDirectory  # noqa: E402
from report.figures import draw_keepout_and_sun, plan_colors, plot_scvx_history  # noqa: E402
from report.format import fmt  # noqa: E402
from report.verdicts import VERDICTS  # noqa: E402

SOURCES = {"envelope": "(a) envelope output sets", "perception": "(b) perception in the loop"}


def headline(results: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """The key numbers (for summary.json and the report) from the stage summaries."""
    plans = results["plan"]["plans"]
    evals = results["evaluate"]["plans"]
    rows = []
    for p, e in zip(plans, evals, strict=True):
        rows.append(
            {
                "lambda_obs": p["lambda_obs"],
                "converged": p["converged"],
                "final_sun_angle_deg": p["final_sun_angle_deg"],
                "fuel": p["fuel"],
                "delta_v_mps": p["delta_v_mps"],
                "max_range_m": p["max_range_m"],
                "leaves_measured_ranges": p["leaves_measured_ranges"],
                "elevation_deg": p["elevation_deg"],
                "leaves_measured_elevations": p["leaves_measured_elevations"],
                "D_lower": p["D_lower"],
                "D_lower_surrogate": p["D_lower_surrogate"],
                "envelope_mean_error": e["envelope"]["mean_error"],
                "envelope_max_error": e["envelope"]["max_error"],
                "perception_mean_error": e["perception"]["mean_error"],
                "perception_mean_error_se": e["perception"]["mean_error_se"],
                "perception_max_error": e["perception"]["max_error"],
                "perception_acceptance": e["inside"]["acceptance"],
                "perception_inside_share": e["inside"]["inside_share"],
            }
        )
    env = results["envelope"]
    comparison = results["evaluate"]["comparison"]
    return {
        "per_lambda_obs": rows,
        "comparison": comparison,
        "largest_vs_smallest_lambda_obs": {
            source: max(entries, key=lambda c: c["lambda_obs"]) if entries else None
            for source, entries in comparison.items()
        },
        "inside": results["evaluate"]["inside"],
        "envelope": {
            k: env[k]
            for k in (
                "estimator",
                "coverage_train",
                "coverage_holdout",
                "sample_coverage_holdout",
            )
        },
        "measure": {
            k: results["measure"][k] for k in ("states", "range_m", "samples", "acceptance")
        },
    }


def comparison_text(results: dict[str, dict[str, Any]], source: str) -> str:
    """One plain sentence per ``lambda_obs > baseline`` comparison of the mean errors."""
    evals = {e["lambda_obs"]: e[source] for e in results["evaluate"]["plans"]}
    parts = []
    for c in results["evaluate"]["comparison"][source]:
        lam, base = c["lambda_obs"], c["baseline_lambda_obs"]
        a, b = evals[lam], evals[base]
        verdict = VERDICTS[lower_level(c)]
        parts.append(
            f"lambda_obs = {lam:g}: mean error {fmt(a['mean_error'], 4)} +- "
            f"{fmt(a['mean_error_se'], 2)} against {fmt(b['mean_error'], 4)} +- "
            f"{fmt(b['mean_error_se'], 2)} for lambda_obs = {base:g} ({a['rollouts']} roll-outs "
            f"each); difference {fmt(c['difference'], 3)}, standard error of the difference "
            f"{fmt(c['standard_error'], 2)} ({fmt(c['ratio'], 3)} SE): {verdict}."
        )
    return " ".join(parts)


def verdict_text(head: dict[str, Any]) -> str:
    """Whether the rendered sensor confirms the envelope's prediction for the largest
    ``lambda_obs`` against the smallest, in one plain sentence with the numbers."""
    pred = head["largest_vs_smallest_lambda_obs"]["envelope"]
    seen = head["largest_vs_smallest_lambda_obs"]["perception"]
    if pred is None or seen is None:
        return "Only one lambda_obs was planned: there is nothing to compare."
    lam, base = seen["lambda_obs"], seen["baseline_lambda_obs"]
    rows = {r["lambda_obs"]: r for r in head["per_lambda_obs"]}
    numbers = (
        f"with perception in the loop the mean estimation error is "
        f"{fmt(rows[lam]['perception_mean_error'], 4)} for lambda_obs = {lam:g} and "
        f"{fmt(rows[base]['perception_mean_error'], 4)} for lambda_obs = {base:g}, a "
        f"difference of {fmt(seen['difference'], 3)} against a standard error of "
        f"{fmt(seen['standard_error'], 2)}"
    )
    level, predicted = lower_level(seen), lower_level(pred)
    claim = {
        "significant": f"lambda_obs = {lam:g} beats lambda_obs = {base:g} with the rendered sensor "
        f"(significant at 95 %: by more than {Z_95:.3g} standard errors of the roll-outs)",
        "one_se": f"lambda_obs = {lam:g} is better than lambda_obs = {base:g} with the rendered "
        "sensor by more than one standard error of the roll-outs, but NOT significantly (less "
        f"than {Z_95:.3g})",
        "not_lower": f"lambda_obs = {lam:g} does NOT beat lambda_obs = {base:g} with the rendered "
        "sensor by more than the roll-outs' standard error",
    }[level]
    if level == predicted:
        agree = "so the rendered sensor confirms what the envelope predicts"
    else:
        agree = (
            "so the rendered sensor does NOT confirm what the envelope predicts (with the "
            f"envelope's sets: {VERDICTS[predicted]})"
        )
    return (
        f"{claim}: {numbers} ({fmt(seen['ratio'], 3)} SE); with the envelope's output sets "
        f"the difference is {fmt(pred['difference'], 3)} ({fmt(pred['ratio'], 3)} SE), "
        f"{agree}."
    )


def plot_trajectories(
    path: Path, frame: pd.DataFrame, scenario: RendezvousScenario, dpi: int
) -> None:
    """3D trajectories with the keep-out sphere and the Sun, the x-y view, and the Sun angle."""
    runs = list(frame.groupby("run", sort=True))
    colors = plan_colors(len(runs))
    d, s = scenario.keepout_radius, scenario.sun_unit
    fig = plt.figure(figsize=(15, 4.8), constrained_layout=True)
    ax3 = fig.add_subplot(1, 3, 1, projection="3d")
    draw_keepout_and_sun(ax3, d, s)
    ax2 = fig.add_subplot(1, 3, 2)
    ax2.add_patch(plt.Circle((0, 0), d, color="tab:blue", alpha=0.12, label="keep-out sphere"))
    ax2.annotate(
        "", xy=tuple(1.6 * d * s[:2]), xytext=(0, 0), arrowprops={"color": "orange", "width": 2}
    )
    ax2.text(*(1.7 * d * s[:2]), "Sun", color="darkorange")
    ax2.plot(*(1.9 * d * s[:2]), alpha=0.0)  # keep the arrow inside the axes
    axs = fig.add_subplot(1, 3, 3)
    for (_, group), color in zip(runs, colors, strict=True):
        P = group[["x0", "x1", "x2"]].to_numpy(float)
        label = f"lambda_obs = {group['lambda_obs'].iloc[0]:g}"
        ax3.plot(P[:, 0], P[:, 1], P[:, 2], color=color, label=label)
        ax3.scatter(*P[-1], color=color, s=20)
        ax2.plot(P[:, 0], P[:, 1], color=color, label=label)
        ax2.scatter(P[-1, 0], P[-1, 1], color=color, s=20)
        angle = np.degrees(sun_angle(P, s))
        axs.plot(group["t"], angle, color=color, label=label)
    P0 = runs[0][1][["x0", "x1", "x2"]].to_numpy(float)[0]
    ax3.scatter(*P0, color="black", s=25)
    ax3.set(xlabel="x radial (m)", ylabel="y along-track (m)", zlabel="z cross-track (m)")
    ax3.set_aspect("equal")
    ax3.set_title("trajectories, keep-out sphere, Sun")
    ax2.scatter(P0[0], P0[1], color="black", s=25, label="start")
    ax2.set(xlabel="x radial (m)", ylabel="y along-track (m)", title="seen from +z")
    ax2.set_aspect("equal")
    ax2.legend(fontsize=7)
    axs.set(xlabel="t (s)", ylabel="Sun angle (deg)", title="Sun angle along the plans")
    axs.legend(fontsize=7)
    fig.savefig(path, dpi=dpi)
    plt.close(fig)


def plot_errors(path: Path, series: pd.DataFrame, dpi: int) -> None:
    """Mean (solid) and max (dotted) estimation error and covariance trace over time, per
    evaluation."""
    fig, axes = plt.subplots(2, 2, figsize=(12, 7.5), constrained_layout=True, sharex=True)
    lambdas = sorted(series["lambda_obs"].unique())
    colors = dict(zip(lambdas, plan_colors(len(lambdas)), strict=True))
    for col, (source, title) in enumerate(SOURCES.items()):
        part = series[series["source"] == source]
        for lam, group in part.groupby("lambda_obs", sort=True):
            label = f"lambda_obs = {lam:g}"
            axes[0, col].plot(group["t"], group["err_mean"], color=colors[lam], label=label)
            axes[0, col].plot(group["t"], group["err_max"], ":", color=colors[lam])
            axes[1, col].plot(group["t"], group["cov_trace"], color=colors[lam], label=label)
        axes[0, col].set(ylabel="||xhat_t - x_t||", title=f"{title}: error (mean, max dotted)")
        axes[0, col].set_yscale("log")
        axes[1, col].set(
            xlabel="t (s)", ylabel="trace Cov(e_t)", title=f"{title}: covariance", yscale="log"
        )
        axes[0, col].legend(fontsize=7)
    fig.savefig(path, dpi=dpi)
    plt.close(fig)


def plot_measurements(path: Path, meas: pd.DataFrame, dpi: int) -> None:
    """Perception errors ``||z||`` against the predicted size ``Lambda(x)`` (left) and, per plan,
    the acceptance and error along time with ``Lambda`` (right)."""
    fig, (ax, ax_t) = plt.subplots(1, 2, figsize=(12, 4.6), constrained_layout=True)
    lambdas = sorted(meas["lambda_obs"].unique())
    colors = dict(zip(lambdas, plan_colors(len(lambdas)), strict=True))
    ok = meas[meas["ok"] & (meas["z_norm"] > 0)]
    for lam in lambdas:
        part = ok[ok["lambda_obs"] == lam]
        ax.scatter(part["Lambda"], part["z_norm"], s=3, alpha=0.25, color=colors[lam])
        by_t = meas[meas["lambda_obs"] == lam].groupby("t")
        z_mean = by_t.apply(lambda g: g.loc[g["ok"], "z_norm"].mean(), include_groups=False)
        ax_t.plot(z_mean.index, z_mean.to_numpy(), color=colors[lam], label=f"{lam:g}: mean ||z||")
        ax_t.plot(by_t["Lambda"].first(), "--", color=colors[lam], label=f"{lam:g}: Lambda(x)")
    values = np.concatenate([ok["z_norm"].to_numpy(), meas["Lambda"].to_numpy()])
    values = values[values > 0]
    lo, hi = (values.min() / 1.5, values.max() * 1.5) if values.size else (1e-3, 1.0)
    ax.plot([lo, hi], [lo, hi], "k-", linewidth=1, label="||z|| = Lambda(x)")
    ax.set(
        xlabel="predicted size Lambda(x) (m)",
        ylabel="measured error ||z|| (m)",
        title="perception in the loop: accepted measurements",
        xscale="log",
        yscale="log",
        xlim=(lo, hi),
        ylim=(lo, hi),
    )
    ax.legend(fontsize=7)
    ax_t.set(xlabel="t (s)", ylabel="m", title="error and envelope along the plans (lambda_obs)")
    ax_t.legend(fontsize=6, ncol=2)
    fig.savefig(path, dpi=dpi)
    plt.close(fig)


PLAN_COLUMNS = (
    ("lambda_obs", "lambda_obs"),
    ("converged", "converged"),
    ("final Sun angle (deg)", "final_sun_angle_deg"),
    ("fuel sum ||u_t|| (m/s^2)", "fuel"),
    ("delta-v (m/s)", "delta_v_mps"),
    ("max range (m)", "max_range_m"),
    ("D_lower", "D_lower"),
    ("surrogate Dhat", "D_lower_surrogate"),
    ("(a) mean err", "envelope_mean_error"),
    ("(a) max err", "envelope_max_error"),
    ("(b) mean err", "perception_mean_error"),
    ("(b) SE", "perception_mean_error_se"),
    ("(b) max err", "perception_max_error"),
    ("(b) accepted", "perception_acceptance"),
    ("(b) inside", "perception_inside_share"),
)
"""The per-plan table: header and :func:`headline` row key."""


def _outside_warning(head: dict[str, Any], flag: str, region: str, values: Any) -> str | None:
    """A warning naming the plans whose row has ``flag`` set (they leave the measured
    ``region``; ``values(row)`` is what they reach), or ``None``."""
    outside = [r for r in head["per_lambda_obs"] if r[flag]]
    if not outside:
        return None
    return (
        "Warning: the plans for lambda_obs = "
        + ", ".join(f"{r['lambda_obs']:g}" for r in outside)
        + f" leave the measured {region} ("
        + ", ".join(values(r) for r in outside)
        + "); there the envelope they were planned with is an extrapolation."
    )


def _range_warning(head: dict[str, Any], range_m: list[float]) -> str | None:
    """A warning naming the plans that leave the measured ranges, or ``None``."""
    lo, hi = range_m
    return _outside_warning(
        head,
        "leaves_measured_ranges",
        f"ranges {lo:g}-{hi:g} m",
        lambda r: f"max range {r['max_range_m']:.1f} m",
    )


def _elevation_warning(head: dict[str, Any], measured: list[float]) -> str | None:
    """A warning naming the plans that fly above or below the measured elevations (add
    elevations to ``[measure.grid]``), or ``None``."""
    lo, hi = measured
    return _outside_warning(
        head,
        "leaves_measured_elevations",
        f"elevations {lo:g} to {hi:g} deg",
        lambda r: f"elevations {r['elevation_deg'][0]:.1f} to {r['elevation_deg'][1]:.1f} deg",
    )


def _inside_text(inside: dict[str, Any]) -> str:
    return (
        f"Predicted error bound on the perception-in-the-loop measurements: "
        f"{inside['inside_share']:.4f} of the {inside['n_accepted']} accepted measurements "
        f"({inside['n_outside']} outside) have ||z|| <= Lambda(x); "
        f"{inside['n_measurements'] - inside['n_accepted']} of the "
        f"{inside['n_measurements']} were rejected by the PnP rule (acceptance "
        f"{inside['acceptance']:.4f}) and are missing measurements for the observer."
    )


def _promise_text(results: dict[str, Any]) -> str:
    """Per plan: the in-loop share inside with its 95 % Clopper-Pearson interval, against the
    calibrated envelope's promise ``1 - alpha`` (docs/envelope.md)."""
    from envelope.diagnostics import clopper_pearson

    parts = []
    for plan in results["evaluate"]["plans"]:
        inside = plan["inside"]
        n = inside["n_accepted"]
        if n:
            lo, hi = clopper_pearson(n - inside["n_outside"], n)
            parts.append(
                f"lambda_obs = {plan['lambda_obs']:g}: {inside['inside_share']:.4f} "
                f"[{lo:.4f}, {hi:.4f}]"
            )
    cal = results["envelope"].get("calibration")
    promise = (
        f"against the calibrated envelope's promise 1 - alpha = {1 - cal['alpha']:g} (made for "
        "states drawn like the measured grid; a plan's states are not such a draw)"
        if cal
        else "(the envelope is not calibrated: it makes no coverage promise)"
    )
    return (
        "Share of accepted in-loop measurements inside the predicted set, per plan, with its "
        f"95 % Clopper-Pearson interval: {'; '.join(parts)}; {promise}."
    )


def _setup_text(ev: dict[str, Any]) -> str:
    rollouts_a = ev["plans"][0]["envelope"]["rollouts"]
    rollouts_b = ev["plans"][0]["perception"]["rollouts"]
    return (
        f"(a): {rollouts_a} roll-outs per plan, measurements uniform in the ball of radius "
        f"Lambda(x_t); (b): {rollouts_b} roll-outs per plan, each node rendered from the "
        "true state with a fresh random attitude, background and camera noise, keypoints by "
        "the CNN, position by PnP; rejected estimates are missing measurements. "
        + closed_loop_report.setup_sentence(ev)
        + " D_lower is the stacked lower bound "
        "D_O^l with its outer max (0 when the bound is not positive); the surrogate is the "
        "value the planner maximizes."
    )


def _result_section(
    report: Report, run: RunDirectory, results: dict[str, Any], head: dict[str, Any], plot: Any
) -> None:
    """Verdict, comparisons, warnings, the per-plan table and the trajectories figure."""
    report.heading("Result")
    report.paragraph(f"Verdict: {verdict_text(head)}")
    report.paragraph(
        "Perception in the loop (b), the mean estimation error ||xhat_t - x_t|| over the "
        "nodes and roll-outs (state error, metres and m/s), each plan against the "
        f"smallest lambda_obs: {comparison_text(results, 'perception')}"
    )
    report.paragraph(
        "With measurements drawn from the envelope's output sets (a), the prediction the "
        f"planner optimizes: {comparison_text(results, 'envelope')}"
    )
    for warning in (
        _range_warning(head, results["measure"]["range_m"]),
        _elevation_warning(head, results["plan"]["measured_elevation_deg"]),
    ):
        if warning:
            report.paragraph(warning)
    report.paragraph(_inside_text(results["evaluate"]["inside"]))
    report.paragraph(_promise_text(results))
    rows = [
        [("yes" if r[k] else "NO") if k == "converged" else r[k] for _, k in PLAN_COLUMNS]
        for r in head["per_lambda_obs"]
    ]
    report.table([name for name, _ in PLAN_COLUMNS], rows)
    report.paragraph(_setup_text(results["evaluate"]))
    path = run.path("trajectories.png")
    plot(path)
    report.figure(path, "Planned trajectories with the keep-out sphere and the Sun")


def statistic_note(estimator: str) -> str | None:
    """Why the envelope's per-state statistic ``estimator`` is not the sub-Gaussian bound
    ``psi2`` (``None`` when it is): the method, without figures; the measurements behind the
    choice are in docs/envelope.md."""
    if estimator == "psi2":
        return None
    return (
        "The per-state statistic is not the sub-Gaussian bound `psi2` (`K sqrt(log(2/alpha))`, "
        "`K` the psi_2 norm of `||z||`): it holds its coverage but is looser than the per-state "
        "quantile as the LP's input, because PnP outliers dominate `E exp(||z||^2/K^2)`, also "
        "after calibration (measured in docs/envelope.md, 'The sub-Gaussian statistic psi2'; "
        "this run does not measure it)."
    )


def envelope_text(env: dict[str, Any], ms: dict[str, Any]) -> list[str]:
    """The envelope section's paragraphs from the envelope and measure stage summaries: the
    measurement job, the primary estimator's coverage and, for a statistic other than ``psi2``,
    :func:`statistic_note`."""
    job = (
        f"Measurement job: {ms['samples']} samples over {ms['states']} states (acceptance "
        f"{ms['acceptance']:.4f}). Envelope estimator '{env['estimator']}', "
        f"coordinates {env['coords']} (dropped: {env['dropped_coords']}): state coverage "
        f"train {fmt(env['coverage_train'], 4)}, held-out "
        f"{fmt(env['coverage_holdout'], 4)}; sample coverage train "
        f"{fmt(env['sample_coverage_train'], 4)}, held-out "
        f"{fmt(env['sample_coverage_holdout'], 4)}; min eig Q "
        f"{fmt(env['min_eig_Q'], 3)}."
    )
    note = statistic_note(env["estimator"])
    return [job] if note is None else [job, note]


def _envelope_section(
    report: Report, run: RunDirectory, out: Path, results: dict[str, Any], dpi: int
) -> None:
    """The measurement job and the envelope's coverage, its figure and the measurements'."""
    env = results["envelope"]
    report.heading("Learned envelope")
    for text in envelope_text(env, results["measure"]):
        report.paragraph(text)
    fit_png = out / env["figure"]
    if fit_png.is_file():
        path = run.path("envelope.png")
        shutil.copyfile(fit_png, path)
        report.figure(path, "Envelope against the Sun angle and the range (measure grid)")
    path = run.path("measurements.png")
    plot_measurements(path, pd.read_parquet(out / "evaluate" / "measurements.parquet"), dpi)
    report.figure(path, "Perception-in-the-loop errors against the predicted set size")


def _closed_loop_section(
    report: Report, run: RunDirectory, out: Path, ev: dict[str, Any], dpi: int
) -> None:
    report.heading("Closed loop over time")
    series = pd.read_parquet(out / "evaluate" / "series.parquet")
    path = run.path("errors.png")
    plot_errors(path, series, dpi)
    report.figure(path, "Estimation error and covariance trace over time, (a) and (b)")
    if ev.get("mode") == "closed_loop":
        closed_loop_report.write_section(report, run, out, ev, series, dpi)


def _scvx_section(report: Report, run: RunDirectory, plans: list[dict[str, Any]], dpi: int) -> None:
    report.heading("SCvx")
    path = run.path("scvx_history.png")
    colors = plan_colors(len(plans))
    histories = [
        (f"lambda_obs = {p['lambda_obs']:g}", c, p["history"])
        for p, c in zip(plans, colors, strict=True)
    ]
    plot_scvx_history(path, histories, dpi)
    report.figure(path, "SCvx histories per lambda_obs")
    keys = ("lambda_obs", "iterations", "reason", "seconds", "min_keepout_margin")
    report.table(
        ["lambda_obs", "iterations", "reason", "seconds", "min keep-out margin (m)"],
        [[p[k] for k in keys] for p in plans],
    )


def write_report(
    out: Path,
    run: RunDirectory,
    results: dict[str, dict[str, Any]],
    scenario: RendezvousScenario,
    dpi: int,
    stage_seconds: list[tuple[str, float]],
) -> dict[str, Any]:
    """Write ``report.md``, ``report.html`` and the figures into ``run``.

    ``out`` is the pipeline's run directory (the earlier stages' files are read from it),
    ``results`` the stage summaries by stage name, ``stage_seconds`` each stage's wall seconds
    when it last ran.
    """
    head = headline(results)
    frame = pd.read_parquet(out / "plan" / "trajectories.parquet")
    plans = json.loads((out / "plan" / "plans.json").read_text())
    report = Report("Estimation-aware rendezvous with the learned perception envelope")
    _result_section(
        report, run, results, head, lambda path: plot_trajectories(path, frame, scenario, dpi)
    )
    _envelope_section(report, run, out, results, dpi)
    _closed_loop_section(report, run, out, results["evaluate"], dpi)
    safe_keepout.write_section(report, results)
    _scvx_section(report, run, plans, dpi)
    report.heading("Stage times")
    report.paragraph("Wall seconds of each stage when it last ran (summary.json has this run's).")
    report.table(["stage", "seconds"], [[name, seconds] for name, seconds in stage_seconds])
    run.write_text("report.md", report.markdown())
    run.write_text("report.html", report.html())
    return {"headline": head, "files": ["report.md", "report.html"]}
