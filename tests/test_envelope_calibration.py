"""Calibrated envelopes (split conformal by state), declared symmetries, and lsq solver fallback."""

from __future__ import annotations

import math

import numpy as np
import pytest

from envelope import fit_lsq
from envelope.calibrated_fit import CalibrationOptions, calibration_split, fit_calibrated
from envelope.conformal import calibrate, check_calibration_size, pooled_threshold
from envelope.diagnostics import clopper_pearson, coverage_report
from envelope.fit import FitOptions, fit_envelope
from envelope.statistics import state_statistics
from envelope.symmetry import data_asymmetry, fit_asymmetry, parse_symmetry, reflection_signs
from envelope.synthetic import QuadraticSize, SunRangeSize, SyntheticMeasurements, grid_states

SYM_Z = FitOptions(form="lsq", upper=False, symmetry=("z",))


def _size() -> QuadraticSize:
    """A convex quadratic size in position (mirror-symmetric in z), 0.13-0.55 m at 10-25 m."""
    Q = np.zeros((6, 6))
    Q[0, 0], Q[1, 1], Q[2, 2] = 4e-4, 2e-4, 2e-4
    Q[0, 1] = Q[1, 0] = 5e-5
    return QuadraticSize(Q=Q, b=np.array([6e-3, 0.0, 0.0, 0.0, 0.0, 0.0]), c=0.15)


def test_pooled_threshold_is_the_split_conformal_quantile() -> None:
    rng = np.random.default_rng(0)
    for n in (19, 20, 57, 200):
        s = rng.exponential(size=n)
        k = math.ceil((n + 1) * 0.95)
        assert pooled_threshold(s, np.arange(n), n, 0.05) == np.sort(s)[k - 1]
    # Several samples per state: each state carries 1 / (n + 1) split over its samples.
    s = np.array([1.0, 2.0, 3.0, 10.0, 4.0, 5.0])
    group = np.array([0, 0, 0, 0, 1, 1])  # weights 1/12 each for state 0, 1/6 for state 1
    assert pooled_threshold(s, group, 2, 0.5) == 5.0  # 3/12 + 2/6 = 0.58 >= 0.5 first at s = 5
    assert pooled_threshold(s, group, 2, 0.6) == 4.0  # 3/12 + 1/6 = 0.42 >= 0.4 first at s = 4


def test_calibrated_envelope_between_grid_points() -> None:
    """Small-scale Must-show: calibrated on a grid, measured on states between its points."""
    size = _size()
    grid = grid_states(np.array([10.0, 17.5, 25.0]), 120, seed=0)
    between = grid_states(np.array([13.0, 21.0]), 50, seed=1)
    g = state_statistics(
        SyntheticMeasurements(grid, size, 16, "gaussian", seed=1).frame(), ["quantile"]
    )
    b = state_statistics(
        SyntheticMeasurements(between, size, 40, "gaussian", seed=2).frame(), ["quantile"]
    )
    coverage, ratio = [], []
    for seed in range(5):
        cf = fit_calibrated(
            g.X(),
            g.sizes("quantile"),
            g.sample_state,
            g.sample_norm,
            coords=[0, 1, 2],
            options=SYM_Z,
            calibration=CalibrationOptions(alpha=0.05, seed=seed),
        )
        assert cf.fit.info["calibration"]["n"] == 180
        r = coverage_report(
            cf.fit(b.X()),
            np.arange(len(between)),
            b.sizes("quantile"),
            b.sample_state,
            b.sample_norm,
        )
        coverage.append(r["sample_coverage"])
        ratio.append(r["mean_ratio"])
    assert 0.95 <= np.mean(coverage) <= 0.985 and min(coverage) > 0.94
    assert max(ratio) <= 1.5
    # The upper envelope of the same per-state quantiles is looser.
    upper = fit_envelope(g.X(), g.sizes("quantile"), [0, 1, 2])
    loose = coverage_report(
        upper(b.X()), np.arange(len(between)), b.sizes("quantile"), b.sample_state, b.sample_norm
    )
    assert loose["mean_ratio"] > max(ratio)


def test_marginal_guarantee_holds_for_a_misfitting_family() -> None:
    """States drawn i.i.d.: the average coverage over calibrations is at least 1 - alpha even
    though the non-convex Sun/range size is not a convex quadratic."""
    alpha, runs = 0.1, 12
    covered = []
    for run in range(runs):
        X = grid_states(np.array([10.0, 17.5, 25.0]), 80, seed=run)
        X[:, :3] *= np.random.default_rng(run).uniform(0.8, 1.2, (len(X), 1))
        st = state_statistics(
            SyntheticMeasurements(X, SunRangeSize(), 8, "ball", seed=run).frame(), ["quantile"]
        )
        train, test = np.arange(0, len(X), 2), np.arange(1, len(X), 2)
        cf = fit_calibrated(
            X,
            st.sizes("quantile"),
            st.sample_state,
            st.sample_norm,
            rows=train,
            coords=[0, 1, 2],
            calibration=CalibrationOptions(alpha=alpha, seed=run),
        )
        covered.append(
            coverage_report(cf.fit(X), test, st.sizes("quantile"), st.sample_state, st.sample_norm)[
                "sample_coverage"
            ]
        )
    assert np.mean(covered) >= 1 - alpha - 0.01


