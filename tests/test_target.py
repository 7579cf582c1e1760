"""Target models: primitives JSON, OBJ and URDF meshes, keypoint files, units, keypoint choice,
validation, the content hash, and the refusal of a model trained on another target."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import time
from pathlib import Path

import numpy as np
import pytest

from eatraj.config import ConfigError, build, config_hash, to_dict
from perception.measure import MeasureTask
from perception.model_target import TARGET_FIELD, check_model_target
from perception.network import KeypointNet
from perception.weights import ModelInfo, read_info, save_weights
from render.mesh import choose_keypoints, point_triangle_distance, read_obj, read_urdf, urdf_meshes
from render.scene import SceneConfig
from render.target import DEFAULT_TARGET, STAMP_WINDOW_NS, load_target

REPO = Path(__file__).resolve().parents[1]
WING = REPO / "data" / "target" / "single_wing"
OBJ, KEYPOINTS = WING / "single_wing.obj", WING / "keypoints.json"


def test_default_target_hash_is_the_file_hash_and_default_configs_keep_their_hash() -> None:
    target = load_target()
    assert target.sha256 == hashlib.sha256(DEFAULT_TARGET.read_bytes()).hexdigest()
    assert "target" not in to_dict(SceneConfig())
    explicit = SceneConfig(target=DEFAULT_TARGET)
    assert to_dict(explicit)["target"] == str(DEFAULT_TARGET)
    assert config_hash(explicit) != config_hash(SceneConfig())
    assert explicit.load_target().sha256 == target.sha256


def test_obj_target_with_keypoints_file() -> None:
    target = load_target(OBJ, KEYPOINTS)
    assert [p.name for p in target.parts] == ["gold", "grey", "panel", "white"]
    assert target.parts[2].rgba == (0.12, 0.18, 0.5, 1.0)
    assert target.keypoint_names[:2] == ("bus_top_0", "bus_top_60")
    assert 2.7 < target.bounding_radius < 2.8
    tris = np.concatenate([p.mesh.triangles() for p in target.parts])
    assert point_triangle_distance(target.keypoints, tris).max() < 1e-6
    assert target.sha256 != load_target(OBJ).sha256  # the keypoints file enters the hash


def test_units_scale_the_mesh_and_keypoints(tmp_path: Path) -> None:
    obj = tmp_path / "wing_mm.obj"
    lines = []
    for line in OBJ.read_text().splitlines():
        if line.startswith("v "):
            x, y, z = (1000 * float(v) for v in line.split()[1:])
            line = f"v {x} {y} {z}"
        lines.append(line.replace("mtllib single_wing.mtl", ""))
    obj.write_text("\n".join(lines) + "\n")
    kp = json.loads(KEYPOINTS.read_text())
    for k in kp["keypoints"]:
        k["position"] = [1000 * v for v in k["position"]]
    (tmp_path / "kp_mm.json").write_text(json.dumps(kp))
    mm = load_target(obj, tmp_path / "kp_mm.json", units="mm")
    m = load_target(OBJ, KEYPOINTS)
    np.testing.assert_allclose(mm.keypoints, m.keypoints, atol=1e-9)
    assert mm.bounding_radius == pytest.approx(m.bounding_radius)
    with pytest.raises(ValueError, match="degenerate scale"):
        load_target(obj, tmp_path / "kp_mm.json", units="m")


def test_keypoints_chosen_on_the_hull_by_farthest_point_sampling() -> None:
    target = load_target(OBJ, keypoint_count=9)
    assert target.keypoints_chosen and target.keypoint_names == tuple(
        f"kp{k:02d}" for k in range(9)
    )
    vertices = np.concatenate([p.vertices() for p in target.parts])
    # Each chosen point is a mesh vertex; the first is the one farthest from the origin.
    gaps = np.linalg.norm(target.keypoints[:, None] - vertices[None], axis=2).min(axis=1)
    assert gaps.max() < 1e-9
    assert np.linalg.norm(target.keypoints[0]) == pytest.approx(
        np.linalg.norm(vertices, axis=1).max()
    )
    # Farthest-point order: each new point's distance to the chosen set never grows.
    d = [
        np.linalg.norm(target.keypoints[:k] - target.keypoints[k], axis=1).min()
        for k in range(1, 9)
    ]
    assert all(a >= b - 1e-12 for a, b in zip(d, d[1:], strict=False))
    np.testing.assert_array_equal(choose_keypoints(vertices, 9), target.keypoints)
    # Both wing tips are among them (the target's extreme corners).
    assert (target.keypoints[:, 1] > 2.7).sum() >= 2


def test_chosen_keypoints_written_reload_as_a_keypoints_file(tmp_path: Path) -> None:
    chosen = load_target(OBJ)
    (tmp_path / "keypoints.json").write_text(json.dumps(chosen.keypoints_json()))
    again = load_target(OBJ, tmp_path / "keypoints.json")
    np.testing.assert_allclose(again.keypoints, chosen.keypoints, atol=1e-9)
    assert again.keypoint_names == chosen.keypoint_names


def test_urdf_places_its_obj_meshes(tmp_path: Path) -> None:
    for name in ("single_wing.obj", "single_wing.mtl"):
        shutil.copy(WING / name, tmp_path / name)
    (tmp_path / "sat.urdf").write_text(
        '<robot name="sat"><link name="body"><visual><origin xyz="0 0 0.1" rpy="0 0 0"/>'
        '<geometry><mesh filename="single_wing.obj" scale="1 1 1"/></geometry></visual>'
        "</link></robot>"
    )
    kp = json.loads(KEYPOINTS.read_text())
    for k in kp["keypoints"]:
        k["position"][2] += 0.1
    (tmp_path / "kp.json").write_text(json.dumps(kp))
    urdf = load_target(tmp_path / "sat.urdf", tmp_path / "kp.json")
    obj = load_target(OBJ, KEYPOINTS)
    np.testing.assert_allclose(urdf.keypoints, obj.keypoints + [0, 0, 0.1], atol=1e-9)
    assert len(urdf.parts) == 4 and urdf.parts[0].rgba == obj.parts[0].rgba


def test_urdf_meshes_are_the_meshes_read_urdf_reads(tmp_path: Path) -> None:
    # One parser of a URDF's mesh names: the cache's side files (urdf_meshes) are the files the
    # load reads, not a collision mesh or a visual without a mesh; both refuse a non-OBJ mesh alike.
    for name in ("single_wing.obj", "single_wing.mtl"):
        shutil.copy(WING / name, tmp_path / name)
    urdf = tmp_path / "sat.urdf"
    urdf.write_text(
        '<robot name="sat"><link name="body"><visual><geometry><box size="1 1 1"/></geometry>'
        '</visual><collision><geometry><mesh filename="hull.stl"/></geometry></collision>'
        '<visual><geometry><mesh filename="file://single_wing.obj"/></geometry></visual>'
        "</link></robot>"
    )
    files: list[Path] = []
    groups = read_urdf(urdf, 1.0, files)
    assert urdf_meshes(urdf) == files == [tmp_path / "single_wing.obj"]
    assert {g.name.split(":")[0] for g in groups} == {"1"}
    urdf.write_text(urdf.read_text().replace("file://single_wing.obj", "wing.dae"))
    with pytest.raises(ValueError, match="visual 1: mesh 'wing.dae' is not an OBJ file") as a:
        urdf_meshes(urdf)
    with pytest.raises(ValueError) as b:
        read_urdf(urdf)
    assert str(a.value) == str(b.value)


def test_a_cached_load_reads_no_file_and_sees_a_changed_material(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    for name in ("single_wing.obj", "single_wing.mtl"):
        shutil.copy(WING / name, tmp_path / name)
    (tmp_path / "sat.urdf").write_text(
        '<robot name="sat"><link name="body"><visual>'
        '<geometry><mesh filename="single_wing.obj"/></geometry></visual></link></robot>'
    )
    settled = time.time_ns() - 2 * STAMP_WINDOW_NS  # files this old are versioned by a stat alone
    for f in tmp_path.iterdir():
        os.utime(f, ns=(settled, settled))
    first = {p: load_target(tmp_path / p, KEYPOINTS) for p in ("single_wing.obj", "sat.urdf")}

    def no_read(*args: object, **kwargs: object) -> None:
        raise AssertionError("a cached target was read again")

    with monkeypatch.context() as m:
        m.setattr(Path, "read_text", no_read)
        m.setattr(Path, "read_bytes", no_read)
        m.setattr("render.mesh.ET.parse", no_read)
        for p, target in first.items():
            assert load_target(tmp_path / p, KEYPOINTS) is target
    mtl = tmp_path / "single_wing.mtl"
    mtl.write_text(mtl.read_text().replace("Kd 0.850 0.620 0.220", "Kd 0.1 0.2 0.3"))
    for p, target in first.items():
        again = load_target(tmp_path / p, KEYPOINTS)
        assert again.sha256 != target.sha256
        assert {part.rgba[:3] for part in again.parts} >= {(0.1, 0.2, 0.3)}


def test_a_same_size_rewrite_within_a_timestamp_tick_is_seen(tmp_path: Path) -> None:
    # On a file system with coarse timestamps a rewrite soon after a load can keep the file's
    # modification time (restored here) and size: its content then tells the versions apart.
    for name in ("single_wing.obj", "single_wing.mtl", "keypoints.json"):
        shutil.copy(WING / name, tmp_path / name)
    kp = tmp_path / "keypoints.json"
    first = load_target(tmp_path / "single_wing.obj", kp)
    before = kp.stat()
    kp.write_text(kp.read_text().replace('"single-wing"', '"single-wang"'))
    os.utime(kp, ns=(before.st_atime_ns, before.st_mtime_ns))
    assert (kp.stat().st_mtime_ns, kp.stat().st_size) == (before.st_mtime_ns, before.st_size)
    assert load_target(tmp_path / "single_wing.obj", kp).sha256 != first.sha256


@pytest.mark.parametrize(
    ("files", "kwargs", "message"),
    [
        ({"t.stl": "solid x\n"}, {}, "unknown format '.stl'"),
        ({"t.obj": "v 0 0 0\nv 1 0 0\nv 0 1 0\n"}, {}, "has no faces"),
        ({"t.obj": "v 0 0 0\nf 1 2 3\n"}, {}, "missing vertex"),
        ({"t.json": '{"name": "x", "parts": [], "keypoints": []}'}, {}, "has no keypoints"),
        (
            {"t.obj": "COPY", "kp.json": '{"keypoints": [{"name": "a", "position": [0, 0, 9]}]}'},
            {"keypoints": "kp.json"},
            "at least 4 keypoints",
        ),
        ({"t.obj": "COPY"}, {"keypoints": "none.json"}, "keypoints file not found"),
        ({"t.obj": "COPY", "kp.json": "FAR"}, {"keypoints": "kp.json"}, "from the surface"),
        ({"t.obj": "COPY"}, {"units": "mm"}, "degenerate scale"),
        ({"t.obj": "COPY"}, {"units": "inch"}, "target_units 'inch'"),
        ({"t.urdf": "<robot><link/>"}, {}, "not valid URDF"),
    ],
)
def test_bad_targets_are_one_clear_line(
    tmp_path: Path, files: dict[str, str], kwargs: dict, message: str
) -> None:
    far = json.loads(KEYPOINTS.read_text())
    far["keypoints"][3]["position"] = [0.0, 0.0, 3.0]
    for name, text in files.items():
        text = OBJ.read_text() if text == "COPY" else text
        (tmp_path / name).write_text(json.dumps(far) if text == "FAR" else text)
    if "keypoints" in kwargs:
        kwargs = kwargs | {"keypoints": tmp_path / kwargs["keypoints"]}
    with pytest.raises(ValueError, match=message) as err:
        load_target(tmp_path / next(iter(files)), **kwargs)
    assert "\n" not in str(err.value)


def test_scene_config_validates_the_target_when_resolved() -> None:
    with pytest.raises(ConfigError, match="unknown format"):
        build(SceneConfig, {"target": "data/target/single_wing/single_wing.mtl"})
    scene = build(SceneConfig, {"target": str(OBJ), "target_keypoints": str(KEYPOINTS)})
    assert scene.load_target().name == "single_wing"


def _model(path: Path, target_sha256: str | None, names: tuple[str, ...]) -> Path:
    provenance = {} if target_sha256 is None else {TARGET_FIELD: target_sha256}
    save_weights(
        path, KeypointNet(len(names)), ModelInfo("keypoint-cnn-v1", names, (128, 128), provenance)
    )
    return path


def test_a_model_trained_on_one_target_is_refused_for_the_other(tmp_path: Path) -> None:
    default, wing = load_target(), load_target(OBJ, KEYPOINTS)
    sat_model = _model(tmp_path / "sat.safetensors", default.sha256, default.keypoint_names)
    wing_model = _model(tmp_path / "wing.safetensors", wing.sha256, wing.keypoint_names)
    legacy = _model(tmp_path / "legacy.safetensors", None, default.keypoint_names)
    states = np.array([[15.0, 0.0, 0.0, 0.0, 0.0, 0.0]])
    wing_scene = SceneConfig(target=OBJ, target_keypoints=KEYPOINTS)
    for model, scene in (
        (sat_model, wing_scene),
        (wing_model, SceneConfig()),
        (legacy, wing_scene),
    ):
        with pytest.raises(ValueError, match="trained on another target"):
            MeasureTask(str(model), scene).check_states(states)
    for model, target in ((sat_model, default), (wing_model, wing), (legacy, default)):
        check_model_target(model, read_info(model), target)
    MeasureTask(str(wing_model), wing_scene).check_states(states)


def test_shipped_models_record_the_default_target() -> None:
    for name in ("keypoint_cnn", "keypoint_cnn_dark"):
        info = read_info(REPO / "data" / "models" / f"{name}.safetensors")
        assert info.provenance.get(TARGET_FIELD) == load_target().sha256


def test_read_obj_fan_triangulates_polygons(tmp_path: Path) -> None:
    (tmp_path / "q.obj").write_text("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nf 1 2 3 4\nf -4 -3 -2\n")
    (group,) = read_obj(tmp_path / "q.obj")
    np.testing.assert_array_equal(group.faces, [[0, 1, 2], [0, 2, 3], [0, 1, 2]])
