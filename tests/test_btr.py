"""Algorithm 1 on the Dubins car: the must-shows of the planner-core issue."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from planner.btr import TrustRegionSubproblem, btr
from planner.dubins_plan import nominal, sweep
from planner.dubins_scenario import DubinsScenario

GAMMAS = [0.0, 5.0, 10.0, 15.0]


@pytest.fixture(scope="module")
def result():
    sc = DubinsScenario()
    Xbar, Ubar, _, runs, _ = sweep(sc, GAMMAS, rollouts=10_000, seed=0)
    return sc, Xbar, Ubar, runs


def test_bound_never_decreases_and_grows_with_gamma(result) -> None:
    _, _, _, runs = result
    for r in runs:
        hist = r.btr.D_lower_history
        assert np.all(np.diff(hist) >= -1e-12), r.btr.gamma
        assert r.btr.converged
        assert r.btr.D_lower == pytest.approx(hist[-1])
    D = [r.btr.D_lower for r in runs]
    assert np.all(np.diff(D) >= 0) and D[-1] > D[0] > 0


def test_exploration_bound_and_goal_hold(result) -> None:
    sc, Xbar, Ubar, runs = result
    np.testing.assert_allclose(runs[0].btr.X, Xbar, atol=1e-9)  # gamma = 0 is the nominal
    for r, gamma in zip(runs, GAMMAS, strict=True):
        dev = np.linalg.norm(r.btr.X - Xbar, axis=1)
        assert np.all(dev <= gamma + 1e-6)  # at every node
        assert dev.sum() <= gamma + 1e-6  # the total deviation bound
        assert np.linalg.norm(r.btr.X[-1] - Xbar[-1]) <= sc.btr.terminal_tol
        np.testing.assert_allclose(r.btr.X, sc.model().rollout(sc.x0, r.btr.U), atol=1e-12)
    assert runs[-1].btr.total_deviation > 0.9 * GAMMAS[-1]  # the bound is active


def test_largest_gamma_beats_the_nominal_in_monte_carlo(result) -> None:
    _, _, _, runs = result
    nominal_mc, best = runs[0].mc, runs[-1].mc
    assert nominal_mc.rollouts == best.rollouts == 10_000
    assert best.mean_integrated_error < nominal_mc.mean_integrated_error
    assert best.max_error < nominal_mc.max_error
    assert best.final_cov_trace < nominal_mc.final_cov_trace


def test_bad_gamma_and_infeasible_subproblem_name_the_problem() -> None:
    sc = DubinsScenario(T=20)
    Xbar, Ubar, _ = nominal(sc)
    model, sensor = sc.model(), sc.sensor()
    sub = TrustRegionSubproblem(model, sensor, sc.T, sc.bounds(), sc.btr)
    assert sub.problem.is_dpp()
    with pytest.raises(ValueError, match="gamma"):
        btr(model, sensor, Xbar, Ubar, -1.0, sc.btr, sub, sc.bounds())
    # boxes that the nominal's first node already breaks: every solver reports infeasible
    tight = dataclasses.replace(sc.bounds(), x_hi=np.array([0.5, 0.5, np.inf, 1, 1, 1.5]))
    sub = TrustRegionSubproblem(model, sensor, sc.T, tight, sc.btr)
    with pytest.raises(RuntimeError, match=r"BTR iteration 1: .*CLARABEL: infeasible.*SCS"):
        btr(model, sensor, Xbar, Ubar, 5.0, sc.btr, sub, tight)
