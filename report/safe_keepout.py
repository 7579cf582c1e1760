"""The safe keep-out part of the pipeline's report: the trade per lambda_obs.

With a chance margin (the plan stage's ``keepout_delta``, docs/rendezvous.md "Safe keep-out")
each plan holds ``||pbar_t|| >= d + m_t``, ``m_t`` = dispersion part + bias part of the rendered
sensor's error model. The section tabulates per plan the planned final range, the margin at the
last node (both parts), the planned delta-v and, per measurement source of the closed loop, the
terminal position error and the share of roll-outs that entered the sphere with its 95 %
Clopper-Pearson interval; and says in numbers whether the estimation-aware plans needed smaller
margins and whether each share is consistent with ``delta``. Called by
:func:`report.pipeline.write_report`.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from envelope.diagnostics import clopper_pearson
from report.closed_loop import SOURCES

COLUMNS = [
    "lambda_obs",
    "source",
    "final range (m)",
    "margin at T: dispersion + bias (m)",
    "planned delta-v (m/s)",
    "terminal pos err (m)",
    "violations",
    "share [95% CP]",
]


def share_interval(violations: int, rollouts: int) -> tuple[float, float, float]:
    """The share ``violations / rollouts`` and its exact 95 % Clopper-Pearson interval
    (:func:`envelope.diagnostics.clopper_pearson`)."""
    return violations / rollouts, *clopper_pearson(violations, rollouts)


def trade_rows(plans: list[dict[str, Any]], ev: dict[str, Any]) -> list[list[Any]]:
    """One row per plan and source (:data:`COLUMNS`); ``plans`` the plan stage's entries."""
    rows = []
    for p, e in zip(plans, ev["plans"], strict=True):
        margin = (
            f"{p['chance_margin_final']:.4f}: {p['margin_dispersion_final']:.4f} + "
            f"{p['margin_bias_final']:.4f}"
        )
        for source, label in SOURCES.items():
            m = e["closed_loop"][source]
            share, lo, hi = share_interval(m["keepout_violations"], m["rollouts"])
            rows.append(
                [
                    p["lambda_obs"],
                    label,
                    f"{np.linalg.norm(p['final_position']):.4f}",
                    margin,
                    f"{p['delta_v_mps']:.3f}",
                    f"{m['terminal_position_error_m']:.4f} +- "
                    f"{m['terminal_position_error_m_se']:.4f}",
                    f"{m['keepout_violations']} / {m['rollouts']}",
                    f"{share:.3f} [{lo:.4f}, {hi:.4f}]",
                ]
            )
    return rows


def margin_sentence(plans: list[dict[str, Any]]) -> str:
    """Whether the plans with a larger ``lambda_obs`` needed smaller margins, in numbers."""
    base = min(plans, key=lambda p: p["lambda_obs"])
    parts = [
        f"{p['lambda_obs']:g}: {p['chance_margin_final']:.4f} m "
        f"({p['chance_margin_final'] / base['chance_margin_final'] - 1:+.1%})"
        for p in plans
        if p is not base
    ]
    smaller = all(
        p["chance_margin_final"] < base["chance_margin_final"] for p in plans if p is not base
    )
    verdict = "need smaller margins" if smaller else "do not all need smaller margins"
    return (
        f"Margin at the last node: lambda_obs = {base['lambda_obs']:g}: "
        f"{base['chance_margin_final']:.4f} m; " + "; ".join(parts) + f". The estimation-aware "
        f"plans {verdict} than lambda_obs = {base['lambda_obs']:g}."
    )


def delta_sentence(plans: list[dict[str, Any]], ev: dict[str, Any], delta: float) -> str:
    """Per source, the plans whose share is above ``delta`` beyond its interval (none: held)."""
    parts = []
    for source, label in SOURCES.items():
        metrics = [(p, e["closed_loop"][source]) for p, e in zip(plans, ev["plans"], strict=True)]
        above = [
            f"{p['lambda_obs']:g}"
            for p, m in metrics
            if share_interval(m["keepout_violations"], m["rollouts"])[1] > delta
        ]
        held = (
            "every plan's interval reaches delta or below"
            if not above
            else ("above delta beyond its interval for lambda_obs = " + ", ".join(above))
        )
        parts.append(f"{label}: {held}")
    return f"Violation share against delta = {delta:g}: " + "; ".join(parts) + "."


def write_section(report: Any, results: dict[str, dict[str, Any]]) -> None:
    """Append the section when the plans carry a chance margin (``results`` by stage name)."""
    plan, ev = results["plan"], results["evaluate"]
    delta = plan.get("keepout_delta")
    if delta is None or ev.get("mode") != "closed_loop":
        return
    err = plan["sensor_error"]
    report.heading("Safe keep-out")
    report.paragraph(
        f"Every plan holds ||p_t|| >= d + m_t, the chance margin for P(enter the sphere) <= "
        f'delta = {delta:g} in the closed loop (docs/rendezvous.md "Safe keep-out"): a '
        "dispersion part (Boole over the nodes) and a bias part, with the rendered sensor's "
        f"error model calibrated on the measure stage's samples: radial bias bound c_b = "
        f"{err['bias']:.4f} Lambda, radial variance {err['radial_var']:.4f} Lambda^2, lateral "
        f"{err['lateral_var']:.5f} Lambda^2 (the envelope's ball model: 0, 0.2, 0.2)."
    )
    report.paragraph(margin_sentence(plan["plans"]))
    report.paragraph(delta_sentence(plan["plans"], ev, delta))
    report.table(COLUMNS, trade_rows(plan["plans"], ev))
