"""The structured subproblem solver (planner.riccati_ipm) against cvxpy on the same problems."""

from __future__ import annotations

import json
from dataclasses import replace

import cvxpy as cp
import numpy as np
import pytest

from planner import riccati, riccati_build, riccati_ipm
from planner.cw import ClohessyWiltshire
from planner.rendezvous import Rendezvous, RendezvousScenario, default_envelope
from planner.rendezvous_scenario import RENDEZVOUS_SCVX
from planner.stage_cost import RICCATI

T = 60


def instance(seed: int, q: int = 1) -> dict:
    """A random stage-wise conic QP of the module's form on the scaled CW dynamics."""
    rng = np.random.default_rng(seed)
    model = ClohessyWiltshire(2.0, 0.00113)
    xs, us = np.array([23.4] * 3 + [0.97] * 3), np.full(3, 0.041)
    A = model.A * (xs[None, :] / xs[:, None])
    B = model.B * (us[None, :] / xs[:, None])
    F = rng.normal(size=(6, 6)) * 0.3
    ubar = rng.normal(size=(T, 3)) * 0.1
    Delta = 0.5
    G = np.zeros((T + 1, q, 6))
    G[:, :, :3] = rng.normal(size=(T + 1, q, 3)) * 0.3
    return dict(
        A=A,
        B=B,
        x0=np.array([1.0, 0.2, 0.1, 0.0, -0.05, 0.0]),
        Q=F @ F.T * 0.1,
        q=rng.normal(size=6) * 0.01,
        R=np.eye(3) * 0.3,
        lo=ubar - Delta,
        hi=ubar + Delta,
        rho=1e3,
        G=G,
        g=rng.normal(size=(T + 1, q)) * 0.1 - 0.5,
        M=rng.normal(size=(3, 6)) * 0.3,
        m0=rng.normal(size=3) * 0.1,
        reach=np.abs(rng.normal(size=T + 1)) * 0.1,
    )


def cones(d: dict, has_mu: bool, radius: float | None) -> tuple:
    """The epigraph cones (with ``mu``) and the ``||p_t|| <= radius`` cones (without)."""
    node, e, top, M, m0 = [], [], [], [], []
    if has_mu:
        node.append(np.arange(T + 1))
        e.append(np.ones(T + 1))
        top.append(-d["reach"])
        M.append(np.broadcast_to(d["M"], (T + 1, 3, 6)))
        m0.append(np.broadcast_to(d["m0"], (T + 1, 3)))
    if radius is not None:
        node.append(np.arange(T + 1))
        e.append(np.zeros(T + 1))
        top.append(np.full(T + 1, radius))
        M.append(np.broadcast_to(np.eye(3, 6), (T + 1, 3, 6)))
        m0.append(np.zeros((T + 1, 3)))
    if not node:
        return (np.zeros(0, np.int64), np.zeros(0), np.zeros(0), np.zeros((0, 3, 6)),
                np.zeros((0, 3)))  # fmt: skip
    return tuple(np.ascontiguousarray(np.concatenate(x)) for x in (node, e, top, M, m0))


def solve_native(d: dict, has_mu: bool, c_mu: float, radius: float | None = None):
    return riccati_ipm.solve(
        d["A"], d["B"], d["x0"], d["Q"], d["q"], d["R"], d["lo"], d["hi"], d["rho"], d["G"],
        d["g"], has_mu, c_mu, cones(d, has_mu, radius), riccati.TOL, riccati.MAX_ITER,
    )  # fmt: skip


def solve_cvxpy(
    d: dict, has_mu: bool, c_mu: float, radius: float | None = None
) -> tuple[float, np.ndarray]:
    n, q = d["x0"].shape[0], d["g"].shape[1]
    X, U = cp.Variable((T + 1, n)), cp.Variable((T, 3))
    S, mu = cp.Variable((T + 1, q), nonneg=True), cp.Variable()
    rows = cp.hstack([cp.sum(cp.multiply(d["G"][:, j, :], X), axis=1, keepdims=True)
                      for j in range(q)]) if q else None  # fmt: skip
    cons = [X[0] == d["x0"], X[1:] == X[:-1] @ d["A"].T + U @ d["B"].T]
    cons += [U <= d["hi"], U >= d["lo"]]
    if q:
        cons.append(rows + d["g"] <= S)
    Lq = np.linalg.cholesky(d["Q"])
    J = 0.5 * cp.sum_squares(X @ Lq) + cp.sum(X @ d["q"]) + 0.5 * 0.3 * cp.sum_squares(U)
    J += d["rho"] * cp.sum(S)
    if has_mu:
        cons.append(cp.norm(X @ d["M"].T + d["m0"][None, :], 2, axis=1) + d["reach"] <= mu)
        J += c_mu * mu
    if radius is not None:
        cons.append(cp.norm(X[:, :3], 2, axis=1) <= radius)
    problem = cp.Problem(cp.Minimize(J), cons)
    problem.solve(solver="CLARABEL", tol_gap_abs=1e-10, tol_gap_rel=1e-10, tol_feas=1e-10)
    assert problem.status == cp.OPTIMAL
    return float(problem.value), U.value