def test_calibration_bad_input() -> None:
    lam0 = np.ones(30)
    state = np.repeat(np.arange(30), 2)
    norm = np.linspace(0.1, 1.0, 60)
    for bad in (0.0, 1.0, 1.5, -0.2):
        with pytest.raises(ValueError, match="alpha must lie in"):
            calibrate(lam0, np.arange(10), state, norm, alpha=bad)
        with pytest.raises(ValueError, match="alpha must lie in"):
            CalibrationOptions(alpha=bad)
    with pytest.raises(ValueError, match="zero calibration states"):
        calibrate(lam0, np.arange(0), state, norm)
    with pytest.raises(ValueError, match="zero calibration states"):
        calibration_split(np.arange(30), 0.01, seed=0)
    with pytest.raises(ValueError, match="18 calibration states are too few for alpha=0.05"):
        calibrate(lam0, np.arange(18), state, norm)
    with pytest.warns(UserWarning, match="only 25 calibration states"):
        check_calibration_size(25, 0.05)
    with pytest.raises(ValueError, match="Lambda_0 = -1 <= 0 at calibration state 3"):
        calibrate(np.where(np.arange(30) == 3, -1.0, 1.0), np.arange(20), state, norm)
    with pytest.raises(ValueError, match="symmetry: unknown axis 'w'"):
        parse_symmetry(["z", "w"])
    with pytest.raises(ValueError, match="symmetry: unknown axis 'w'"):
        FitOptions(symmetry=("w",))


def test_declared_mirror_symmetry_is_imposed_and_checked() -> None:
    X = grid_states(np.array([10.0, 17.5, 25.0]), 60, seed=3)
    X = np.vstack([X, X * reflection_signs(["z"])])  # every state and its z-mirror
    truth = SunRangeSize()(X)  # Sun on -x: symmetric in z
    L = truth * np.random.default_rng(4).uniform(0.8, 1.2, len(X))  # noise breaks it per state
    signs = reflection_signs(["z"])
    free = fit_envelope(X, L, [0, 1, 2], options=FitOptions(form="lsq", upper=False))
    sym = fit_envelope(X, L, [0, 1, 2], options=SYM_Z)
    assert fit_asymmetry(free, X, signs) > 1e-3
    assert fit_asymmetry(sym, X, signs) < 1e-9
    assert abs(sym.Q[0, 2]) + abs(sym.Q[1, 2]) + abs(sym.b[2]) == 0.0
    assert sym.info["symmetry"] == ["z"]
    data = data_asymmetry(X, L, signs)
    assert data["n_pairs"] == 180 and data["max_abs_log_ratio"] > 0.1
    assert data["wilcoxon_p"] > 0.01  # noise, no systematic asymmetry
    shifted = data_asymmetry(X, L * np.where(X[:, 2] > 0, 1.3, 1.0), signs)
    assert shifted["wilcoxon_p"] < 1e-6  # a systematic one is detected
    lp_sym = fit_envelope(X, L, [0, 1, 2], options=FitOptions(symmetry=("z",)))
    assert fit_asymmetry(lp_sym, X, signs) < 1e-9 and np.all(lp_sym(X) >= L)


def test_lsq_on_a_400_state_grid_and_solver_fallback(monkeypatch: pytest.MonkeyPatch) -> None:
    # The 400-state dataset on which `envelope fit --form lsq --holdout 0` stopped with
    # "CLARABEL failed" (padding rows 0 <= 0 q left the interior-point solver no interior).
    X = grid_states(np.array([10.0, 20.0, 30.0, 40.0]), 100)
    st = state_statistics(
        SyntheticMeasurements(X, SunRangeSize(), 80, "ball", 0.05).frame(), ["max"]
    )
    L = st.sizes("max")
    fit = fit_envelope(X, L, options=FitOptions(form="lsq"))
    assert fit.info["solver"] == "cvxpy CLARABEL" and np.all(fit(X) >= L)
    # A first solver that stops short falls back to the next before the fit fails.
    options = dict(fit_lsq.SOLVER_OPTIONS)
    options["CLARABEL"] = options["CLARABEL"] | {"max_iter": 1}
    monkeypatch.setattr(fit_lsq, "SOLVER_OPTIONS", options)
    fallback = fit_envelope(X, L, options=FitOptions(form="lsq"))
    assert fallback.info["solver"].startswith("cvxpy SCS")
    assert any("CLARABEL" in f for f in fallback.info["solver_failures"])
    assert np.all(fallback(X) >= L)
    assert abs(fallback.objective - fit.objective) <= 1e-3 * fit.objective


def test_clopper_pearson() -> None:
    lo, hi = clopper_pearson(95, 100)
    assert lo < 0.95 < hi and hi - lo < 0.12
    assert clopper_pearson(0, 10)[0] == 0.0 and clopper_pearson(10, 10)[1] == 1.0


def test_ridge_pulls_the_central_fit_towards_affine() -> None:
    X = grid_states(np.array([10.0, 17.5, 25.0]), 60, seed=5)
    L = SunRangeSize()(X)
    plain = fit_envelope(X, L, [0, 1, 2], options=FitOptions(form="lsq", upper=False))
    strong = fit_envelope(X, L, [0, 1, 2], options=FitOptions(form="lsq", upper=False, ridge=10.0))
    assert np.linalg.norm(strong.Q) < 0.2 * np.linalg.norm(plain.Q)
    with pytest.raises(ValueError, match="ridge needs form='lsq'"):
        FitOptions(ridge=0.1)
    with pytest.raises(ValueError, match="ridge must be a finite number >= 0"):
        FitOptions(form="lsq", ridge=-1.0)
