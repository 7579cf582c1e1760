"""Per-state statistics and size estimators, and the guarantee of the ``bound`` estimator."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest
from scipy import stats

from envelope.statistics import (
    EstimatorSettings,
    order_statistic_rank,
    psi2_norm,
    psi2_tail_size,
    psi2_upper,
    state_statistics,
)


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


def _sorted_groups(r: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``r: [M, N]`` -> norms sorted within each state, ``start``, ``n``."""
    M, N = r.shape
    return np.sort(r, axis=1).ravel(), np.arange(M) * N, np.full(M, N)


def test_psi2_norm_converges_to_the_known_norm() -> None:
    # ||z|| for z ~ N(0, I_3): E exp(s ||z||^2) = (1 - 2 s)^(-3/2) = 2 at s = (1 - 2^(-2/3)) / 2.
    truth = math.sqrt(2.0 / (1.0 - 2.0 ** (-2.0 / 3.0)))
    rng = np.random.default_rng(3)
    errors = []
    for N in (100, 1000, 100_000):
        r = np.linalg.norm(rng.normal(size=(N, 3)), axis=1)
        errors.append(abs(psi2_norm(r, np.zeros(N, dtype=np.int64), 1)[0] - truth) / truth)
    assert errors[-1] < 0.01 and errors[-1] < errors[0]
    # A constant norm R has ||R||_psi2 = R / sqrt(log 2) exactly, per group.
    r = np.repeat([1.0, 3.0], 7)
    K = psi2_norm(r, np.repeat([0, 1], 7), 2)
    np.testing.assert_allclose(K, np.array([1.0, 3.0]) / math.sqrt(math.log(2.0)), rtol=1e-12)


def _exceedance(r: np.ndarray, sf, alpha: float) -> np.ndarray:
    """Exact ``P(r_new > t)`` of each state's psi2 size ``t`` (``sf`` the survival function)."""
    rs, start, n = _sorted_groups(r)
    K = psi2_upper(rs, start, n, confidence=0.95, resamples=100, seed=0)
    return sf(psi2_tail_size(K, alpha))


def test_psi2_tail_bound_covers_sub_gaussian_errors_and_fails_for_heavy_tails() -> None:
    rng = np.random.default_rng(4)
    M, alpha = 300, 0.05
    for N in (16, 200):
        r = np.linalg.norm(rng.normal(size=(M, N, 3)), axis=2)
        exceed = _exceedance(r, lambda t: stats.chi2.sf(t**2, 3), alpha)
        # Coverage at least 1 - alpha at (at least) the confidence level, per state.
        assert np.mean(exceed <= alpha) >= 0.95 and exceed.mean() <= alpha
    # Multivariate t with 1.5 degrees of freedom: ||z|| is not sub-Gaussian. At alpha = 0.001 the
    # tail bound, which grows like sqrt(log(1 / alpha)), falls short of the polynomial tail.
    nu, alpha = 1.5, 0.001
    z = rng.normal(size=(M, 200, 3)) / np.sqrt(rng.chisquare(nu, size=(M, 200, 1)) / nu)
    exceed = _exceedance(np.linalg.norm(z, axis=2), lambda t: stats.f.sf(t**2 / 3, 3, nu), alpha)
    assert exceed.mean() > 2 * alpha and np.mean(exceed > alpha) > 0.5


def test_psi2_estimator_and_its_bad_input() -> None:
    rng = np.random.default_rng(5)
    norms = {0: list(rng.uniform(0.1, 1.0, 20)), 4: [0.3, 0.2, 0.5, 0.4]}
    with pytest.raises(ValueError, match="psi2 needs at least 5 accepted samples.*state 4 has 4"):
        state_statistics(_frame(norms), ["psi2"])
    norms[4].append(0.1)
    st = state_statistics(_frame(norms), ["psi2", "max"])
    # K_N >= max r / sqrt(log 2N), so with N <= 1 / alpha the size covers the sample maximum.
    assert np.all(st.sizes("psi2") >= st.sizes("max"))
    np.testing.assert_allclose(
        st.sizes("psi2"), st.states["psi2_K"] * math.sqrt(math.log(2 / 0.05))
    )
    for bad in (0.0, 1.0, -0.1):
        with pytest.raises(ValueError, match="psi2_alpha must lie in"):
            EstimatorSettings(psi2_alpha=bad)
        with pytest.raises(ValueError, match="alpha must lie in"):
            psi2_tail_size(np.ones(1), bad)
