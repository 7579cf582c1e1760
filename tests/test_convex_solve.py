"""Tests of the one solver path (convex/solve.py)."""

from __future__ import annotations

import cvxpy as cp
import numpy as np
import pytest

from convex.solve import (
    SolvePathError,
    StatusPolicy,
    check_solvers,
    solve_path,
    solver_options,
)


def socp() -> cp.Problem:
    """``min ||x - a||`` s.t. ``sum x == 1``: the answer is the projection of ``a``."""
    x = cp.Variable(3, name="x")
    a = np.array([1.0, 2.0, 3.0])
    return cp.Problem(cp.Minimize(cp.norm(x - a)), [cp.sum(x) == 1])


def test_first_accepted_solver_wins_and_reports_timings() -> None:
    problem = socp()
    report = solve_path(problem, ["CLARABEL", "SCS"], StatusPolicy.OPTIMAL, "socp")
    assert report.solver == "CLARABEL" and report.status == cp.OPTIMAL and not report.failures
    assert report.solve_seconds > 0 and report.compile_seconds > 0 and report.iterations > 0
    x = problem.variables()[0].value
    np.testing.assert_allclose(x, np.array([1.0, 2.0, 3.0]) - 5.0 / 3.0, atol=1e-6)


def test_failing_solver_falls_through_with_its_status() -> None:
    # SCIPY takes no second-order cone: a solver error, then Clarabel solves it.
    report = solve_path(socp(), ["SCIPY", ("CLARABEL", {"max_iter": 50})], what="socp")
    assert report.solver == "CLARABEL"
    assert report.failures[0].startswith("SCIPY: solver error")


def test_status_policy_decides_on_inaccurate_results() -> None:
    assert StatusPolicy.INACCURATE.accepts(cp.OPTIMAL_INACCURATE)
    assert not StatusPolicy.OPTIMAL.accepts(cp.OPTIMAL_INACCURATE)
    assert not StatusPolicy.INACCURATE.accepts(cp.INFEASIBLE)


def test_all_failing_raises_with_every_status() -> None:
    x = cp.Variable(name="x")
    infeasible = cp.Problem(cp.Minimize(x), [x >= 1, x <= 0])
    with pytest.raises(SolvePathError, match=r"toy: not solved by any solver \(CLARABEL: infeas"):
        solve_path(infeasible, ["CLARABEL", "SCS"], what="toy")
    try:
        solve_path(infeasible, ["CLARABEL"], what="toy")
    except SolvePathError as exc:
        assert exc.statuses == {"CLARABEL": cp.INFEASIBLE}
    with pytest.raises(ValueError, match="empty"):
        solve_path(infeasible, [], what="toy")


def test_one_option_table_and_solver_names() -> None:
    assert solver_options("CLARABEL", max_iter=7, tol=1e-9) == {
        "max_iter": 7,
        "tol_gap_abs": 1e-9,
        "tol_gap_rel": 1e-9,
        "tol_feas": 1e-9,
    }
    assert solver_options("SCS", max_iter=5)["max_iters"] == 5
    assert solver_options("SCS")["eps_abs"] == 1e-8
    assert check_solvers(["CLARABEL"]) == ("CLARABEL",)
    with pytest.raises(ValueError, match=r"^lsq_solver: solver 'NOPE' is not installed"):
        check_solvers(["NOPE"], "lsq_solver")
