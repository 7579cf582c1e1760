"""Triangle-mesh targets: reading OBJ and URDF files, surface distance, keypoint choice.

A mesh target is a list of :class:`MeshGroup` (triangles of one material) in the body frame
``B``: ``vertices: [V, 3]`` (metres, after the units' scale), ``faces: [F, 3]`` (vertex
indices). An OBJ file gives one group per material (``usemtl``; colours from the ``mtllib``'s
``Kd``, ``Ks`` and ``d``); a URDF file gives the OBJ meshes of its links' ``<visual>`` elements,
placed by their ``<origin xyz rpy>`` and ``<mesh scale>`` (every link is rigidly attached: the
target is one rigid body) and coloured by their ``<material><color rgba>``.

Keypoint choice (no keypoints file): salient corners by farthest-point sampling on the convex
hull's vertices: start at the hull vertex farthest from the body origin, then repeatedly add the
hull vertex farthest (Euclidean) from those chosen so far, ``K`` times. Hull vertices are the
corners a silhouette shows; farthest-point sampling spreads them over the whole extent, which is
what PnP needs (a wide, non-planar point set).
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np

DEFAULT_RGBA = (0.7, 0.7, 0.7, 1.0)
DEFAULT_SPECULAR = (0.3, 0.3, 0.3)


@dataclass(frozen=True, eq=False)
class MeshGroup:
    """Triangles of one material: ``vertices: [V, 3]`` (body frame, m), ``faces: [F, 3]``."""

    name: str
    vertices: np.ndarray
    faces: np.ndarray
    rgba: tuple[float, float, float, float] = DEFAULT_RGBA
    specular: tuple[float, float, float] = DEFAULT_SPECULAR

    def triangles(self) -> np.ndarray:
        """Corner points of every face, ``[F, 3, 3]``."""
        return self.vertices[self.faces]


def _floats(tokens: list[str], n: int, where: str) -> list[float]:
    try:
        values = [float(t) for t in tokens[:n]]
    except ValueError as exc:
        raise ValueError(f"{where}: not a number ({exc})") from exc
    if len(values) < n or not all(math.isfinite(v) for v in values):
        raise ValueError(f"{where}: need {n} finite numbers")
    return values


def read_mtl(path: Path) -> dict[str, tuple[tuple[float, ...], tuple[float, ...]]]:
    """Materials of an MTL file: name -> (rgba ``[4]``, specular ``[3]``)."""
    materials: dict[str, list] = {}
    current = None
    for n, line in enumerate(Path(path).read_text(errors="replace").splitlines(), 1):
        tokens = line.split()
        if not tokens or tokens[0].startswith("#"):
            continue
        where = f"{path} line {n}"
        if tokens[0] == "newmtl" and len(tokens) > 1:
            current = materials.setdefault(tokens[1], [list(DEFAULT_RGBA), list(DEFAULT_SPECULAR)])
        elif current is not None and tokens[0] == "Kd":
            current[0][:3] = _floats(tokens[1:], 3, where)
        elif current is not None and tokens[0] == "Ks":
            current[1] = _floats(tokens[1:], 3, where)
        elif current is not None and tokens[0] == "d":
            current[0][3] = _floats(tokens[1:], 1, where)[0]
    return {k: (tuple(v[0]), tuple(v[1])) for k, v in materials.items()}


def read_obj(path: Path, scale: np.ndarray | float = 1.0) -> list[MeshGroup]:
    """The triangles of a Wavefront OBJ file, one :class:`MeshGroup` per material.

    Polygons are fan-triangulated; negative (relative) indices are accepted. ``scale`` (scalar
    or ``[3]``) multiplies the vertex coordinates.

    Raises
    ------
    ValueError
        If the file cannot be read, a line is malformed, an index is out of range, or the file
        has no faces.
    """
    path = Path(path)
    try:
        text = path.read_text(errors="replace")
    except OSError as exc:
        raise ValueError(f"target mesh {path} cannot be read: {exc.strerror or exc}") from exc
    vertices: list[list[float]] = []
    faces: dict[str, list[list[int]]] = {}
    materials: dict[str, tuple] = {}
    current = "default"
    for n, line in enumerate(text.splitlines(), 1):
        tokens = line.split()
        if not tokens:
            continue
        where = f"target mesh {path} line {n}"
        if tokens[0] == "v":
            vertices.append(_floats(tokens[1:], 3, where))
        elif tokens[0] == "f":
            try:
                idx = [int(t.split("/")[0]) for t in tokens[1:]]
            except ValueError as exc:
                raise ValueError(f"{where}: malformed face") from exc
            idx = [i - 1 if i > 0 else len(vertices) + i for i in idx]
            if len(idx) < 3 or not all(0 <= i < len(vertices) for i in idx):
                raise ValueError(f"{where}: face with a missing vertex or fewer than 3 corners")
            fan = zip(idx[1:-1], idx[2:], strict=True)
            faces.setdefault(current, []).extend([idx[0], a, b] for a, b in fan)
        elif tokens[0] == "usemtl" and len(tokens) > 1:
            current = tokens[1]
        elif tokens[0] == "mtllib" and len(tokens) > 1:
            mtl = path.parent / " ".join(tokens[1:])
            if mtl.is_file():
                materials.update(read_mtl(mtl))
    if not any(faces.values()):
        raise ValueError(f"target mesh {path} has no faces (a triangle mesh is needed)")
    v = np.asarray(vertices, dtype=float) * np.asarray(scale, dtype=float)
    groups = []
    for name, tris in faces.items():
        rgba, specular = materials.get(name, (DEFAULT_RGBA, DEFAULT_SPECULAR))
        groups.append(MeshGroup(name, v, np.asarray(tris, dtype=np.int64), rgba, specular))
    return groups


def _rpy_matrix(rpy: list[float]) -> np.ndarray:
    """URDF fixed-axis roll-pitch-yaw rotation ``[3, 3]`` (``Rz(yaw) Ry(pitch) Rx(roll)``)."""
    r, p, y = rpy
    cr, sr, cp, sp = math.cos(r), math.sin(r), math.cos(p), math.sin(p)
    cy, sy = math.cos(y), math.sin(y)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def _vector(text: str | None, n: int, default: list[float], where: str) -> list[float]:
    return default if text is None else _floats(text.split(), n, where)


def _urdf_root(path: Path) -> ET.Element:
    try:
        return ET.parse(path).getroot()
    except ET.ParseError as exc:
        raise ValueError(f"target {path} is not valid URDF (XML): {exc}") from exc


class _MeshVisual(NamedTuple):
    """A URDF ``<visual>`` with a ``<geometry><mesh>``: its position ``index`` among the file's
    visuals, ``where`` (the prefix of its error lines), the elements, and the OBJ ``file`` the
    mesh names (relative to the URDF file, ``file://`` dropped)."""

    index: int
    where: str
    visual: ET.Element
    mesh: ET.Element
    file: Path


def _mesh_visuals(root: ET.Element, path: Path) -> Iterator[_MeshVisual]:
    """The mesh visuals of the URDF tree ``root`` (read from ``path``), in order.

    Raises
    ------
    ValueError
        When it reaches a visual whose mesh is not an OBJ file.
    """
    for k, visual in enumerate(root.iter("visual")):
        mesh = visual.find("geometry/mesh")
        if mesh is None:
            continue
        where = f"target {path} visual {k}"
        name = mesh.get("filename", "").removeprefix("file://")
        file = path.parent / name
        if file.suffix.lower() != ".obj":
            raise ValueError(f"{where}: mesh {name!r} is not an OBJ file (give .obj meshes)")
        yield _MeshVisual(k, where, visual, mesh, file)


def urdf_meshes(path: Path) -> list[Path]:
    """The OBJ files of a URDF file's mesh visuals, in order (the meshes :func:`read_urdf` reads).

    Raises
    ------
    ValueError
        If the file is not XML or names a mesh that is not an OBJ file.
    """
    path = Path(path)
    return [v.file for v in _mesh_visuals(_urdf_root(path), path)]


def read_urdf(path: Path, units: float = 1.0, files: list[Path] | None = None) -> list[MeshGroup]:
    """The OBJ meshes of a URDF file's ``<visual>`` elements, placed in the body frame.

    ``units`` scales the placed vertices to metres; ``files`` (if given) collects every file
    read (meshes and their material files).

    Raises
    ------
    ValueError
        If the file is not XML, has no mesh visual, or names a mesh that is not an OBJ file.
    """
    path = Path(path)
    root = _urdf_root(path)
    colors = {
        m.get("name"): m.find("color").get("rgba")
        for m in root.iter("material")
        if m.find("color") is not None
    }
    groups: list[MeshGroup] = []
    for k, where, visual, mesh, file in _mesh_visuals(root, path):
        origin = visual.find("origin")
        xyz = _vector(None if origin is None else origin.get("xyz"), 3, [0.0] * 3, where)
        rpy = _vector(None if origin is None else origin.get("rpy"), 3, [0.0] * 3, where)
        scale = _vector(mesh.get("scale"), 3, [1.0] * 3, where)
        material = visual.find("material")
        rgba_text = None
        if material is not None:
            color = material.find("color")
            rgba_text = color.get("rgba") if color is not None else colors.get(material.get("name"))
        R = _rpy_matrix(rpy)
        if files is not None:
            files.append(file)
        for g in read_obj(file, np.asarray(scale)):
            rgba = tuple(_vector(rgba_text, 4, list(g.rgba), where))
            placed = (g.vertices @ R.T + np.asarray(xyz)) * units
            groups.append(MeshGroup(f"{k}:{g.name}", placed, g.faces, rgba, g.specular))
    if not groups:
        raise ValueError(f"target {path} has no mesh visual (a <visual><geometry><mesh> is needed)")
    return groups


def point_triangle_distance(points: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Distance from each point to the nearest triangle.

    Parameters
    ----------
    points : [K, 3]
    triangles : [F, 3, 3], corner points.

    Returns
    -------
    [K], the Euclidean distance to the closest point of the union of the triangles.
    """
    a, b, c = triangles[:, 0], triangles[:, 1], triangles[:, 2]
    n = np.cross(b - a, c - a)
    area2 = np.einsum("fi,fi->f", n, n)
    ok = area2 > 0
    area2_safe = np.where(ok, area2, 1.0)
    edges = []  # (start [F, 3], direction [F, 3], its squared length made safe [F])
    for e0, e1 in ((a, b), (b, c), (c, a)):
        d = e1 - e0
        dd = np.einsum("fi,fi->f", d, d)
        edges.append((e0, d, np.where(dd > 0, dd, 1.0)))
    best = np.full(len(points), np.inf)
    for k, p in enumerate(points):
        dist = np.full(len(a), np.inf)
        # Inside the face: the projection's barycentric coordinates are all non-negative.
        w = p - a
        t = np.einsum("fi,fi->f", w, n) / area2_safe
        proj = p - t[:, None] * n
        u = np.einsum("fi,fi->f", np.cross(b - proj, c - proj), n)
        v = np.einsum("fi,fi->f", np.cross(c - proj, a - proj), n)
        wgt = np.einsum("fi,fi->f", np.cross(a - proj, b - proj), n)
        inside = ok & (u >= 0) & (v >= 0) & (wgt >= 0)
        dist[inside] = np.abs(t[inside]) * np.sqrt(area2[inside])
        # Otherwise the nearest point is on an edge.
        for e0, d, dd in edges:
            s = np.clip(np.einsum("fi,fi->f", p - e0, d) / dd, 0.0, 1.0)
            dist = np.minimum(dist, np.linalg.norm(e0 + s[:, None] * d - p, axis=1))
        best[k] = dist.min()
    return best


def choose_keypoints(vertices: np.ndarray, count: int) -> np.ndarray:
    """``count`` salient corners ``[count, 3]``: farthest-point sampling on the hull vertices.

    Raises
    ------
    ValueError
        If the hull has fewer than ``count`` vertices or the points are flat (no 3D hull).
    """
    from scipy.spatial import ConvexHull, QhullError

    unique = np.unique(np.round(vertices, 9), axis=0)
    try:
        hull = unique[ConvexHull(unique).vertices]
    except (QhullError, ValueError) as exc:
        raise ValueError(
            "the target mesh is flat or degenerate (it has no 3D convex hull)"
        ) from exc
    if len(hull) < count:
        raise ValueError(
            f"the target mesh's convex hull has {len(hull)} vertices, fewer than the "
            f"{count} keypoints asked for (target_keypoint_count)"
        )
    chosen = [int(np.argmax(np.linalg.norm(hull, axis=1)))]
    gap = np.linalg.norm(hull - hull[chosen[0]], axis=1)
    for _ in range(count - 1):
        nxt = int(np.argmax(gap))
        chosen.append(nxt)
        gap = np.minimum(gap, np.linalg.norm(hull - hull[nxt], axis=1))
    return hull[chosen]
