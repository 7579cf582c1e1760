"""Benchmark: BTR (Algorithm 1) time per gamma on the Dubins scenario, compile vs solve.

Prints the nominal SCP time, the subproblem build time, and for each gamma the end-to-end BTR
wall time, the number of subproblem solves, and the share of the solve calls spent in cvxpy
(DPP compilation on the first call, parameter substitution and unpacking after) vs the solver.
Usage: ``python benchmarks/bench_btr.py``.
"""

from __future__ import annotations

import time

from planner.btr import TrustRegionSubproblem, btr
from planner.dubins_plan import nominal
from planner.dubins_scenario import DubinsScenario


def main() -> None:
    sc = DubinsScenario()
    model, sensor, bounds = sc.model(), sc.sensor(), sc.bounds()
    t0 = time.perf_counter()
    Xbar, Ubar, stats = nominal(sc)
    print(
        f"nominal SCP: {time.perf_counter() - t0:.3f} s, {stats['iterations']} iterations "
        f"(cvxpy {stats['compile_seconds']:.3f} s, solver {stats['solve_seconds']:.3f} s)"
    )
    t0 = time.perf_counter()
    sub = TrustRegionSubproblem(model, sensor, sc.T, bounds, sc.btr)
    print(f"BTR subproblem build (once per sweep): {time.perf_counter() - t0:.4f} s")
    print("gamma | BTR wall s | solves | cvxpy s | solver s | cvxpy share | D_lower")
    for gamma in (0.0, 5.0, 10.0, 15.0):
        t0 = time.perf_counter()
        res = btr(model, sensor, Xbar, Ubar, gamma, sc.btr, sub, bounds)
        wall = time.perf_counter() - t0
        solves = res.history[1:]
        comp = sum(it.compile_seconds for it in solves)
        solv = sum(it.solve_seconds for it in solves)
        share = comp / max(comp + solv, 1e-12)
        print(
            f"{gamma:5g} | {wall:10.3f} | {len(solves):6d} | {comp:7.3f} | {solv:8.3f} | "
            f"{share:11.0%} | {res.D_lower:.4f}"
        )


if __name__ == "__main__":
    main()