@pytest.mark.parametrize(
    "has_mu, q, radius",
    [(True, 1, None), (False, 1, None), (True, 2, None), (False, 0, None), (True, 1, 1.2),
     (False, 1, 1.1)],
)  # fmt: skip
def test_matches_a_tight_cvxpy_solve(has_mu: bool, q: int, radius: float | None) -> None:
    d = instance(3 + q, q)
    c_mu = 2.0 if has_mu else 0.0
    X, U, S, mu, value, status, iterations = solve_native(d, has_mu, c_mu, radius)
    J, U_ref = solve_cvxpy(d, has_mu, c_mu, radius)
    assert status == riccati_ipm.OPTIMAL and iterations < riccati.MAX_ITER
    assert abs(value - J) <= 1e-8 * abs(J), (value, J)
    assert np.abs(U - U_ref).max() <= 1e-5
    # the iterate is feasible: box, slack rows, cone, dynamics exact
    assert np.all(U <= d["hi"] + 1e-12) and np.all(U >= d["lo"] - 1e-12)
    rows = np.einsum("tqn,tn->tq", d["G"], X) + d["g"]
    assert np.all(S >= 0) and np.all(rows <= S + 1e-12)
    np.testing.assert_allclose(X[1:], X[:-1] @ d["A"].T + U @ d["B"].T, atol=1e-12)
    if has_mu:
        norms = np.linalg.norm(X @ d["M"].T + d["m0"], axis=1) + d["reach"]
        assert norms.max() <= mu + 1e-12
    if radius is not None:
        assert np.linalg.norm(X[:, :3], axis=1).max() <= radius + 1e-9


def test_a_cone_that_the_start_violates() -> None:
    """A ``||p_t|| <= radius`` cone that the box centre's trajectory leaves: entered from a
    shifted slack, and the answer is still cvxpy's."""
    d = instance(4)
    d["lo"], d["hi"] = d["lo"] + 0.4, d["hi"] + 0.4  # the centre pushes the states out
    centre = np.zeros((T + 1, 6))
    riccati_ipm._simulate(d["A"], d["B"], d["x0"], 0.5 * (d["lo"] + d["hi"]), centre)
    radius = 1.05
    assert np.linalg.norm(centre[:, :3], axis=1).max() > radius
    X, U, S, mu, value, status, _ = solve_native(d, True, 2.0, radius)
    J, U_ref = solve_cvxpy(d, True, 2.0, radius)
    assert status == riccati_ipm.OPTIMAL
    assert abs(value - J) <= 1e-8 * abs(J) and np.abs(U - U_ref).max() <= 1e-5
    ranges = np.linalg.norm(X[:, :3], axis=1)
    assert ranges.max() <= radius + 1e-9 and ranges.max() >= radius - 1e-6  # active


def test_cone_scaling_and_products() -> None:
    v, z = np.array([2.0, 0.3, -0.5, 0.9]), np.array([1.5, -0.2, 0.7, 0.1])
    b = np.empty(3)
    a, eta, det_lam = riccati_ipm._soc_scaling(v, z, b)
    Wz, Winv_v = np.empty(4), np.empty(4)
    riccati_ipm._soc_apply(a, b, eta, z, False, Wz)
    riccati_ipm._soc_apply(a, b, eta, v, True, Winv_v)
    np.testing.assert_allclose(Wz, Winv_v, rtol=1e-14)  # W z = W^-1 v = lam
    assert a * a - b @ b == pytest.approx(1.0)
    assert det_lam == pytest.approx(Wz[0] ** 2 - Wz[1:] @ Wz[1:])
    for dv in (np.array([-3.0, 1.0, 2.0, -0.5]), np.array([0.5, 1.0, 2.0, -0.5])):  # a < 0
        alpha = riccati_ipm._soc_step(v, dv)
        w = v + alpha * dv
        assert w[0] ** 2 - w[1:] @ w[1:] == pytest.approx(0.0, abs=1e-9) and w[0] >= 0
    rng = np.random.default_rng(1)
    for k in (1.5, 3.0):  # straight at the apex, with round-off: the step is 1/k, never inf
        for _ in range(200):
            alpha = riccati_ipm._soc_step(v, -k * v + 1e-13 * rng.normal(size=4))
            assert alpha == pytest.approx(1.0 / k, rel=1e-3)


