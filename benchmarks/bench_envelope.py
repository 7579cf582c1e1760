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
10-30 m, the same non-convex size model) with errors uniform in the ball of radius ``Lambda``
or Gaussian with ``sigma = Lambda / 2``, ``N`` samples per state, a 25% state holdout, the lp
fit per estimator; it prints the held-out coverage of states and of individual samples.

    python benchmarks/bench_envelope.py [--sizes 1000 10000 100000 1000000] [--direct-max N]
    python benchmarks/bench_envelope.py --coverage
"""

from __future__ import annotations

import argparse
import os
import time

import cvxpy as cp
import numpy as np

from envelope.diagnostics import envelope_diagnostics, holdout_split
from envelope.features import Standardization, quadratic_features
from envelope.fit import ACTIVE_TOL, FitOptions, fit_envelope
from envelope.fit_lsq import SOLVER_OPTIONS, vec_to_q_quad
from envelope.statistics import ESTIMATORS, state_statistics
from envelope.synthetic import SunRangeSize, grid_states, synthetic_frame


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


def coverage_study() -> None:
    """Held-out coverage of each estimator's envelope (see the module docstring)."""
    X = grid_states(np.linspace(10.0, 30.0, 5), 80, seed=0)
    print("estimator coverage study: 400 states, lp fit, 25% of states held out")
    print(
        f"{'errors':<9} {'N':>4} {'estimator':<12} {'states held':>11} {'samples train':>13} "
        f"{'samples held':>12} {'mean gap':>9}"
    )
    for model in ("ball", "gaussian"):
        for N in (20, 60, 200):
            frame = synthetic_frame(X, SunRangeSize(), N, model, seed=N)
            names = [e for e in ESTIMATORS if e != "bound" or N >= 59]
            st = state_statistics(frame, names)
            train, hold = holdout_split(len(st.states), 0.25, seed=0)
            for name in names:
                L = st.sizes(name)
                fit = fit_envelope(st.X()[train], L[train])
                d = envelope_diagnostics(
                    fit, st.X(), L, train, hold, st.sample_state, st.sample_norm
                )
                print(
                    f"{model:<9} {N:>4} {name:<12} {d['coverage_holdout']:>11.3f} "
                    f"{d['sample_coverage_train']:>13.4f} {d['sample_coverage_holdout']:>12.4f} "
                    f"{d['mean_gap_train']:>9.4f}",
                    flush=True,
                )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[1000, 10_000, 100_000, 1_000_000])
    parser.add_argument("--direct-max", type=int, default=100_000)
    parser.add_argument("--paper-max", type=int, default=100_000)
    parser.add_argument("--coverage", action="store_true", help="run the estimator study")
    args = parser.parse_args()
    if args.coverage:
        coverage_study()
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
