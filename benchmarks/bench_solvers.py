"""The identical SCvx subproblem of the rendezvous on every installed conic/QP solver and on
the structured interior-point method ``RICCATI`` (:mod:`planner.riccati_ipm`, fed the same
parameter values without cvxpy).

Instances: the SCvx references of converged ``lambda_obs`` plans, captured iteration by
iteration: every iteration of the default scenario's plan, and the first and last iteration
of each of ``--starts`` seeded random starts (range 12-30 m, velocity components within
0.1 m/s, as the tests). Each instance sets the same parameters of the one cvxpy subproblem;
each solver has its own compiled copy (the project's solver path, :mod:`convex.solve`), solved
with its default options plus the project's option table, optionally with warm starts
(``--warm``: each solver's data update in place, Clarabel with presolve off so that it can).

Reported per solver: median and 90th-percentile ms of the solver call, interior-point (or
ADMM) iterations, failures (a status other than ``optimal``, or an error), and accuracy
against a tight Clarabel reference solve of the same instance: relative and absolute objective
error (some objectives lie near 0, where the relative error says little) and the largest input
difference in units of the input scale. QP-only solvers (OSQP, PIQP) take
the ``lambda_obs = 0`` instances only when the subproblem has no cones (see ``--lambda-obs``).
Prints a markdown table; asserts nothing. Usage::

    python benchmarks/bench_solvers.py [--lambda-obs 1] [--starts 50] [--warm]
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass, field

import cvxpy as cp
import numpy as np

from convex.solve import SolvePathError, StatusPolicy, solve_path, solver_options
from planner.rendezvous import Rendezvous, RendezvousScenario, default_envelope
from planner.rendezvous_scenario import random_starts
from planner.stage_cost import RICCATI

CANDIDATES = (RICCATI, "CLARABEL", "QOCO", "ECOS", "SCS", "PIQP", "OSQP")


def capture(rz: Rendezvous, lam: float, x0: np.ndarray, which: str) -> list[dict]:
    """Parameter values of the subproblems of one plan (``which``: ``all`` or ``ends``)."""
    solver = rz.solver_for(lam)
    seen: list[dict] = []
    original = solver._solve_subproblem

    def record(iteration: int, native):
        seen.append({p: np.copy(p.value) for p in solver._problem("CLARABEL").parameters()})
        return original(iteration, native)

    solver._solve_subproblem = record
    try:
        rz.plan(lam, x0)
    finally:
        solver._solve_subproblem = original
    return seen if which == "all" else [seen[0], seen[-1]]


@dataclass
class Row:
    """One solver's table row: solve times, iterations, failures and accuracy against the
    reference solves."""

    name: str
    instances: int
    failures: int = 0
    ms: list = field(default_factory=list)
    iterations: list = field(default_factory=list)
    obj_err: list = field(default_factory=list)
    abs_err: list = field(default_factory=list)
    u_err: list = field(default_factory=list)

    def add(self, report, value: float, ref_value: float, U: np.ndarray, ref_U: np.ndarray):
        self.ms.append(report.solve_seconds * 1e3)
        self.iterations.append(report.iterations)
        self.abs_err.append(abs(value - ref_value))
        self.obj_err.append(self.abs_err[-1] / max(abs(ref_value), 1e-12))
        self.u_err.append(float(np.abs(U - ref_U).max()))

    def print(self) -> None:
        counts = f"{self.failures} / {self.instances}"
        if not self.ms:
            print(f"| {self.name} | - | - | - | {counts} | - | - | - |")
            return
        print(
            f"| {self.name} | {np.median(self.ms):.1f} | {np.percentile(self.ms, 90):.1f} | "
            f"{int(np.median(self.iterations))} | {counts} | {max(self.obj_err):.1e} | "
            f"{max(self.abs_err):.1e} | {max(self.u_err):.1e} |"
        )


def riccati_row(base, instances: list[dict], ref_obj: list, ref_U: list) -> None:
    """The structured solver's row: the same parameter values, solved by
    :meth:`planner.scvx.SCvx._solve_native` (no warm start: an interior-point method)."""
    native = base.native_problem(base._stage_cost())
    row = Row(RICCATI, len(instances))
    for i, values in enumerate(instances):
        for p in base._problem("CLARABEL").parameters():
            p.value = values[p]
        sol, _ = base._solve_native(native)
        if sol is None:
            row.failures += 1
            continue
        row.add(sol.report, sol.value, ref_obj[i], sol.Uh, ref_U[i])
    row.print()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--lambda-obs", type=float, default=1.0)
    parser.add_argument("--starts", type=int, default=50)
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--warm", action="store_true", help="warm starts / data updates")
    parser.add_argument("--solvers", nargs="*", default=list(CANDIDATES))
    args = parser.parse_args()

    rz = Rendezvous(RendezvousScenario(), default_envelope())
    instances = capture(rz, args.lambda_obs, np.asarray(rz.scenario.x0), "all")
    n_default = len(instances)
    for x0 in random_starts(args.starts, args.seed):
        instances += capture(rz, args.lambda_obs, x0, "ends")
    installed = {*cp.installed_solvers(), RICCATI}
    solvers = [s for s in args.solvers if s in installed]
    base = rz.solver_for(args.lambda_obs)
    U = base.Uh  # scaled inputs: differences are in units of u_scale

    def set_params(problem: cp.Problem, values: dict) -> None:
        for p in problem.parameters():
            p.value = values[p]

    # reference: a tight Clarabel solve of each instance
    ref = base._problem("CLARABEL")
    tight = solver_options("CLARABEL", tol=1e-10, equilibrate_enable=False)
    ref_obj, ref_U = [], []
    for values in instances:
        set_params(ref, values)
        solve_path(ref, [("CLARABEL", tight)], StatusPolicy.INACCURATE, "reference")
        ref_obj.append(float(ref.value))
        ref_U.append(U.value.copy())

    print(
        f"## SCvx subproblem of the rendezvous, lambda_obs = {args.lambda_obs:g}, 150 nodes: "
        f"{len(instances)} instances ({n_default} of the default plan, 2 x {args.starts} "
        f"random starts), warm starts {'on' if args.warm else 'off'}\n"
    )
    print(
        "| solver | median ms | p90 ms | iterations (median) | failures | "
        "max rel. objective error | max abs. objective error | max input error / u_scale |"
    )
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    for name in solvers:
        if name == RICCATI:
            riccati_row(base, instances, ref_obj, ref_U)
            continue
        problem = cp.Problem(base._objective, base._constraints)
        opts = solver_options(name)
        if name == "CLARABEL":
            opts["equilibrate_enable"] = False
            if args.warm:
                opts["presolve_enable"] = False
        try:
            problem.get_problem_data(name, solver_opts=opts)
        except cp.error.SolverError as exc:
            print(f"| {name} | - | - | - | all ({str(exc).splitlines()[0][:60]}) | - | - | - |")
            continue
        row = Row(name, len(instances))
        for i, values in enumerate(instances):
            set_params(problem, values)
            try:
                report = solve_path(
                    problem, [(name, opts)], StatusPolicy.OPTIMAL, name, warm_start=args.warm
                )
            except SolvePathError:
                row.failures += 1
                continue
            row.add(report, problem.value, ref_obj[i], U.value, ref_U[i])
        row.print()
    print(f"\n(measured {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())})")


if __name__ == "__main__":
    main()
