"""Solving a parametrized cvxpy problem with a fallback chain of installed conic solvers.

A subproblem is solved with the first solver of ``SOLVER_ORDER`` that is installed; when it
raises or ends without an optimal status, the next one is tried. When all fail, a
``RuntimeError`` names the iteration and each solver's status, so the CLI prints one line.
"""

from __future__ import annotations

import time

import cvxpy as cp

SOLVER_ORDER = ("CLARABEL", "ECOS", "SCS")
"""Preference order of conic (SOCP-capable) solvers."""

OK = (cp.OPTIMAL, cp.OPTIMAL_INACCURATE)


def available_solvers() -> list[str]:
    """The solvers of :data:`SOLVER_ORDER` that this cvxpy installation has."""
    installed = set(cp.installed_solvers())
    return [s for s in SOLVER_ORDER if s in installed]


def solve_with_fallback(problem: cp.Problem, what: str) -> tuple[str, float, float]:
    """Solve ``problem``; return ``(solver, compile_seconds, solve_seconds)``.

    Parameters
    ----------
    problem : a (DPP) cvxpy problem whose parameters hold the current values.
    what : names the solve in the error message, e.g. ``"BTR iteration 3"``.

    Raises
    ------
    RuntimeError
        When every available solver fails; the message lists each solver's status.
    """
    failures = []
    for solver in available_solvers():
        start = time.perf_counter()
        try:
            problem.solve(solver=solver)
        except cp.error.SolverError as exc:
            failures.append(f"{solver}: error ({str(exc).splitlines()[0][:80]})")
            continue
        wall = time.perf_counter() - start
        if problem.status in OK:
            stats = problem.solver_stats
            solve_s = float(stats.solve_time) if stats and stats.solve_time else wall
            solve_s = min(solve_s, wall)
            return solver, wall - solve_s, solve_s
        failures.append(f"{solver}: {problem.status}")
    raise RuntimeError(f"{what}: subproblem not solved ({'; '.join(failures)})")
