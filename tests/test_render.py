"""Scene tests: determinism, randomization, Sun-angle shading, keypoint projection and visibility."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from render.camera import hill_position_from_camera, look_at, project
from render.grids import GridConfig, spherical_grid, states_from_grid
from render.lights import Sun
from render.randomization import CameraNoise, EarthBackground, sample_seed
from render.scene import Scene, SceneConfig
from render.target import Part, Target, load_target

CLEAN = dict(
    earth=EarthBackground(probability=0.0),
    noise=CameraNoise(full_well=1e12, read_noise=0.0, exposure=(1.0, 1.0)),
)


@pytest.fixture(scope="module")
def scene() -> Scene:
    s = Scene(SceneConfig())
    yield s
    s.close()


@pytest.fixture(scope="module")
def clean_scene() -> Scene:
    s = Scene(SceneConfig(**CLEAN))
    yield s
    s.close()


X = np.array([-12.0, 4.0, 3.0, 0.01, 0.0, -0.02])
Q = np.array([0.2, -0.3, 0.1, 0.9]) / np.linalg.norm([0.2, -0.3, 0.1, 0.9])


def test_same_seed_same_pixels_other_seed_changes_everything(scene: Scene) -> None:
    a, b = scene.render(X, seed=11), scene.render(X, seed=11)
    np.testing.assert_array_equal(a.image, b.image)
    np.testing.assert_array_equal(a.keypoints_px, b.keypoints_px)
    c = scene.render(X, seed=12)
    assert not np.allclose(a.q_target, c.q_target)
    assert abs(np.linalg.norm(c.q_target) - 1) < 1e-12 and c.q_target[3] >= 0
    # Noise alone: fixed attitude, no Earth, two seeds.
    no_earth = Scene(SceneConfig(earth=EarthBackground(probability=0.0)))
    n1, n2 = (no_earth.render(X, seed=k, attitude=Q).image for k in (1, 2))
    no_earth.close()
    diff = n1.astype(int) - n2.astype(int)
    assert np.count_nonzero(diff) > 0.3 * diff.size
    # Background alone: Earth always present, no noise, fixed attitude.
    earth = Scene(SceneConfig(earth=EarthBackground(probability=1.0), noise=CLEAN["noise"]))
    e1, e2 = (earth.render(X, seed=k, attitude=Q) for k in (1, 2))
    earth.close()
    assert e1.earth and e2.earth
    np.testing.assert_array_equal(e1.image[e1.mask], e2.image[e2.mask])
    assert np.abs(e1.image.astype(int) - e2.image.astype(int))[~e1.mask].sum() > 1000
    presence = [scene.render(X, seed=sample_seed(0, 0, k)).earth for k in range(40)]
    assert 5 < sum(presence) < 35


def test_sun_behind_camera_is_much_brighter_than_sun_ahead(clean_scene: Scene) -> None:
    sun = clean_scene.config.sun
    lit = 15.0 * np.array([-1.0, 0.05, 0.05])
    ahead = 15.0 * np.array([math.cos(math.radians(30)), math.sin(math.radians(30)), 0.0])
    assert math.degrees(sun.sun_angle(lit)) < 5
    assert abs(math.degrees(sun.sun_angle(ahead)) - 150) < 1e-9
    rng = np.random.default_rng(3)
    ratios = []
    for _ in range(5):
        q = rng.standard_normal(4)
        q /= np.linalg.norm(q)
        bright, dark = (clean_scene.render(p, seed=0, attitude=q) for p in (lit, ahead))
        ratios.append(bright.image[bright.mask].mean() / dark.image[dark.mask].mean())
    assert min(ratios) > 2.5, ratios


def _keypoints_on_mask(scene: Scene, min_mask_px: int = 0) -> tuple[int, int]:
    """Render 9 views (10-35 m) and check that every keypoint the ray test calls visible
    falls on target pixels (within 1 px; each mask has more than ``min_mask_px`` pixels);
    returns the in-view keypoints on the mask and all in-view keypoints."""
    states = spherical_grid([10.0, 20.0, 35.0], np.radians([30.0, 160.0, 250.0]), [0.4])
    hits, n_in_view = 0, 0
    for i, x in enumerate(states):
        s = scene.render(x, seed=i)
        assert s.mask.sum() > min_mask_px
        padded = np.pad(s.mask, 1)
        for (u, v), in_view, vis in zip(s.keypoints_px, s.in_view, s.visible, strict=True):
            r, c = int(round(v)) + 1, int(round(u)) + 1
            on_target = bool(padded[r - 1 : r + 2, c - 1 : c + 2].any())
            assert on_target or not vis
            n_in_view += bool(in_view)
            hits += bool(in_view and on_target)
    return hits, n_in_view


def test_visible_keypoints_land_on_the_target_mask(scene: Scene) -> None:
    """Keypoints that pass the ray test fall on rendered target pixels (within 1 px)."""
    hits, n_in_view = _keypoints_on_mask(scene)
    assert n_in_view > 40
    assert hits >= 0.9 * n_in_view, (hits, n_in_view)  # misses: sub-pixel slivers at 35 m


SINGLE_WING = dict(
    target=Path("data/target/single_wing/single_wing.obj"),
    target_keypoints=Path("data/target/single_wing/keypoints.json"),
)


def test_mesh_target_keypoints_land_on_its_mask() -> None:
    """The OBJ example target renders, and its keypoints that pass the ray test fall on its
    rendered pixels (within 1 px); a top view shows the top hexagon corners, not the bottom."""
    sc = Scene(SceneConfig(**SINGLE_WING))
    assert sc.target.keypoint_names[0] == "bus_top_0" and len(sc.target.parts) == 4
    hits, n_in_view = _keypoints_on_mask(sc, min_mask_px=50)
    top = sc.render(np.array([0.1, 0.1, 15.0]), seed=0, attitude=np.array([0, 0, 0, 1.0]))
    sc.close()
    assert n_in_view > 40
    assert hits >= 0.9 * n_in_view, (hits, n_in_view)
    vis = dict(zip(sc.target.keypoint_names, top.visible, strict=True))
    assert all(vis[f"bus_top_{a}"] for a in range(0, 360, 60))
    assert not any(vis[f"bus_bottom_{a}"] for a in (0, 120, 240))


@pytest.mark.parametrize("supersample", [1, 2])
def test_projection_matches_rendered_pixels_to_subpixel(supersample: int) -> None:
    """Flat squares facing the camera: the image centroid is the projected centre (K is exact)."""
    rng = np.random.default_rng(1)
    errors = []
    for _ in range(12):
        centre = (0.0, *rng.uniform(-1.5, 1.5, 2))
        half = rng.uniform(0.25, 0.5)
        part = Part("plate", "box", (0.0005, half, 0.8 * half), centre, (1, 1, 1, 1), (0, 0, 0))
        target = Target("plate", (part,), ("c",) * 4, np.array([centre] * 4))
        sc = Scene(SceneConfig(**CLEAN, supersample=supersample), target)
        s = sc.render(np.array([-12.0, 0.0, 0.0]), seed=0, attitude=np.array([0, 0, 0, 1.0]))
        sc.close()
        weight = s.image[..., 0].astype(float)
        rows, cols = np.mgrid[: weight.shape[0], : weight.shape[1]]
        centroid = [(weight * cols).sum() / weight.sum(), (weight * rows).sum() / weight.sum()]
        errors.append(np.array(centroid) - s.keypoints_px[0])
    bias = np.mean(errors, axis=0)
    assert np.all(np.abs(bias) < 0.15), bias


def test_self_occluded_keypoints_are_not_visible(clean_scene: Scene) -> None:
    top = clean_scene.render(np.array([0.1, 0.1, 15.0]), seed=0, attitude=np.array([0, 0, 0, 1.0]))
    names = load_target().keypoint_names
    vis = dict(zip(names, top.visible, strict=True))
    assert all(vis[n] for n in names if n.startswith("bus") and n.endswith("+z"))
    assert not any(vis[n] for n in names if n.startswith("bus") and n.endswith("-z"))
    assert vis["antenna_tip"]


def test_look_at_rule_and_projection() -> None:
    for p in ([-10.0, 2.0, 1.0], [0.0, 0.0, 20.0], [0.0, 0.0, -20.0], [1e-3, 0.0, 12.0]):
        R = look_at(np.array(p))
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) > 0
        np.testing.assert_allclose(R[2], -np.array(p) / np.linalg.norm(p), atol=1e-12)
    R = look_at(np.array([-10.0, 0.0, 0.0]))
    np.testing.assert_allclose(R[1], [0.0, 0.0, -1.0], atol=1e-12)  # image down = Hill -z
    K = SceneConfig().camera.K
    uv, depth = project(np.zeros((1, 3)), R, np.array([-10.0, 0.0, 0.0]), K)
    np.testing.assert_allclose(uv[0], [63.5, 63.5])
    assert depth[0] == pytest.approx(10.0)
    with pytest.raises(ValueError, match="centre"):
        look_at(np.zeros(3))
    p = np.array([7.0, 20.0, 10.0])
    R = look_at(p)
    np.testing.assert_allclose(hill_position_from_camera(R @ (0 - p), R), p, atol=1e-12)


def test_target_size_in_image_over_the_operating_ranges() -> None:
    cam = SceneConfig().camera
    target = load_target()
    assert len(target.keypoints) == 11
    span = 2 * target.bounding_radius
    assert span * cam.focal_px / 10.0 < cam.width  # fits at the keep-out radius
    assert span * cam.focal_px / 40.0 >= 20  # still at least 20 px at 40 m


def test_grids_and_sun_angle() -> None:
    g = spherical_grid([10.0, 20.0], np.radians([0.0, 180.0]), [0.0], vx=[0.0, 0.1])
    assert g.shape == (8, 6)
    np.testing.assert_allclose(g[0], [10, 0, 0, 0, 0, 0], atol=1e-12)
    np.testing.assert_allclose(g[1], [10, 0, 0, 0.1, 0, 0], atol=1e-12)
    angles = Sun().sun_angle(g[:, :3])
    np.testing.assert_allclose(angles[:4], [np.pi, np.pi, 0, 0], atol=1e-7)
    with pytest.raises(ValueError, match="zero states"):
        states_from_grid(GridConfig(range_m=[]))
    with pytest.raises(ValueError, match="6 values"):
        states_from_grid(GridConfig(kind="list", states=[[1.0, 2.0]]))
    cart = states_from_grid(GridConfig(kind="cartesian", x_m=[-10.0], y_m=[0.0, 5.0], z_m=[1.0]))
    np.testing.assert_allclose(cart[:, 1], [0.0, 5.0])
