"""Speed of the rendezvous SCvx: the whole ``lambda_obs = 1`` run and its per-iteration split.

Measures, on the default scenario (150 nodes):

* the whole run: building and compiling the subproblem plus every SCvx iteration until
  convergence (a fresh :class:`planner.rendezvous.Rendezvous` per repeat), wall and CPU time;
* per iteration: the solver call, cvxpy (applying the parameters, unpacking; none for
  ``RICCATI``) and
  the rest of the Python work (linearization, merit, bookkeeping); "overhead" is everything
  but the solver call;
* the other weights of the sweep (one run each, on one compiled problem);
* the default solver path (``RICCATI`` first) against QOCO first and Clarabel first,
  alternating in one process: the SCvx plan (``SCvxResult.seconds``: every iteration until the
  certified stop) and the whole :meth:`~planner.rendezvous.Rendezvous.plan` (which also solves
  the certificate's SDP of the reported ``D_lower``);
* for scale, in the same process: a straightforward implementation that rebuilds the convex
  subproblem every iteration from per-node Python loops (the style of the research script in
  baselines.md: 47 s for 21 iterations there), timed over a few iterations.

Prints a markdown table; asserts nothing. Usage::

    python benchmarks/bench_rendezvous.py [--repeats 5] [--naive-iterations 3] [--compare 5]
"""

from __future__ import annotations

import argparse
import statistics
import time
from dataclasses import replace

import cvxpy as cp
import numpy as np

from planner.rendezvous import Rendezvous, RendezvousScenario, default_envelope
from planner.rendezvous_scenario import RENDEZVOUS_SCVX
from planner.scvx_settings import SCvxSettings


def whole_run(
    lambda_obs: float, settings: SCvxSettings = RENDEZVOUS_SCVX
) -> tuple[float, float, object, float]:
    """Build, compile and plan once; return wall seconds, CPU seconds, the plan, compile s."""
    wall, cpu = time.perf_counter(), time.process_time()
    rz = Rendezvous(RendezvousScenario(), default_envelope(), settings)
    plan = rz.plan(lambda_obs)
    return time.perf_counter() - wall, time.process_time() - cpu, plan, rz.solver.compile_seconds


def compare_solvers(repeats: int, lambda_obs: float = 1.0) -> None:
    """The default solver path against Clarabel first (the earlier default): one compiled
    problem each, one warm-up plan each, then ``repeats`` timed plans alternating between them
    so that both see the same load."""
    paths = {
        "RICCATI, then QOCO, Clarabel, SCS (default)": RENDEZVOUS_SCVX,
        "QOCO, then Clarabel, SCS": replace(
            RENDEZVOUS_SCVX, solver="QOCO", fallback_solvers=("CLARABEL", "SCS")
        ),
        "Clarabel, then SCS": replace(
            RENDEZVOUS_SCVX, solver="CLARABEL", fallback_solvers=("SCS",)
        ),
    }
    planners = {
        name: Rendezvous(RendezvousScenario(), default_envelope(), st) for name, st in paths.items()
    }
    for rz in planners.values():
        rz.plan(lambda_obs)
    results: dict[str, list] = {name: [] for name in paths}
    for _ in range(repeats):
        for name, rz in planners.items():
            start = time.perf_counter()
            plan = rz.plan(lambda_obs)
            results[name].append((time.perf_counter() - start, plan))
    print(
        f"\n| solver path (lambda_obs = {lambda_obs:g}, compiled problem reused, {repeats} "
        "alternating repeats) | SCvx plan s (median, min) | whole `plan()` s, with the "
        "certificate (median) | iterations | ms per subproblem (solver call, median) | "
        "solvers used | final Sun angle |"
    )
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for name, runs in results.items():
        walls = [w for w, _ in runs]
        scvx = [p.scvx.seconds for _, p in runs]
        plan = runs[0][1]
        h = plan.scvx.history
        used = sorted({e["solver"] for _, p in runs for e in p.scvx.history})
        print(
            f"| {name} | {statistics.median(scvx):.3f}, {min(scvx):.3f} | "
            f"{statistics.median(walls):.3f} | {plan.scvx.iterations} | "
            f"{np.median([e['solve_seconds'] for e in h]) * 1e3:.1f} | "
            f"{', '.join(used)} | {plan.final_sun_angle_deg:.4f} deg |"
        )


