"""The planner's conic solver order for BTR and the Dubins nominal, on the one solver path.

A subproblem is solved by :func:`convex.solve.solve_path` with the installed solvers of
``SOLVER_ORDER``, accepting ``optimal`` and ``optimal_inaccurate`` (the policy these callers
always had); when all fail, the ``RuntimeError`` names the iteration and each solver's status,
so the CLI prints one line. SCvx (:mod:`planner.scvx`) uses the same path with its own order.
"""

from __future__ import annotations

import cvxpy as cp

from convex.solve import StatusPolicy, solve_path

SOLVER_ORDER = ("CLARABEL", "ECOS", "SCS")
"""Preference order of conic (SOCP-capable) solvers."""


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
    report = solve_path(problem, available_solvers(), StatusPolicy.INACCURATE, what)
    return report.solver, report.compile_seconds, report.solve_seconds
