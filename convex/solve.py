"""One solver path: solve a cvxpy problem with an ordered list of solvers under a status policy.

Problem: a (usually DPP) ``cp.Problem`` whose parameters hold their current values is solved by
the first solver of an ordered list that ends with an accepted status, in the spirit of cvxpy's
own ``Problem._solve_solver_path``. Each solver is run in cvxpy's three steps so that they can be
timed apart: ``get_problem_data`` (compiling on first use, afterwards applying the parameters),
``solve_via_data`` (the solver call) and ``unpack_results``.

Status policy (:class:`StatusPolicy`): ``OPTIMAL`` accepts only ``optimal``; ``INACCURATE`` also
accepts ``optimal_inaccurate``. A solver that raises or ends otherwise is recorded as a failure
and the next one is tried; when all fail, :class:`SolvePathError` (a ``RuntimeError``) names the
solve and every solver's status in one line, and keeps the statuses for callers that tell an
infeasible problem from a numerical failure.

Solver options come from one table (:data:`OPTION_KEYS`, :data:`BASE_OPTIONS`): callers state a
generic iteration cap and tolerance and :func:`solver_options` writes each solver's own keys.
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any

import cvxpy as cp


class StatusPolicy(StrEnum):
    """Which solver statuses end the solver path successfully."""

    OPTIMAL = "optimal"
    INACCURATE = "optimal_inaccurate"

    def accepts(self, status: str | None) -> bool:
        """Whether ``status`` (a cvxpy status string) is accepted."""
        if self is StatusPolicy.OPTIMAL:
            return status == cp.OPTIMAL
        return status in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE)


OPTION_KEYS: dict[str, dict[str, tuple[str, ...]]] = {
    "CLARABEL": {"max_iter": ("max_iter",), "tol": ("tol_gap_abs", "tol_gap_rel", "tol_feas")},
    "QOCO": {"max_iter": ("max_iters",), "tol": ("abstol", "reltol")},
    "ECOS": {"max_iter": ("max_iters",), "tol": ("abstol", "reltol", "feastol")},
    "SCS": {"max_iter": ("max_iters",), "tol": ("eps_abs", "eps_rel")},
    "PIQP": {"max_iter": ("max_iter",), "tol": ("eps_abs", "eps_rel")},
    "OSQP": {"max_iter": ("max_iter",), "tol": ("eps_abs", "eps_rel")},
}
"""Each solver's own names for the generic options ``max_iter`` and ``tol``."""

BASE_OPTIONS: dict[str, dict[str, Any]] = {
    "SCS": {"eps_abs": 1e-8, "eps_rel": 1e-8},
    "OSQP": {"eps_abs": 1e-8, "eps_rel": 1e-8, "polishing": True},
}
"""Options every solve with that solver gets (the first-order solvers' defaults are loose)."""


@dataclass(frozen=True)
class SolveReport:
    """Outcome of :func:`solve_path`.

    Attributes
    ----------
    status : the accepted cvxpy status.
    solver : the solver that produced it.
    compile_seconds : seconds in cvxpy (compiling or applying parameters, unpacking), summed over
        every solver tried.
    solve_seconds : seconds of the accepted solver's call.
    iterations : the accepted solver's iteration count (0 when it reports none).
    failures : ``"SOLVER: status"`` of each solver tried before it.
    problem : the problem that holds the accepted solution.
    """

    status: str
    solver: str
    compile_seconds: float
    solve_seconds: float
    iterations: int
    failures: tuple[str, ...] = ()
    problem: cp.Problem | None = field(default=None, repr=False, compare=False)


class SolvePathError(RuntimeError):
    """Every solver of the path failed; ``statuses`` maps solver name to its status."""

    def __init__(self, what: str, statuses: Mapping[str, str]) -> None:
        self.statuses = dict(statuses)
        listed = "; ".join(f"{name}: {status}" for name, status in self.statuses.items())
        super().__init__(f"{what}: not solved by any solver ({listed})")


def check_solvers(
    names: Sequence[str], key: str = "solver", also: Sequence[str] = ()
) -> tuple[str, ...]:
    """Return ``names`` as a tuple; raise ``ValueError`` naming ``key`` for one not installed
    (``also``: solvers of the caller's own that are accepted and listed too)."""
    if not names:
        raise ValueError(f"{key}: give at least one cvxpy solver name")
    installed = [*also, *cp.installed_solvers()]
    for name in names:
        if name not in installed:
            raise ValueError(
                f"{key}: solver {name!r} is not installed (installed: {', '.join(installed)})"
            )
    return tuple(names)


