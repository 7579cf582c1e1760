"""The target satellite asset: parts with materials, and the body-frame keypoints.

The model is data, shipped as ``data/target/target.json``: a box bus with a silver radiator on
its ``+x`` face, two solar arrays on yokes along ``+/-y``, and an antenna (mast and dish) on
``+z``, about 4.4 m across. Each part has its own material (colour and specular colour). The
keypoints are 11 body-frame points a CNN can learn (as in the SPEED target): the 8 bus corners,
the ``+x`` outer corner of each array tip and the centre of the dish face.

A target can also be a triangle mesh (``.obj``, or ``.urdf`` pointing at OBJ meshes; see
:mod:`render.mesh`) with a keypoints file (JSON: named body-frame points) and units (``m``,
``cm``, ``mm``); without a keypoints file the keypoints are chosen on the mesh's convex hull.
Loading validates the target (format, faces, scale, keypoints on the surface) with one clear
``ValueError`` line, and :attr:`Target.sha256` identifies it by content: the SHA-256 of the
target file alone for a primitives JSON file used as it is (the shipped default), otherwise of
every file read (target, meshes, materials, keypoints) with the units and keypoint count.

Notation: body frame ``B`` (origin at the bus centre); points ``P_B: [K, 3]`` in metres.
"""

from __future__ import annotations

import functools
import hashlib
import json
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from render.mesh import (
    MeshGroup,
    choose_keypoints,
    point_triangle_distance,
    read_obj,
    read_urdf,
    urdf_meshes,
)

DEFAULT_TARGET = Path(__file__).resolve().parent.parent / "data" / "target" / "target.json"
UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001}
"""Length units of a target's files and their scale to metres."""
FORMATS = (".json", ".obj", ".urdf")
"""Target file formats: primitives JSON, Wavefront OBJ mesh, URDF pointing at OBJ meshes."""
KEYPOINT_TOLERANCE_M = 0.02
"""Largest distance (m) of a given keypoint from a mesh target's surface."""
RADIUS_RANGE_M = (0.05, 100.0)
"""Plausible bounding radius (m) of a target; outside it the scale is taken as degenerate."""
DEFAULT_KEYPOINT_COUNT = 11
STAMP_WINDOW_NS = 2_000_000_000
"""A file's cached version is its modification time and size; one modified less than this long
ago (2 s, the coarsest common timestamp granularity) could change again within the same
timestamp tick at the same size, so its version also holds its content's SHA-256."""


@dataclass(frozen=True)
class Part:
    """One rigid part of the target: a primitive shape placed in the body frame.

    ``shape`` is ``"box"`` (``size = half extents [3]``), ``"cylinder"`` along body ``z``
    (``size = [radius, length]``) or ``"mesh"`` (``mesh``: triangles in the body frame,
    ``position`` zero); ``position: [3]`` in the body frame; ``rgba: [4]`` and ``specular: [3]``
    are its material.
    """

    name: str
    shape: str
    size: tuple[float, ...]
    position: tuple[float, float, float]
    rgba: tuple[float, float, float, float]
    specular: tuple[float, float, float]
    mesh: MeshGroup | None = None

    def vertices(self) -> np.ndarray:
        """Points bounding the part in the body frame, ``[V, 3]`` (box corners, cylinder rims)."""
        if self.mesh is not None:
            return self.mesh.vertices[np.unique(self.mesh.faces)]
        if self.shape == "box":
            signs = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)])
            return np.asarray(self.position) + signs * np.asarray(self.size)
        radius, length = self.size
        angles = np.linspace(0.0, 2.0 * np.pi, 16, endpoint=False)
        ring = np.stack([radius * np.cos(angles), radius * np.sin(angles)], axis=1)
        rims = [np.column_stack([ring, np.full(16, s * length / 2)]) for s in (-1, 1)]
        return np.asarray(self.position) + np.vstack(rims)


