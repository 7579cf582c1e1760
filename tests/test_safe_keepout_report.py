"""The report's Safe keep-out section (report.safe_keepout): rows, intervals, verdicts."""

from __future__ import annotations

import pytest

from report.document import Report
from report.safe_keepout import delta_sentence, margin_sentence, share_interval, write_section


def _results(margins: list[float], violations: list[int], delta: float | None = 0.01) -> dict:
    plans = [
        {
            "lambda_obs": float(k),
            "final_position": [0.0, 10.0 + m, 0.0],
            "chance_margin_final": m,
            "margin_dispersion_final": 0.6 * m,
            "margin_bias_final": 0.4 * m,
            "delta_v_mps": 0.6 + 0.1 * k,
        }
        for k, m in enumerate(margins)
    ]
    metrics = {
        "rollouts": 50,
        "terminal_position_error_m": 0.08,
        "terminal_position_error_m_se": 0.005,
    }
    ev = {
        "mode": "closed_loop",
        "plans": [
            {
                "closed_loop": {
                    "perception": metrics | {"keepout_violations": v},
                    "envelope": metrics | {"keepout_violations": 0},
                }
            }
            for v in violations
        ],
    }
    err = {"bias": 0.2, "radial_var": 0.26, "lateral_var": 0.001}
    return {"plan": {"plans": plans, "keepout_delta": delta, "sensor_error": err}, "evaluate": ev}


def test_share_interval_is_clopper_pearson() -> None:
    share, lo, hi = share_interval(0, 50)
    assert share == 0 and lo == 0 and hi == pytest.approx(1 - 0.025 ** (1 / 50))
    share, lo, hi = share_interval(4, 50)
    assert share == 0.08 and lo == pytest.approx(0.0222, abs=1e-4) and hi > 0.19


def test_verdicts_say_what_the_numbers_show() -> None:
    smaller = _results([0.31, 0.29, 0.28], [0, 1, 0])
    text = margin_sentence(smaller["plan"]["plans"])
    assert "plans need smaller margins" in text and "do not" not in text and "-6.5%" in text
    larger = _results([0.29, 0.31], [0, 0])
    assert "do not all need smaller margins" in margin_sentence(larger["plan"]["plans"])
    held = delta_sentence(smaller["plan"]["plans"], smaller["evaluate"], 0.01)
    assert "above delta" not in held
    broken = _results([0.3, 0.3], [0, 4])
    text = delta_sentence(broken["plan"]["plans"], broken["evaluate"], 0.01)
    assert "above delta beyond its interval for lambda_obs = 1" in text


def test_section_appears_only_with_a_margin() -> None:
    report = Report("t")
    write_section(report, _results([0.3, 0.28], [0, 0]))
    md = report.markdown()
    assert "Safe keep-out" in md and "0.3000: 0.1800 + 0.1200" in md and "0 / 50" in md
    off = Report("t")
    write_section(off, _results([0.3], [0], delta=None))
    assert "Safe keep-out" not in off.markdown()
