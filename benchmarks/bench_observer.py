"""Benchmark: observer Monte Carlo, 10,000 roll-outs over the full Dubins horizon.

Times the three parts (gains by pole placement, exact ball sampling, the vectorized observer
recursion) and the whole :func:`planner.observer.monte_carlo`, best and median of 5 runs.
Usage: ``python benchmarks/bench_observer.py``.
"""

from __future__ import annotations

import statistics
import time

from planner.dubins_plan import nominal
from planner.dubins_scenario import OBSERVER_SUBSPACE, DubinsScenario
from planner.observer import (
    default_poles,
    error_statistics,
    monte_carlo,
    observer_gains,
    run_observer,
    sample_measurements,
)

R = 10_000


def _time(fn, repeats: int = 5) -> tuple[float, float]:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times), statistics.median(times)


def main() -> None:
    sc = DubinsScenario()
    model, sensor = sc.model(), sc.sensor()
    X, U, _ = nominal(sc)
    A, _ = model.jac_f(X[:-1], U)
    C = model.jac_h(X)
    poles = default_poles(OBSERVER_SUBSPACE.shape[1])
    K = observer_gains(A, C, poles, subspace=OBSERVER_SUBSPACE)
    Y = sample_measurements(model, sensor, X, R, seed=0)
    parts = {
        "gains (place_poles per node)": lambda: observer_gains(
            A, C, poles, subspace=OBSERVER_SUBSPACE
        ),
        "sampling (uniform in ball)": lambda: sample_measurements(model, sensor, X, R, seed=0),
        "observer recursion": lambda: run_observer(X, model.h(X), A, C, K, Y, X[0]),
        "statistics": lambda: error_statistics(
            run_observer(X, model.h(X), A, C, K, Y, X[0]), X[None], model.dt
        ),
        "monte_carlo total": lambda: monte_carlo(
            model, sensor, X, U, R, seed=0, subspace=OBSERVER_SUBSPACE
        ),
    }
    print(f"Monte Carlo, {R} roll-outs, T = {sc.T} steps (best / median of 5)")
    for name, fn in parts.items():
        best, med = _time(fn)
        print(f"  {name:30s} {best:.4f} s / {med:.4f} s")


if __name__ == "__main__":
    main()