@dataclass(frozen=True)
class Target:
    """The target model: parts, keypoint names and keypoints ``P_B: [K, 3]`` (body frame, m).

    ``sha256`` identifies the target by content (module docstring); ``keypoints_chosen`` says
    the keypoints were chosen on the mesh (no keypoints file).
    """

    name: str
    parts: tuple[Part, ...]
    keypoint_names: tuple[str, ...]
    keypoints: np.ndarray
    sha256: str = ""
    keypoints_chosen: bool = False

    def keypoints_json(self) -> dict:
        """The keypoints as a keypoints file (``{"units": "m", "keypoints": [...]}``)."""
        return {
            "target": self.name,
            "target_sha256": self.sha256,
            "units": "m",
            "keypoints": [
                {"name": n, "position": [round(float(v), 9) for v in p]}
                for n, p in zip(self.keypoint_names, self.keypoints, strict=True)
            ],
        }

    @functools.cached_property
    def bounding_radius(self) -> float:
        """Radius of the smallest origin-centred sphere holding every part (m)."""
        return float(max(np.linalg.norm(p.vertices(), axis=1).max() for p in self.parts))


def _part(entry: dict) -> Part:
    shape = entry["shape"]
    if shape == "box":
        size = tuple(float(v) for v in entry["half_extents"])
    elif shape == "cylinder":
        size = (float(entry["radius"]), float(entry["length"]))
    else:
        raise ValueError(f"target part {entry['name']!r}: unknown shape {shape!r}")
    return Part(
        name=entry["name"],
        shape=shape,
        size=size,
        position=tuple(float(v) for v in entry["position"]),
        rgba=tuple(float(v) for v in entry["rgba"]),
        specular=tuple(float(v) for v in entry["specular"]),
    )


def _read_json(path: Path, what: str) -> dict:
    try:
        data = json.loads(Path(path).read_text())
    except FileNotFoundError as exc:
        raise ValueError(f"{what} not found: {path}") from exc
    except IsADirectoryError as exc:
        raise ValueError(f"{what} {path} is a directory, not a file") from exc
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"{what} {path} is not valid JSON: {exc}") from exc
    return data


def _keypoint_entries(data: object, path: Path) -> tuple[tuple[str, ...], np.ndarray]:
    """Names and positions ``[K, 3]`` of a ``keypoints`` list (a keypoints or target file)."""
    entries = data.get("keypoints") if isinstance(data, dict) else data
    try:
        names = tuple(str(k["name"]) for k in entries)
        points = np.array([k["position"] for k in entries], dtype=float)
    except (TypeError, KeyError, ValueError) as exc:
        raise ValueError(
            f'keypoints in {path}: need a list of {{"name": ..., "position": [x, y, z]}}'
        ) from exc
    if points.ndim != 2 or points.shape[0] < 4 or points.shape[1] != 3:
        raise ValueError(f"keypoints in {path}: need at least 4 keypoints with 3 coordinates")
    if not np.isfinite(points).all():
        raise ValueError(f"keypoints in {path}: coordinates must be finite")
    if len(set(names)) != len(names):
        raise ValueError(f"keypoints in {path}: names must be distinct")
    return names, points


def _primitive_parts(data: dict, path: Path, scale: float) -> tuple[Part, ...]:
    try:
        parts = tuple(_part(p) for p in data["parts"])
    except (TypeError, KeyError) as exc:
        raise ValueError(
            f"target model {path}: malformed parts ({exc!r} missing or wrong)"
        ) from exc
    return tuple(
        Part(
            p.name,
            p.shape,
            tuple(v * scale for v in p.size),
            tuple(v * scale for v in p.position),
            p.rgba,
            p.specular,
        )
        for p in parts
    )


def _mesh_parts(groups: list[MeshGroup]) -> tuple[Part, ...]:
    return tuple(
        Part(g.name, "mesh", (), (0.0, 0.0, 0.0), tuple(g.rgba), tuple(g.specular), g)
        for g in groups
    )


def _files_digest(files: list[Path], extra: dict) -> str:
    h = hashlib.sha256(b"eatraj-target/1\n")
    for f in files:
        h.update(hashlib.sha256(Path(f).read_bytes()).hexdigest().encode() + b"\n")
    h.update(json.dumps(extra, sort_keys=True).encode())
    return h.hexdigest()