def naive_iterations(rz: Rendezvous, lambda_obs: float, iterations: int) -> list[float]:
    """Seconds per iteration of a rebuild-every-iteration SCvx with per-node loops."""
    sc, model, T = rz.scenario, rz.model, rz.T
    x0 = np.asarray(sc.x0)
    U = np.zeros((T, 3))
    X = model.rollout(x0, U)
    sensor, r = rz.sensor, rz._r
    seconds = []
    for _ in range(iterations):
        start = time.perf_counter()
        x = [cp.Variable(6) for _ in range(T + 1)]
        u = [cp.Variable(3) for _ in range(T)]
        v = [cp.Variable(6) for _ in range(T)]
        s = [cp.Variable(nonneg=True) for _ in range(T + 1)]
        cons = [x[0] == x0]
        obj = 0
        for t in range(T):
            cons.append(x[t + 1] == model.A @ x[t] + model.B @ u[t] + v[t])
            cons.append(cp.norm(u[t] - U[t], "inf") <= 1.0)
            obj += sc.lambda1 * sc.r_input * cp.sum_squares(u[t]) + 1e3 * cp.norm(v[t], 1)
        for t in range(T + 1):
            p, pbar = x[t][:3], X[t, :3]
            cons.append(sc.keepout_radius**2 - pbar @ pbar - 2 * pbar @ (p - pbar) <= s[t])
            task = cp.sum(cp.multiply(np.asarray(sc.q_position), cp.square(p)))
            task += sc.q_velocity * cp.sum_squares(x[t][3:])
            size = cp.quad_form(x[t], sensor.Q) + sensor.b @ x[t] + sensor.c
            lip = r[t] * cp.norm(2 * sensor.Q @ x[t] + sensor.b) + sensor.sigma1_Q * r[t] ** 2
            obj += sc.lambda1 * task + sc.lambda2 * lambda_obs * (lip + 2 * size) + 1e3 * s[t]
        cp.Problem(cp.Minimize(obj), cons).solve(solver="CLARABEL")
        U = np.array([ut.value for ut in u])
        X = np.array([xt.value for xt in x])
        seconds.append(time.perf_counter() - start)
    return seconds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5, help="whole lambda_obs=1 runs")
    parser.add_argument("--naive-iterations", type=int, default=3, help="0 to skip")
    parser.add_argument("--compare", type=int, default=5, help="alternating repeats; 0 skips")
    args = parser.parse_args()

    runs = [whole_run(1.0) for _ in range(args.repeats)]
    walls = [w for w, _, _, _ in runs]
    cpus = [c for _, c, _, _ in runs]
    plan = runs[-1][2]  # the first run also loads the compiled RICCATI kernels (0.3 s)
    r = plan.scvx
    h = r.history
    solve = np.array([e["solve_seconds"] for e in h])
    cvx = np.array([e["cvxpy_seconds"] for e in h])
    over = np.array([e["overhead_seconds"] for e in h])
    print("## Rendezvous SCvx, lambda_obs = 1, 150 nodes (default scenario)\n")
    print("| what | measured |")
    print("| --- | --- |")
    print(
        f"| whole run (compile + all iterations), wall, {args.repeats} repeats | "
        f"median {statistics.median(walls):.2f} s, min {min(walls):.2f} s, "
        f"max {max(walls):.2f} s |"
    )
    print(f"| same, CPU time of this process | median {statistics.median(cpus):.2f} s |")
    print(
        f"| converged / iterations / final Sun angle | {r.converged} / {r.iterations} / "
        f"{plan.final_sun_angle_deg:.1f} deg |"
    )
    print(f"| compile (once) | {r.compile_seconds * 1e3:.0f} ms |")
    print(
        f"| per iteration: solver call ({', '.join(sorted({e['solver'] for e in h}))}) | "
        f"{solve.mean() * 1e3:.1f} ms "
        f"({int(np.mean([e['solver_iterations'] for e in h]))} interior-point iterations) |"
    )
    print(f"| per iteration: cvxpy (parameters in, solution out) | {cvx.mean() * 1e3:.1f} ms |")
    print(f"| per iteration: other Python | {(over - cvx).mean() * 1e3:.1f} ms |")
    print(
        f"| per iteration: overhead / solver time | {over.mean() / solve.mean():.2f} "
        f"(max over iterations {np.max(over / solve):.2f}) |"
    )

    rz = Rendezvous(RendezvousScenario(), default_envelope())
    for lam in (0.0, 1.0, 2.0, 3.0):
        start = time.perf_counter()
        p = rz.plan(lam)
        print(
            f"| sweep on one compiled problem, lambda_obs = {lam:g} | {p.scvx.iterations} "
            f"iterations, {time.perf_counter() - start:.2f} s, converged {p.converged}, "
            f"Sun angle {p.final_sun_angle_deg:.1f} deg |"
        )
    if args.compare:
        for lam in (0.0, 1.0):
            compare_solvers(args.compare, lam)
    if args.naive_iterations:  # its per-node loops write the stacked bound form's cost
        stacked = Rendezvous(RendezvousScenario(bound_form="stacked"), default_envelope())
        naive = naive_iterations(stacked, 1.0, args.naive_iterations)
        print(
            f"| rebuild-every-iteration, per-node loops (same machine), per iteration | "
            f"{statistics.mean(naive):.2f} s over {len(naive)} iterations "
            f"({statistics.mean(naive) / (r.seconds / r.iterations):.0f}x this SCvx's "
            f"{r.seconds / r.iterations * 1e3:.0f} ms on the certificate form) |"
        )


if __name__ == "__main__":
    main()
