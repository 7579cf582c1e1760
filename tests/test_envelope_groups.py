"""Group-conditional calibration (range x Sun-angle cells) and the relative-gap fit weight."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from envelope.calibrated_fit import range_sun_groups
from envelope.conformal import calibrate, calibrate_groups
from envelope.fit_dataset import fit_dataset
from envelope.options import EnvelopeOptions
from envelope.synthetic import SunRangeSize, SyntheticMeasurements, grid_states


def _samples(scale: np.ndarray, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """``n`` exponential scores per state, state ``i`` scaled by ``scale[i]``."""
    rng = np.random.default_rng(seed)
    state = np.repeat(np.arange(scale.size), n)
    return state, scale[state] * rng.exponential(size=state.size)


def test_group_scale_covers_every_group() -> None:
    """One group's errors are 1.5 times the other's: the single scale under-covers it, the
    group-conditional scale (the larger group threshold) covers both on fresh samples."""
    M = 240
    group = (np.arange(M) >= 160).astype(int)  # 160 states in group 0, 80 in group 1
    scale = np.where(group == 1, 1.5, 1.0)
    state, norm = _samples(scale, 16, seed=0)
    lam0, cal = np.ones(M), np.arange(M)
    single = calibrate(lam0, cal, state, norm)
    both = calibrate_groups(lam0, cal, group, ["a", "b"], state, norm)
    assert [g["name"] for g in both.groups] == ["a", "b"] and both.n == M
    assert [g["n"] for g in both.groups] == [160, 80]
    assert both.value == max(g["value"] for g in both.groups) == both.groups[1]["value"]
    assert both.groups[0]["value"] < single.value < both.groups[1]["value"]
    fresh_state, fresh = _samples(scale, 200, seed=1)
    inside_single = fresh <= single.value
    inside_both = fresh <= both.value
    in_b = group[fresh_state] == 1
    assert inside_single[in_b].mean() < 0.93
    assert inside_both[in_b].mean() >= 0.94 and inside_both[~in_b].mean() >= 0.94
    assert both.to_dict()["groups"][1]["n"] == 80


def test_one_sample_per_state_is_drawn_per_state_not_per_position() -> None:
    """With ``samples="one"`` a state's pick depends on the seed and the state alone: the same
    pooled or within its cell, and two cells with identical sample patterns draw differently
    (they used to share the draw of their i-th state)."""
    from envelope.conformal import calibration_scores

    M, k = 60, 8
    state = np.repeat(np.arange(M), k)
    norm = np.tile(np.arange(1.0, k + 1.0), M)  # every state holds the samples 1..k in order
    lam0 = np.ones(M)
    pooled, _ = calibration_scores(lam0, np.arange(M), state, norm, "scale", "one", 3)
    a, _ = calibration_scores(lam0, np.arange(30), state, norm, "scale", "one", 3)
    b, _ = calibration_scores(lam0, np.arange(30, M), state, norm, "scale", "one", 3)
    assert np.array_equal(np.concatenate([a, b]), pooled)
    assert not np.array_equal(a, b)
    assert set(np.unique(pooled)) <= set(np.arange(1.0, k + 1.0))


def test_range_sun_cells_and_a_too_small_cell() -> None:
    r = np.array([10.0, 10.0, 17.5, 25.0, 25.0])
    sun = np.radians([30.0, 100.0, 150.0, 59.0, 179.0])
    code, names = range_sun_groups(r, sun, [15.0, 20.0], [60.0, 120.0])
    assert code.tolist() == [0, 1, 5, 6, 8]
    assert (
        names[0] == "range 0-15 m, Sun 0-60 deg" and names[8] == "range 20-inf m, Sun 120-180 deg"
    )
    # On an edge up to rounding (arccos noise): in the bin above it, whichever side the noise is.
    near = np.radians(np.array([90.0 - 1e-12, 90.0 + 1e-12, 60.0 - 1e-12]))
    assert range_sun_groups(np.full(3, 10.0), near, [15.0], [90.0])[0].tolist() == [1, 1, 0]
    one, only = range_sun_groups(r, sun, [], [])
    assert one.tolist() == [0] * 5 and only == ["range 0-inf m, Sun 0-180 deg"]
    # 30 states, 10 of them in group 1: too few for alpha = 0.05, named in the error.
    state, norm = _samples(np.ones(30), 4, seed=2)
    group = (np.arange(30) < 10).astype(int)
    with pytest.raises(ValueError, match="calibration group b: 10 calibration states are too few"):
        calibrate_groups(np.ones(30), np.arange(30), group, ["a", "b"], state, norm)
    with pytest.raises(ValueError, match="codes 0..1 do not index the 1 group names"):
        calibrate_groups(np.ones(30), np.arange(30), group, ["a"], state, norm)
    # A group without calibration states is recorded with n = 0 and no value.
    three = calibrate_groups(np.ones(30), np.arange(30), np.zeros(30), ["a", "b"], state, norm)
    assert three.groups[1] == {"name": "b", "n": 0, "value": None}
    assert three.value == three.groups[0]["value"]


@pytest.mark.parametrize(
    ("key", "edges", "message"),
    [
        ("calibration_sun_edges_deg", [120.0, 60.0], "must increase strictly inside \\(0, 180\\)"),
        ("calibration_sun_edges_deg", [0.0, 90.0], "must increase strictly inside \\(0, 180\\)"),
        ("calibration_range_edges_m", [-1.0], "must increase strictly inside \\(0, inf\\)"),
    ],
)
def test_bad_cell_edges_are_refused(key: str, edges: list[float], message: str) -> None:
    with pytest.raises(ValueError, match=f"{key} {message}"):
        EnvelopeOptions(**{key: edges})


@pytest.fixture(scope="module")
def sun_data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The non-convex Sun/range size on three shells (0.1-0.3 m near, 0.15-0.35 m far)."""
    X = grid_states(np.array([10.0, 17.5, 25.0]), 120, seed=4)
    out = tmp_path_factory.mktemp("sun_groups")
    return SyntheticMeasurements(X, SunRangeSize(), 24, "ball", seed=5).write(out)


def test_relative_weight_and_cells_through_the_dataset_fit(sun_data: Path) -> None:
    """``weight = "relative"`` fits the small sizes closer in relative terms than the uniform
    weight; the cells calibrate separately and the largest scale is used."""
    base = EnvelopeOptions(
        form="lsq",
        estimators=["quantile"],
        coords=["x0", "x1", "x2"],
        calibrate=True,
        compare=False,
        figures=False,
    )
    gaps = {}
    for weight in ("uniform", "relative"):
        fit = fit_dataset(sun_data, dataclasses.replace(base, weight=weight), "test")
        L = fit.sizes["quantile"]
        small = L <= np.quantile(L, 0.25)
        rel = fit.envelopes["quantile"](fit.X) / L - 1.0
        gaps[weight] = np.abs(rel[small] - np.median(rel)).mean()
    assert gaps["relative"] < gaps["uniform"]
    cells = dataclasses.replace(
        base, weight="relative", calibration_range_edges_m=[15.0], calibration_sun_edges_deg=[90.0]
    )
    cal = fit_dataset(sun_data, cells, "test").estimators["quantile"]["diagnostics"]["calibration"]
    assert len(cal["groups"]) == 4 and sum(g["n"] for g in cal["groups"]) == cal["n"]
    assert cal["value"] == max(g["value"] for g in cal["groups"])