def plans(lambda_obs: float) -> tuple:
    sc = RendezvousScenario()
    cvx = replace(RENDEZVOUS_SCVX, solver="CLARABEL", fallback_solvers=())
    native = Rendezvous(sc, default_envelope()).plan(lambda_obs)
    reference = Rendezvous(sc, default_envelope(), cvx).plan(lambda_obs)
    return native, reference


@pytest.mark.parametrize("lambda_obs", [0.0, 1.0])
def test_rendezvous_plans_equal_the_cvxpy_path(lambda_obs: float) -> None:
    """The default path solves with RICCATI alone and gives Clarabel's plan."""
    native, reference = plans(lambda_obs)
    assert {h["solver"] for h in native.scvx.history} == {RICCATI}
    assert native.converged and reference.converged
    assert abs(native.final_sun_angle_deg - reference.final_sun_angle_deg) <= 1e-3
    assert native.scvx.cost == pytest.approx(reference.scvx.cost, rel=1e-7)
    np.testing.assert_allclose(native.final_position, reference.final_position, atol=1e-4)


def test_native_subproblem_value_equals_cvxpy() -> None:
    """At the same parameters (a reference with max_range), RICCATI's value and inputs are the
    compiled cvxpy subproblem's: the constant, the scaling and both cone families agree."""
    rz = Rendezvous(RendezvousScenario(max_range=26.0), default_envelope())
    rz.plan(1.0)  # leaves the parameters of its last subproblem set
    solver = rz.solver_for(1.0)
    sol, status = solver._solve_native(solver.native_problem(solver._stage_cost()))
    problem = solver._problem("CLARABEL")
    problem.solve(solver="CLARABEL", tol_gap_abs=1e-10, tol_gap_rel=1e-10, tol_feas=1e-10)
    assert sol is not None, status
    assert sol.value == pytest.approx(problem.value, rel=1e-7, abs=1e-9)
    np.testing.assert_allclose(sol.Uh, solver.Uh.value, atol=1e-4)


def test_stage_cost_equals_the_cvxpy_cost() -> None:
    rz = Rendezvous(RendezvousScenario(), default_envelope())
    rng = np.random.default_rng(0)
    X, U = rng.normal(size=(rz.T + 1, 6)) * 10, rng.normal(size=(rz.T, 3)) * 0.1
    for lam, cvx, stage in ((2.0, rz._cost_cvx, rz._stage_cost), (0.0, rz._task_cvx,
                            rz._task_stage_cost)):  # fmt: skip
        rz.lambda_obs.value = lam
        expr, _ = cvx(cp.Constant(X), cp.Constant(U))
        assert stage().value(X, U) == pytest.approx(float(expr.value), rel=1e-12)


def test_fallback_takes_over_when_riccati_fails(monkeypatch: pytest.MonkeyPatch) -> None:
    real, kind = riccati.kernel()

    def failing(*args):
        X, U, S, mu, value, _, iterations = real(*args)
        return X, U, S, mu, value, riccati.NUMERICAL, iterations

    monkeypatch.setattr(riccati, "kernel", lambda: (failing, kind))
    plan = Rendezvous(RendezvousScenario(nodes=30, dt=10.0), default_envelope()).plan(1.0)
    assert plan.converged
    assert {h["solver"] for h in plan.scvx.history} == {"QOCO"}
    assert plan.scvx.history[0]["solver_failures"] == ["RICCATI: numerical failure"]


def test_riccati_alone_needs_a_stage_wise_cost() -> None:
    alone = replace(RENDEZVOUS_SCVX, fallback_solvers=())
    with pytest.raises(ValueError, match="^solver: RICCATI takes only"):
        Rendezvous(RendezvousScenario(bound_form="stacked"), default_envelope(), alone)


