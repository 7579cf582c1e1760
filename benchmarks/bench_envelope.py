"""Benchmark: envelope fit seconds against the number of grid states M (6D, synthetic).

For each M it fits the same synthetic data (positions at 10-30 m in random directions,
velocities ~0.05 m/s, sizes from the non-convex Sun/range model of ``envelope.synthetic`` times
``1 + 0.2 U(0, 1)`` noise) with:

- ``lp direct``: HiGHS with all M rows at once; ``lp cg``: constraint generation;
- ``lsq direct``: the compact lsq problem (Gram objective) with all M rows, cvxpy + Clarabel;
  ``lsq cg``: constraint generation;
- ``lsq paper``: eq:envqp exactly as a direct cvxpy problem, ``sum_squares(X q - L)`` over all
  M residuals with the PSD cone, Clarabel (the formulation behind the baselines.md figure).

Direct solves run up to ``--direct-max`` (default 1e5). For each cg run it prints the relative
objective difference to the direct solve and whether the active sets agree. It measures and
prints; it asserts nothing about time.

``--coverage`` runs the estimator study instead: synthetic datasets (400 states on spheres of
10-30 m, the same non-convex size model) with errors uniform in the ball of radius ``Lambda``,
Gaussian with ``sigma = Lambda / 2`` or multivariate t (3 degrees of freedom, heavy-tailed),
``N`` samples per state, a 25% state holdout, the lp fit (the upper envelope the LP computes)
per estimator; it prints the held-out coverage of states and of individual samples and the gap.
``--real DIR`` does the same on a measurement dataset (position-only quadratic, as the pipeline).

``--calibrated TRAIN --test DIR [DIR ...]`` fits the calibrated envelope (central lsq fit of
the per-state 95 % quantile, mirror symmetry in z, conformal scale at alpha = 0.05, half of the
states calibrate) on the dataset TRAIN for ``--seeds`` split seeds, and prints for every test
dataset the sample coverage (with its Clopper-Pearson interval) and the mean of ``Lambda(x)``
over the per-state 95 % quantile, next to the pipeline's previous envelope (lp upper envelope of
the same quantiles); and the mirror asymmetry ``|Lambda(x, y, z) - Lambda(x, y, -z)| / Lambda``
of both on TRAIN's states.

With the timing run, ``lsq central + cal`` times the calibrated envelope: the central lsq fit
(constraint generation) on half of the M states and the conformal scale from 4 samples of each
of the other half (scores, weighted quantile).

    python benchmarks/bench_envelope.py [--sizes 1000 10000 100000 1000000] [--direct-max N]
    python benchmarks/bench_envelope.py --coverage [--real DIR]
    python benchmarks/bench_envelope.py --calibrated TRAIN --test DIR [DIR ...] [--seeds K]
    python benchmarks/bench_envelope.py --choices DATA
    python benchmarks/bench_envelope.py --statistics TRAIN --test DIR [DIR ...]

``--choices DATA`` compares the calibrated envelope's options (upper or central fit, scale or
offset, symmetry, targets, weights, ridge) on random 50/30/20 fit / calibration / test splits of DATA,
the data the choices are made on. ``--statistics TRAIN --test ...`` measures the calibrated
envelope of each per-state statistic (quantile, max, psi2, subgaussian) on fresh data.
"""

from __future__ import annotations

import argparse
import os
import time

import cvxpy as cp
import numpy as np

from envelope.calibrated_fit import CalibrationOptions, fit_calibrated
from envelope.conformal import calibrate
from envelope.dataset import read_dataset
from envelope.diagnostics import coverage_report, envelope_diagnostics, holdout_split
from envelope.features import Standardization, quadratic_features
from envelope.fit import ACTIVE_TOL, FitOptions, fit_envelope
from envelope.fit_lsq import SOLVER_OPTIONS, vec_to_q_quad
from envelope.statistics import per_state_quantile, state_statistics
from envelope.symmetry import data_asymmetry, fit_asymmetry, reflection_signs
from envelope.synthetic import SunRangeSize, SyntheticMeasurements, grid_states