def solver_options(
    solver: str, max_iter: int | None = None, tol: float | None = None, **extra: Any
) -> dict[str, Any]:
    """Keyword options for ``solver``: :data:`BASE_OPTIONS`, the generic ``max_iter`` and
    ``tol`` in the solver's own keys (:data:`OPTION_KEYS`), then ``extra`` verbatim."""
    options = dict(BASE_OPTIONS.get(solver, {}))
    keys = OPTION_KEYS.get(solver, {"max_iter": ("max_iter",), "tol": ()})
    for generic, value in (("max_iter", max_iter), ("tol", tol)):
        if value is not None:
            options.update(dict.fromkeys(keys[generic], value))
    options.update(extra)
    return options


ProblemFor = Callable[[str], cp.Problem]
"""A function giving the problem to hand to a solver (e.g. one compiled copy per solver)."""


def _solve_once(
    problem_for: ProblemFor, solver: str, options: dict[str, Any], warm_start: bool
) -> tuple[cp.Problem | None, str, float, float]:
    """One solver: ``(problem, status, cvxpy seconds, solver-call seconds)``."""
    t_start, t_call, problem = time.perf_counter(), 0.0, None
    try:
        problem = problem_for(solver)
        data, chain, inverse = problem.get_problem_data(solver, solver_opts=options)
        t_before = time.perf_counter()
        raw = chain.solve_via_data(problem, data, warm_start, False, options)
        t_call = time.perf_counter() - t_before
        with warnings.catch_warnings():  # the caller's policy judges the status
            warnings.simplefilter("ignore", UserWarning)
            problem.unpack_results(raw, chain, inverse)
        status = str(problem.status)
    except cp.error.SolverError as exc:
        status = f"solver error ({str(exc).splitlines()[0][:120]})"
    return problem, status, time.perf_counter() - t_start - t_call, t_call


def solve_path(
    problem: cp.Problem | ProblemFor,
    solvers: Sequence[str | tuple[str, Mapping[str, Any]]],
    policy: StatusPolicy = StatusPolicy.OPTIMAL,
    what: str = "problem",
    warm_start: bool = False,
) -> SolveReport:
    """Solve ``problem`` with the first solver of ``solvers`` whose status ``policy`` accepts.

    Parameters
    ----------
    problem : the cvxpy problem, parameters set; on return it holds the accepted solution. Or a
        function of the solver name giving the problem for that solver: cvxpy keeps one
        compiled form per problem, so a path that alternates solvers on one problem would
        recompile; the winner's problem is in :attr:`SolveReport.problem`.
    solvers : names, or ``(name, options)`` pairs (options as :func:`solver_options` makes).
    policy : :class:`StatusPolicy`.
    what : names the solve in the error message, e.g. ``"SCvx iteration 3"``.
    warm_start : let solvers that can reuse their previous factorization or iterate do so
        (cvxpy's ``warm_start``; Clarabel and QOCO update their data in place). A solver that
        fails has its cached state dropped, so the next warm start begins afresh (a QOCO
        object updated in place after a failure failed every later solve of a sweep).

    Raises
    ------
    ValueError
        For an empty path.
    SolvePathError
        When no solver's status is accepted.
    """
    if not solvers:
        raise ValueError(f"{what}: the solver path is empty")
    problem_for = problem if callable(problem) else (lambda _: problem)
    statuses: dict[str, str] = {}
    cvxpy_seconds = 0.0
    for entry in solvers:
        name, options = (entry, {}) if isinstance(entry, str) else (entry[0], dict(entry[1]))
        solved, status, t_cvxpy, t_call = _solve_once(problem_for, name, options, warm_start)
        cvxpy_seconds += t_cvxpy
        if solved is not None and policy.accepts(status):
            stats = solved.solver_stats
            iterations = int(stats.num_iters) if stats is not None and stats.num_iters else 0
            failures = tuple(f"{k}: {v}" for k, v in statuses.items())
            return SolveReport(status, name, cvxpy_seconds, t_call, iterations, failures, solved)
        if solved is not None:
            # A warm start must not build on a failed solve: the next one starts afresh.
            solved._solver_cache.pop(name, None)
        statuses[name] = status
    raise SolvePathError(what, statuses)