def test_max_range_plans_equal_the_cvxpy_path() -> None:
    """``max_range`` (the pipeline sets it to the measured range) stays on RICCATI."""
    sc = RendezvousScenario(max_range=26.0)
    cvx = replace(RENDEZVOUS_SCVX, solver="CLARABEL", fallback_solvers=())
    native = Rendezvous(sc, default_envelope()).plan(1.0)
    reference = Rendezvous(sc, default_envelope(), cvx).plan(1.0)
    assert {h["solver"] for h in native.scvx.history} == {RICCATI}
    assert native.scvx.cost == pytest.approx(reference.scvx.cost, rel=1e-7)
    assert np.linalg.norm(native.X[:, :3], axis=1).max() <= 26.0 + 1e-9


def test_the_ahead_of_time_build_agrees_with_the_jit_kernel_to_round_off() -> None:
    """Same kernel, compiled twice: equal to round-off, not always bit for bit. A JIT compile
    with numba's cache cold inlines the callees into ``solve`` and differs from the build by
    about 3e-8 relative on this instance (the build, and a JIT run from the cache the build
    filled, agree bit for bit)."""
    solve, kind = riccati.kernel()
    if kind != "ahead-of-time":
        pytest.skip("no ahead-of-time build of this source (setup.sh makes one)")
    d = instance(5)
    built = riccati.solve(d["A"], d["B"], d["x0"], d["Q"], d["q"], d["R"], d["lo"], d["hi"],
                          d["rho"], d["G"], d["g"], True, 2.0, cones(d, True, 1.2))  # fmt: skip
    jit = solve_native(d, True, 2.0, 1.2)
    *values, status, iterations = built
    assert (status, iterations) == jit[-2:]
    for a, b in zip(values, jit[:-2], strict=True):  # X, U, S, mu, obj
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-9)


def test_a_build_of_other_source_is_not_loaded(tmp_path, monkeypatch) -> None:
    edited = tmp_path / "riccati_ipm.py"
    edited.write_bytes(riccati.SOURCE.read_bytes() + b"# edited\n")
    name = riccati.build_name()
    monkeypatch.setattr(riccati, "SOURCE", edited)
    assert riccati.build_name() != name
    assert riccati.kernel.__wrapped__()[1] == "jit"


def test_only_old_builds_are_removed(tmp_path) -> None:
    """Only builds this command recorded, still holding the recorded bytes, regular files."""
    keep = tmp_path / "_riccati_aot_0123456789abcdef.cpython-311-x86_64-linux-gnu.so"
    old = tmp_path / "_riccati_aot_fedcba9876543210.cpython-311-x86_64-linux-gnu.so"
    unrecorded = tmp_path / "_riccati_aot_1111111111111111.so"  # a build's name, not ours
    replaced = tmp_path / "_riccati_aot_2222222222222222.so"  # recorded, then overwritten
    user = tmp_path / "mine.so"
    for f in (keep, old, unrecorded, replaced, user):
        f.write_text("x")
    link = tmp_path / "_riccati_aot_aaaaaaaaaaaaaaaa.so"
    link.symlink_to(user)
    digest = riccati_build.file_sha256(old)
    recorded = {f.name: digest for f in (keep, old, replaced, link)}
    (tmp_path / riccati_build.RECORD).write_text(json.dumps(recorded))
    replaced.write_text("a user's bytes")
    assert riccati_build.remove_old_builds(tmp_path, keep) == [old]
    assert keep.exists() and unrecorded.exists() and replaced.exists() and user.exists()
    assert link.is_symlink()


def test_a_recorded_name_with_a_path_removes_nothing_outside_the_directory(tmp_path) -> None:
    """A record naming ``../<build name>`` (edited, or of another tree) never reaches out."""
    builds, outside = tmp_path / "planner", tmp_path / "_riccati_aot_3333333333333333.so"
    builds.mkdir()
    outside.write_text("a user's file with a build's name")
    digest = riccati_build.file_sha256(outside)
    (builds / riccati_build.RECORD).write_text(json.dumps({f"../{outside.name}": digest}))
    assert riccati_build.remove_old_builds(builds, builds / "_riccati_aot_0.so") == []
    assert outside.exists()
