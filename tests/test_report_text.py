"""The pipeline report's sentences print only the run's own figures, and one verdict wording.

The envelope section's text is rendered from two stage summaries whose numbers all differ: a
figure that appears in both renders does not come from the data (a hard-coded measurement), so
none may. The formulas in code spans (``K sqrt(log(2/alpha))``) are method, not figures, and are
left out of the comparison. The closed-loop section and the result section word the same
:func:`planner.evaluation.lower_level` level the same way (:data:`report.verdicts.VERDICTS`).
"""

from __future__ import annotations

import re

import numpy as np

from planner.evaluation import Z_95, compare_metric
from report import closed_loop
from report.pipeline import comparison_text, envelope_text, statistic_note
from report.verdicts import VERDICTS

NUMBER = re.compile(r"(?<![\w.])\d+(?:\.\d+)?(?:e[-+]?\d+)?%?")
"""A figure in running text (not a digit inside a name such as ``psi2`` or ``x0``)."""


def _figures(texts: list[str]) -> set[str]:
    """The numbers of ``texts`` outside backtick code spans."""
    return {m for t in texts for m in NUMBER.findall(re.sub(r"`[^`]*`", "", t))}


def _summaries(scale: float, estimator: str) -> tuple[dict, dict]:
    env = {
        "estimator": estimator,
        "coords": ["x0", "x1", "x2"],
        "dropped_coords": [],
        "coverage_train": 0.9871 * scale,
        "coverage_holdout": 0.9413 * scale,
        "sample_coverage_train": 0.9632 * scale,
        "sample_coverage_holdout": 0.9217 * scale,
        "min_eig_Q": 3.17e-4 * scale,
    }
    ms = {
        "samples": int(4711 * scale),
        "states": int(123 * scale),
        "acceptance": 0.8123 * scale,
    }
    return env, ms


def test_the_envelope_text_prints_only_figures_from_the_summaries() -> None:
    a = envelope_text(*_summaries(1.0, "quantile"))
    b = envelope_text(*_summaries(0.9, "quantile"))
    assert len(a) == 2 and a[1] == statistic_note("quantile")
    shared = _figures(a) & _figures(b)
    assert not shared, f"figures not taken from the run's data: {sorted(shared)}"
    assert {"4711", "123", "0.8123", "0.9413"} <= _figures(a)


def test_the_statistic_note_is_left_out_for_psi2_and_states_no_figures() -> None:
    assert statistic_note("psi2") is None
    assert len(envelope_text(*_summaries(1.0, "psi2"))) == 1
    assert _figures([statistic_note("max")]) == set()


def _loop_metrics(mean: float, se: float) -> dict:
    return {
        "rollouts": 50,
        "terminal_position_error_m": mean,
        "terminal_position_error_m_se": se,
        "mean_estimation_error": mean,
        "mean_estimation_error_se": se,
    }


def test_both_sections_word_a_level_with_the_one_verdicts_table() -> None:
    base, better = _loop_metrics(1.0, 0.1), _loop_metrics(0.8, 0.1)  # 1.41 SE: one_se
    comp = compare_metric(better, base, "mean_estimation_error")
    assert 1 < comp["ratio"] < Z_95
    per_source = {
        "mean_error": better["mean_estimation_error"],
        "mean_error_se": better["mean_estimation_error_se"],
        "rollouts": 50,
    }
    base_source = per_source | {"mean_error": 1.0}
    results = {
        "evaluate": {
            "plans": [
                {"lambda_obs": 0.0, "perception": base_source},
                {"lambda_obs": 1.0, "perception": per_source},
            ],
            "comparison": {"perception": [{"lambda_obs": 1.0, "baseline_lambda_obs": 0.0} | comp]},
        }
    }
    ev = {
        "plans": [
            {"lambda_obs": 0.0, "closed_loop": {"perception": base}},
            {"lambda_obs": 1.0, "closed_loop": {"perception": better}},
        ],
        "closed_loop_comparison": {
            "perception": [
                {
                    "lambda_obs": 1.0,
                    "baseline_lambda_obs": 0.0,
                    "terminal_position_error_m": comp,
                    "mean_estimation_error": comp,
                }
            ]
        },
    }
    words = VERDICTS["one_se"]
    assert f"{Z_95:.3g}" in words
    assert comparison_text(results, "perception").endswith(f": {words}.")
    (sentence,) = closed_loop.comparison_sentences(ev, "perception")
    assert sentence.count(f": {words}") == 2
    assert closed_loop.VERDICTS is VERDICTS


def test_plans_leaving_the_measured_elevations_are_named() -> None:
    """The plan stage's elevations (atan2 of z over the x-y distance) and the report's warning,
    which names only the plans outside the measure grid's elevations."""
    from eatraj.pipeline.plan import elevation_deg
    from report.pipeline import _elevation_warning

    P = np.array([[10.0, 0.0, 0.0], [0.0, 5.0, 5.0], [1.0, 0.0, -np.sqrt(3.0)]])
    assert np.allclose(elevation_deg(P), [0.0, 45.0, -60.0])
    rows = [
        {"lambda_obs": 0.0, "leaves_measured_elevations": False, "elevation_deg": [-5.0, 20.0]},
        {"lambda_obs": 2.0, "leaves_measured_elevations": True, "elevation_deg": [0.0, 63.4]},
    ]
    text = _elevation_warning({"per_lambda_obs": rows}, [-30.0, 30.0])
    assert text is not None and "lambda_obs = 2 leave the measured elevations -30 to 30 deg" in text
    assert "(elevations 0.0 to 63.4 deg)" in text and "lambda_obs = 0" not in text
    assert _elevation_warning({"per_lambda_obs": rows[:1]}, [-30.0, 30.0]) is None