def synthetic(M: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """``X: [M, 6]`` states and ``L: [M]`` sizes."""
    rng = np.random.default_rng(seed)
    P = rng.normal(size=(M, 3))
    P *= rng.uniform(10.0, 30.0, (M, 1)) / np.linalg.norm(P, axis=1, keepdims=True)
    X = np.hstack([P, rng.normal(0.0, 0.05, (M, 3))])
    return X, SunRangeSize()(X) * (1.0 + 0.2 * rng.uniform(size=M))


def paper_form(X: np.ndarray, L: np.ndarray) -> tuple[float, float, np.ndarray]:
    """eq:envqp as one cvxpy problem over all residuals; returns seconds, objective, active."""
    start = time.perf_counter()
    std = Standardization.from_data(X, L)
    F = quadratic_features(std.apply(X))
    Ls = L / std.ell
    Q = cp.Variable((6, 6), PSD=True)
    q = cp.hstack([vec_to_q_quad(6) @ cp.vec(Q, order="F"), cp.Variable(6), cp.Variable(1)])
    problem = cp.Problem(cp.Minimize(cp.sum_squares(F @ q - Ls)), [F @ q >= Ls])
    problem.solve(solver="CLARABEL", **SOLVER_OPTIONS["CLARABEL"])
    seconds = time.perf_counter() - start
    fit = F @ q.value
    return (
        seconds,
        float(std.ell**2 * np.sum((fit - Ls) ** 2)),
        np.flatnonzero(fit - Ls <= ACTIVE_TOL),
    )


STUDY_ESTIMATORS = ("quantile", "max", "bound", "psi2", "subgaussian")
"""The estimators compared (``bound`` where ``N >= 59``)."""


def _study_rows(st, names, coords, label: str, holdout: float = 0.25) -> None:
    """Fit the lp upper envelope per estimator on a state split; print one row each: held-out
    state and sample coverage, mean gap to the estimator's own sizes, and the mean of
    ``Lambda / q95`` over held-out states (q95 the per-state 95 % quantile, a common yardstick)."""
    train, hold = holdout_split(len(st.states), holdout, seed=0)
    q95 = per_state_quantile(st, 0.95)
    for name in names:
        L = st.sizes(name)
        fit = fit_envelope(st.X()[train], L[train], coords)
        d = envelope_diagnostics(fit, st.X(), L, train, hold, st.sample_state, st.sample_norm)
        ratio = float(np.mean(fit(st.X()[hold]) / q95[hold]))
        print(
            f"| {label} | {name} | {d['coverage_holdout']:.3f} | "
            f"{d['sample_coverage_holdout']:.4f} | {d['mean_gap_holdout']:.4f} | {ratio:.2f} |",
            flush=True,
        )


def coverage_study(real: list[str]) -> None:
    """Held-out coverage of each estimator's envelope (see the module docstring)."""
    print("estimator study: lp upper envelope, 25% of states held out")
    print("| data, N | estimator | states held | samples held | mean gap held (m) | Lam/q95 |")
    print("| --- | --- | ---: | ---: | ---: | ---: |")
    X = grid_states(np.linspace(10.0, 30.0, 5), 80, seed=0)
    for model in ("ball", "gaussian", "student"):
        for N in (16, 60, 200):
            frame = SyntheticMeasurements(X, SunRangeSize(), N, model, seed=N).frame()
            names = [e for e in STUDY_ESTIMATORS if e != "bound" or N >= 59]
            st = state_statistics(frame, names)
            _study_rows(st, names, None, f"{model}, {N}")
    for path in real:
        ds = read_dataset(path, drop_empty_states=True)
        names = [e for e in STUDY_ESTIMATORS if e != "bound"]
        st = state_statistics(ds.frame, names)
        N = int(np.median(st.states["n_accepted"]))
        _study_rows(st, names, [0, 1, 2], f"{os.path.basename(path.rstrip('/'))}, {N}")


def _mirror(fit, X: np.ndarray) -> float:
    """Largest ``|Lambda(x) - Lambda(R_z x)| / Lambda(x)`` over ``X``."""
    return fit_asymmetry(fit, X, reflection_signs(["z"]))


def calibrated_study(train: str, tests: list[str], seeds: int) -> None:
    """The calibrated envelope on fresh datasets (see the module docstring)."""

    def load(path: str):
        return state_statistics(read_dataset(path, drop_empty_states=True).frame, ["quantile"])

    tr = load(train)
    data = {os.path.basename(p.rstrip("/")): load(p) for p in tests}
    X, L = tr.X(), tr.sizes("quantile")
    old = fit_envelope(X, L, [0, 1, 2])
    options = FitOptions(form="lsq", upper=False, symmetry=("z",))
    print(f"calibrated envelope: trained on {train} ({len(X)} states), alpha = 0.05")
    print("| envelope | seed | scale | test data | sample coverage [95% CI] | mean Lam/q95 |")
    print("| --- | ---: | ---: | --- | ---: | ---: |")
    rows = {name: [] for name in data}
    for seed in range(seeds):
        cf = fit_calibrated(
            X,
            L,
            tr.sample_state,
            tr.sample_norm,
            coords=[0, 1, 2],
            options=options,
            calibration=CalibrationOptions(alpha=0.05, seed=seed),
        )
        for name, st in data.items():
            r = coverage_report(
                cf.fit(st.X()),
                np.arange(len(st.states)),
                st.sizes("quantile"),
                st.sample_state,
                st.sample_norm,
            )
            rows[name].append((r["sample_coverage"], r["mean_ratio"]))
            lo, hi = r["coverage_ci"]
            print(
                f"| calibrated | {seed} | {cf.calibration.value:.4f} | {name} | "
                f"{r['sample_coverage']:.4f} [{lo:.4f}, {hi:.4f}] | {r['mean_ratio']:.3f} |"
            )
    for name, st in data.items():
        r = coverage_report(
            old(st.X()),
            np.arange(len(st.states)),
            st.sizes("quantile"),
            st.sample_state,
            st.sample_norm,
        )
        lo, hi = r["coverage_ci"]
        print(
            f"| previous (lp upper) | - | - | {name} | {r['sample_coverage']:.4f} "
            f"[{lo:.4f}, {hi:.4f}] | {r['mean_ratio']:.3f} |"
        )
    for name, values in rows.items():
        v = np.array(values)
        inside = np.mean((v[:, 0] >= 0.95) & (v[:, 0] <= 0.985))
        print(
            f"{name}: over {seeds} seeds coverage mean {v[:, 0].mean():.4f} "
            f"(min {v[:, 0].min():.4f}, max {v[:, 0].max():.4f}, share in [0.95, 0.985] "
            f"{inside:.2f}), mean Lam/q95 mean {v[:, 1].mean():.3f} (max {v[:, 1].max():.3f})"
        )
    sym = fit_calibrated(
        X,
        L,
        tr.sample_state,
        tr.sample_norm,
        coords=[0, 1, 2],
        options=options,
    ).fit
    band = (np.linalg.norm(X[:, :3], axis=1) >= 10.0) & (np.linalg.norm(X[:, :3], axis=1) <= 25.0)
    print(
        f"mirror z on {train} (10-25 m, {band.sum()} states): calibrated "
        f"{_mirror(sym, X[band]):.2e}, previous {_mirror(old, X[band]):.3f}; data "
        f"{data_asymmetry(X, L, reflection_signs(['z']))}"
    )


def choices_study(path: str, splits: int = 20) -> None:
    """The calibrated envelope's options on one dataset (the data the choices are made on):
    random 50/30/20 fit / calibration / test splits by state, one sample per calibration state;
    test sample coverage (mean, sd), mean Lambda / q95 and the smallest Lambda."""
    st = state_statistics(read_dataset(path, drop_empty_states=True).frame, ["quantile"])
    X, M = st.X(), len(st.states)
    q95, q90 = st.sizes("quantile"), st.states["q90"].to_numpy()
    mean = st.states["mean_norm"].to_numpy()
    n_acc = st.states["n_accepted"].to_numpy(float)
    central = FitOptions(form="lsq", upper=False)
    candidates = {
        "lp upper envelope of q95, scale": (q95, FitOptions(), None, "scale"),
        "lsq central fit of q95, scale": (q95, central, None, "scale"),
        "lsq central fit of q95, offset": (q95, central, None, "offset"),
        "lsq central fit of q95, symmetry z, scale": (
            q95,
            FitOptions(form="lsq", upper=False, symmetry=("z",)),
            None,
            "scale",
        ),
        "lsq central fit of the mean norm, scale": (mean, central, None, "scale"),
        "lsq central fit of q90, scale": (q90, central, None, "scale"),
        "lsq central fit of q95, weights 1/L^2, scale": (
            q95,
            central,
            1.0 / np.maximum(q95, 1e-3) ** 2,
            "scale",
        ),
        "lsq central fit of q95, weights = accepted count, scale": (q95, central, n_acc, "scale"),
    }
    for ridge in (1e-3, 1e-2, 1e-1):
        candidates[f"lsq central fit of q95, ridge {ridge:g}, scale"] = (
            q95,
            FitOptions(form="lsq", upper=False, ridge=ridge),
            None,
            "scale",
        )
    print(f"calibration choices on {path}: {splits} splits 50/30/20 by state, alpha = 0.05")
    print("| Lambda_0, calibration | test coverage (mean, sd) | mean Lam/q95 | min Lambda (m) |")
    print("| --- | ---: | ---: | ---: |")
    for name, (L, options, w, kind) in candidates.items():
        rows = []
        for rep in range(splits):
            perm = np.random.default_rng(100 + rep).permutation(M)
            fit_rows, cal, test = np.split(perm, [int(0.5 * M), int(0.8 * M)])
            weights = None if w is None else w[fit_rows]
            lam0 = fit_envelope(X[fit_rows], L[fit_rows], [0, 1, 2], weights, options)(X)
            c = calibrate(lam0, cal, st.sample_state, st.sample_norm, 0.05, kind, "one", rep)
            lam = c.value * lam0 if kind == "scale" else lam0 + c.value
            r = coverage_report(lam, test, q95, st.sample_state, st.sample_norm)
            rows.append((r["sample_coverage"], r["mean_ratio"], lam.min()))
        v = np.array(rows)
        print(
            f"| {name} | {v[:, 0].mean():.4f} ({v[:, 0].std():.3f}) | {v[:, 1].mean():.3f} | "
            f"{v[:, 2].min():.3f} |"
        )


def statistics_study(train: str, tests: list[str], seeds: int = 10) -> None:
    """The calibrated envelope (central fit, symmetry z, alpha = 0.05) of each per-state
    statistic of ``train``, measured on the test datasets over ``seeds`` split seeds."""
    names = ["quantile", "max", "psi2", "subgaussian"]

    def load(path: str):
        return state_statistics(read_dataset(path, drop_empty_states=True).frame, names)

    tr = load(train)
    data = {os.path.basename(p.rstrip("/")): load(p) for p in tests}
    options = FitOptions(form="lsq", upper=False, symmetry=("z",))
    print(f"calibrated envelope per statistic, trained on {train}, {seeds} split seeds")
    print("| statistic | test data | sample coverage, mean (min-max) | mean Lam/q95 |")
    print("| --- | --- | ---: | ---: |")
    for name in names:
        for label, st in data.items():
            q = per_state_quantile(st, 0.95)
            rows = []
            for seed in range(seeds):
                cf = fit_calibrated(
                    tr.X(),
                    tr.sizes(name),
                    tr.sample_state,
                    tr.sample_norm,
                    coords=[0, 1, 2],
                    options=options,
                    calibration=CalibrationOptions(seed=seed),
                )
                r = coverage_report(
                    cf.fit(st.X()), np.arange(len(st.states)), q, st.sample_state, st.sample_norm
                )
                rows.append((r["sample_coverage"], r["mean_ratio"]))
            v = np.array(rows)
            print(
                f"| {name} | {label} | {v[:, 0].mean():.4f} ({v[:, 0].min():.4f}-"
                f"{v[:, 0].max():.4f}) | {v[:, 1].mean():.3f} |"
            )


def calibrated_timing(M: int, samples: int = 4) -> float:
    """Seconds of the central lsq fit on half of M synthetic states and the calibration on the
    other half (``samples`` Gaussian samples per state)."""
    X, L = synthetic(M)
    rng = np.random.default_rng(1)
    state = np.repeat(np.arange(M), samples)
    norm = np.linalg.norm(rng.normal(size=(M * samples, 3)), axis=1) * (L[state] / 2.0)
    start = time.perf_counter()
    fit_calibrated(X, L, state, norm, options=FitOptions(form="lsq", upper=False, method="cg"))
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[1000, 10_000, 100_000, 1_000_000])
    parser.add_argument("--direct-max", type=int, default=100_000)
    parser.add_argument("--paper-max", type=int, default=100_000)
    parser.add_argument("--coverage", action="store_true", help="run the estimator study")
    parser.add_argument("--real", nargs="*", default=[], help="measurement datasets (--coverage)")
    parser.add_argument("--calibrated", metavar="TRAIN", help="run the calibrated study")
    parser.add_argument("--test", nargs="*", default=[], help="test datasets (--calibrated)")
    parser.add_argument("--seeds", type=int, default=20, help="split seeds (--calibrated)")
    parser.add_argument("--choices", metavar="DATA", help="run the calibration choices study")
    parser.add_argument(
        "--statistics", metavar="TRAIN", help="calibrated envelope per statistic (with --test)"
    )
    args = parser.parse_args()
    if args.choices:
        choices_study(args.choices)
        return
    if args.statistics:
        statistics_study(args.statistics, args.test)
        return
    if args.coverage:
        coverage_study(args.real)
        return
    if args.calibrated:
        calibrated_study(args.calibrated, args.test, args.seeds)
        return
    print(f"envelope fit benchmark, 6D, {os.cpu_count()} CPUs, times in seconds (wall)")
    header = f"{'M':>9} {'form':<5} {'method':<7} {'seconds':>8} {'objective':>14} {'iters':>5} "
    print(header + f"{'ws':>5} {'rel diff':>9} {'same active':>11} {'speed-up':>8}")
    for M in args.sizes:
        X, L = synthetic(M)
        for form in ("lp", "lsq"):
            rows = {}
            if M <= args.direct_max:
                rows["direct"] = fit_envelope(X, L, options=FitOptions(form=form, method="direct"))
            rows["cg"] = fit_envelope(X, L, options=FitOptions(form=form, method="cg"))
            ref = rows.get("direct")
            for method, fit in rows.items():
                rel = same = speed = ""
                if method == "cg" and ref is not None:
                    rel = f"{abs(fit.objective - ref.objective) / abs(ref.objective):.1e}"
                    same = str(np.array_equal(fit.active, ref.active))
                    speed = f"{ref.info['seconds'] / fit.info['seconds']:.1f}x"
                print(
                    f"{M:>9} {form:<5} {method:<7} {fit.info['seconds']:>8.3f} "
                    f"{fit.objective:>14.8g} {fit.info['iterations']:>5} "
                    f"{fit.info['working_set']:>5} {rel:>9} {same:>11} {speed:>8}",
                    flush=True,
                )
            if form == "lsq":
                print(
                    f"{M:>9} {'lsq':<5} {'central + cal':<7} {calibrated_timing(M):>8.3f}",
                    flush=True,
                )
            if form == "lsq" and M <= args.paper_max:
                seconds, objective, active = paper_form(X, L)
                cg = rows["cg"]
                rel = f"{abs(cg.objective - objective) / abs(objective):.1e}"
                same = str(np.array_equal(cg.active, active))
                speed = f"{seconds / cg.info['seconds']:.1f}x"
                print(
                    f"{M:>9} {'lsq':<5} {'paper':<7} {seconds:>8.3f} {objective:>14.8g} "
                    f"{1:>5} {M:>5} {rel:>9} {same:>11} {speed:>8}   (cg vs this)",
                    flush=True,
                )


if __name__ == "__main__":
    main()