def _check_keypoints(points: np.ndarray, parts: tuple[Part, ...], path: Path, src: Path) -> None:
    """Refuse coplanar keypoints, and keypoints off a mesh target's surface."""
    centred = points - points.mean(axis=0)
    if np.linalg.svd(centred, compute_uv=False)[2] <= 1e-6 * max(1e-12, np.abs(centred).max()):
        raise ValueError(f"keypoints in {src} are coplanar; PnP needs points spanning 3D")
    meshes = [p.mesh.triangles() for p in parts if p.mesh is not None]
    if not meshes:
        return
    dist = point_triangle_distance(points, np.concatenate(meshes))
    far = int(np.argmax(dist))
    if dist[far] > KEYPOINT_TOLERANCE_M:
        raise ValueError(
            f"keypoint {far} of {src} is {dist[far]:.3g} m from the surface of {path} (tolerance "
            f"{KEYPOINT_TOLERANCE_M} m); check its coordinates and target_units"
        )


def _load(path: Path, keypoints: Path | None, units: str, count: int) -> Target:
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in FORMATS:
        raise ValueError(
            f"target {path}: unknown format {path.suffix or '(no suffix)'!r} (give a primitives "
            ".json, a mesh .obj or a .urdf pointing at .obj meshes)"
        )
    if units not in UNITS:
        raise ValueError(f"target_units {units!r} is not one of m, cm, mm")
    if not path.is_file():
        raise ValueError(f"target model file not found: {path}")
    scale = UNITS[units]
    files = [path]
    if suffix == ".json":
        data = _read_json(path, "target model file")
        if not isinstance(data, dict):
            raise ValueError(f"target model {path}: expected a JSON object with parts")
        file_units = data.get("units", "m")
        if file_units not in UNITS:
            raise ValueError(f"target model {path}: units {file_units!r} is not one of m, cm, mm")
        parts = _primitive_parts(data, path, UNITS[file_units])
        name = str(data.get("name", path.stem))
        own = None if keypoints is not None else data
        if own is not None and not own.get("keypoints"):
            raise ValueError(
                f"target model {path} has no keypoints; add them or give target_keypoints"
            )
        if own is not None:
            scale = UNITS[file_units]
    else:
        groups = read_obj(path, scale) if suffix == ".obj" else read_urdf(path, scale, files)
        if suffix == ".obj":
            files += [f for f in _mtl_files(path) if f.is_file()]
        else:
            files += [m for f in files[1:] for m in _mtl_files(f) if m.is_file()]
        parts, name, own = _mesh_parts(groups), path.stem, None
    vertices = [p.vertices() for p in parts]  # [V_i, 3] per part
    chosen = False
    if own is not None:
        names, points = _keypoint_entries(own, path)
        points = points * scale
        src = path
    elif keypoints is not None:
        kdata = _read_json(Path(keypoints), "keypoints file")
        names, points = _keypoint_entries(kdata, Path(keypoints))
        points = points * scale
        files.append(Path(keypoints))
        src = Path(keypoints)
    else:
        if suffix == ".json":
            raise ValueError(f"target model {path} has no keypoints")
        points = choose_keypoints(np.concatenate(vertices), count)
        names = tuple(f"kp{k:02d}" for k in range(count))
        chosen, src = True, path
    radius = float(max(np.linalg.norm(v, axis=1).max() for v in vertices))
    lo, hi = RADIUS_RANGE_M
    if not lo <= radius <= hi:
        raise ValueError(
            f"target {path} spans {radius:.3g} m from its origin in units {units!r}: degenerate "
            f"scale (expected {lo}..{hi} m; check target_units)"
        )
    _check_keypoints(points, parts, path, src)
    points.setflags(write=False)
    plain = suffix == ".json" and keypoints is None and file_units == "m" and units == "m"
    digest = (
        hashlib.sha256(path.read_bytes()).hexdigest()
        if plain
        else _files_digest(files, {"units": units, "keypoint_count": count if chosen else None})
    )
    return Target(name, parts, tuple(names), points, digest, chosen)


