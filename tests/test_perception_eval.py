"""The evaluation's state-bootstrap intervals (perception/evaluate.py)."""

from __future__ import annotations

import numpy as np
import pytest

from perception.evaluate import bootstrap_mean, bootstrap_median


def _clustered(n_states: int, per_state: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Values with a per-state offset (states differ) plus per-sample noise."""
    rng = np.random.default_rng(seed)
    offset = rng.normal(0.0, 1.0, n_states)
    states = np.repeat(np.arange(n_states), per_state)
    return offset[states] + rng.normal(0.0, 0.3, states.size), states


def test_median_interval_covers_the_population_median() -> None:
    # 200 repetitions of a 60-state set: the population median of offset + noise is 0.
    hits = 0
    for rep in range(200):
        values, states = _clustered(60, 8, rep)
        lo, hi = bootstrap_median(values, states, n_boot=400, seed=rep)
        hits += lo <= 0.0 <= hi
    assert 0.88 <= hits / 200 <= 0.99


def test_cluster_interval_is_wider_than_a_sample_interval() -> None:
    # Treating correlated samples as independent understates the uncertainty.
    values, states = _clustered(40, 10, 3)
    lo_c, hi_c = bootstrap_median(values, states, seed=1)
    lo_s, hi_s = bootstrap_median(values, np.arange(values.size), seed=1)
    assert hi_c - lo_c > 1.5 * (hi_s - lo_s)
    assert lo_c <= np.median(values) <= hi_c


def test_mean_interval_and_determinism() -> None:
    ok = np.r_[np.ones(90), np.zeros(10)]
    states = np.arange(100) // 4
    a = bootstrap_mean(ok, states, seed=5)
    assert a == bootstrap_mean(ok, states, seed=5)
    assert a[0] < 0.9 < a[1]


@pytest.mark.parametrize("level", [0.0, 1.0, 1.5])
def test_bad_level(level: float) -> None:
    with pytest.raises(ValueError, match="level"):
        bootstrap_median(np.ones(3), np.arange(3), level=level)
