"""Per-state statistics and size estimators, and the guarantee of the ``bound`` estimator."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest
from scipy import stats

from envelope.statistics import EstimatorSettings, order_statistic_rank, state_statistics


def _frame(norms: dict[int, list[float]], rejected: dict[int, int] | None = None) -> pd.DataFrame:
    """A sample frame with errors along x0 of the given norms; ``rejected`` adds NaN rows."""
    rows = []
    for s, values in norms.items():
        for r in values:
            rows.append({"state_index": s, "z0": r, "z1": 0.0, "z2": 0.0, "z_norm": r, "ok": True})
        for _ in range((rejected or {}).get(s, 0)):
            nan = float("nan")
            rows.append(
                {"state_index": s, "z0": nan, "z1": nan, "z2": nan, "z_norm": nan, "ok": False}
            )
    frame = pd.DataFrame(rows)
    for k in range(6):
        frame[f"x{k}"] = frame["state_index"] * (k + 1.0)
    frame["range_m"] = 10.0
    frame["sun_angle_rad"] = 0.5
    return frame


def test_statistics_and_point_estimators() -> None:
    frame = _frame({7: [1.0, 2.0, 3.0, 4.0], 3: [0.5]}, rejected={7: 4})
    st = state_statistics(frame, ["paper", "subgaussian", "max", "quantile"])
    row = st.states.set_index("state_index").loc[7]
    assert (row.n_samples, row.n_accepted, row.rejection_rate) == (8, 4, 0.5)
    assert row.mean_norm == 2.5 and row.max_norm == 4.0
    assert row.L_paper == pytest.approx(math.sqrt(2.5 / math.sqrt(3)))
    assert row.L_subgaussian == pytest.approx(5.0 / math.sqrt(3))
    assert row.L_max == 4.0
    assert row.L_quantile == pytest.approx(np.quantile([1, 2, 3, 4], 0.95))
    assert row.q50 == pytest.approx(2.5)
    assert list(st.states["state_index"]) == [3, 7]
    np.testing.assert_array_equal(st.X()[0], 3.0 * np.arange(1, 7))
    assert st.sample_norm.size == 5 and set(st.sample_state) == {0, 1}
    with pytest.raises(ValueError, match="unknown estimator 'median'"):
        state_statistics(frame, ["median"])


def test_bound_holds_with_the_stated_probability() -> None:
    n, level, confidence = 120, 0.9, 0.9
    k = int(order_statistic_rank(np.array([n]), level, confidence)[0])
    exact = stats.binom.cdf(k - 1, n, level)  # P(r_(k) >= xi_level), distribution-free
    assert exact >= confidence and stats.binom.cdf(k - 2, n, level) < confidence
    rng = np.random.default_rng(0)
    trials = 4000
    r = np.sort(rng.exponential(size=(trials, n)), axis=1)
    xi = -math.log(1 - level)  # the level quantile of Exp(1)
    hit = np.mean(r[:, k - 1] >= xi)
    assert hit >= confidence - 0.015 and abs(hit - exact) < 0.02
    frame = _frame({0: list(rng.exponential(size=n))})
    st = state_statistics(
        frame, ["bound"], EstimatorSettings(bound_level=level, bound_confidence=confidence)
    )
    assert st.sizes("bound")[0] == np.sort(frame["z_norm"])[k - 1]


def test_bound_needs_enough_samples() -> None:
    assert EstimatorSettings().bound_min_samples == 59
    frame = _frame({0: list(np.linspace(0.1, 1.0, 59)), 1: list(np.linspace(0.1, 1.0, 58))})
    with pytest.raises(ValueError, match="at least 59 accepted samples per state.*state 1 has 58"):
        state_statistics(frame, ["bound"])
    with pytest.raises(ValueError, match="bound_level must lie in"):
        EstimatorSettings(bound_level=1.0)