def _mtl_files(path: Path) -> list[Path]:
    """The material files an OBJ file names (``mtllib``)."""
    out = []
    for line in Path(path).read_text(errors="replace").splitlines():
        tokens = line.split()
        if len(tokens) > 1 and tokens[0] == "mtllib":
            out.append(Path(path).parent / " ".join(tokens[1:]))
    return out


@functools.lru_cache(maxsize=16)
def _load_cached(path: str, keypoints: str | None, units: str, count: int, stamp: tuple) -> Target:
    return _load(Path(path), None if keypoints is None else Path(keypoints), units, count)


def _versions() -> Callable[[Path], tuple | None]:
    """A file's version for one load (:func:`_file_stamp` at one ``now``), memoized so that a
    file the key names twice (a URDF, its meshes) is stat'ed, or hashed, once per load."""
    now = time.time_ns()
    return functools.cache(lambda path: _file_stamp(path, now))


def _file_stamp(path: Path, now: int) -> tuple | None:
    """The version of a file: ``(mtime_ns, size)``, and the SHA-256 of its content for a file
    modified less than :data:`STAMP_WINDOW_NS` before ``now`` (``None``: no file)."""
    try:
        st = path.stat()
    except OSError:
        return None
    if now - st.st_mtime_ns >= STAMP_WINDOW_NS:
        return st.st_mtime_ns, st.st_size
    try:
        return st.st_mtime_ns, st.st_size, hashlib.sha256(path.read_bytes()).hexdigest()
    except OSError:
        return st.st_mtime_ns, st.st_size


def load_target(
    path: Path = DEFAULT_TARGET,
    keypoints: Path | None = None,
    units: str = "m",
    keypoint_count: int = DEFAULT_KEYPOINT_COUNT,
) -> Target:
    """Load and validate a target: a primitives JSON file (see ``data/target/target.json``), an
    OBJ mesh or a URDF file, with an optional keypoints file (JSON) and the files' units.

    Without a keypoints file a mesh target gets ``keypoint_count`` keypoints chosen on its
    convex hull (:func:`render.mesh.choose_keypoints`). Results are cached per file contents.

    Raises
    ------
    ValueError
        One line: a missing file, an unknown format, malformed JSON, OBJ or URDF, a mesh
        without faces, no keypoints (or fewer than 4, or coplanar), a keypoint farther than
        :data:`KEYPOINT_TOLERANCE_M` from a mesh's surface, or a degenerate scale.
    """
    if not 4 <= keypoint_count <= 64:
        raise ValueError(f"target_keypoint_count must be in 4..64, got {keypoint_count}")
    kp = None if keypoints is None else str(keypoints)
    version = _versions()
    files = [Path(path), None if kp is None else Path(kp), *_side_files(Path(path), version)]
    stamp = tuple(None if f is None else version(f) for f in files)
    return _load_cached(str(path), kp, units, keypoint_count, stamp)


def _side_files(path: Path, version: Callable[[Path], tuple | None]) -> list[Path]:
    """Files a target reads besides itself that can change (materials; a URDF's meshes and
    their materials), each file's list read once per ``version`` of it (:func:`_named_files`)."""
    if path.suffix.lower() == ".obj":
        return _named(path, version)
    if path.suffix.lower() == ".urdf":
        meshes = _named(path, version)
        return meshes + [m for f in meshes if f.is_file() for m in _named(f, version)]
    return []


def _named(path: Path, version: Callable[[Path], tuple | None]) -> list[Path]:
    """The files ``path`` names (:func:`_named_files` of its current ``version``)."""
    return list(_named_files(str(path), version(path)))


@functools.lru_cache(maxsize=64)
def _named_files(path: str, stamp: tuple | None) -> tuple[Path, ...]:
    """The material files an OBJ file names, or the meshes of a URDF file's visuals
    (:func:`render.mesh.urdf_meshes`); ``()`` for a file that cannot be read or is refused (the
    load then says why). Cached per ``stamp``, the file's version (:func:`_file_stamp`), so
    that a load whose files did not change reads none of them."""
    file = Path(path)
    try:
        return tuple(urdf_meshes(file) if file.suffix.lower() == ".urdf" else _mtl_files(file))
    except (OSError, ValueError):
        return ()
