"""Write the second example target, ``data/target/single_wing/``: an OBJ mesh and its keypoints.

The target: a hexagonal-prism bus (circumradius 0.6 m, height 1.0 m, axis body ``z``, gold), a
single solar wing on ``+y`` (a grey yoke and a 0.9 x 2.0 m dark-blue panel, tip at ``y = 2.8``
m) and a white box star tracker on the ``+z`` face off-centre towards ``-x`` (so no rotation
maps the target onto itself). Files: ``single_wing.obj`` (one ``usemtl`` group per material),
``single_wing.mtl`` (colours) and ``keypoints.json`` (11 body-frame points in metres: the six
top hexagon corners, three alternate bottom corners, the wing's two outer corners).

Usage: ``python tools/make_single_wing.py`` (rewrites the three files; deterministic).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

OUT = Path(__file__).resolve().parent.parent / "data" / "target" / "single_wing"
R_BUS, H_BUS = 0.6, 1.0
MATERIALS = {
    "gold": ((0.85, 0.62, 0.22), (0.6, 0.5, 0.3)),
    "grey": ((0.45, 0.45, 0.45), (0.2, 0.2, 0.2)),
    "panel": ((0.12, 0.18, 0.5), (0.7, 0.7, 0.9)),
    "white": ((0.95, 0.95, 0.92), (0.5, 0.5, 0.5)),
}


def hexagon(z: float) -> np.ndarray:
    """Corners ``[6, 3]`` of the bus hexagon at height ``z`` (a corner on ``+x``)."""
    a = np.deg2rad(np.arange(6) * 60.0)
    return np.column_stack([R_BUS * np.cos(a), R_BUS * np.sin(a), np.full(6, z)])


def box(centre: list[float], half: list[float]) -> tuple[np.ndarray, list[list[int]]]:
    """Corners ``[8, 3]`` and the 6 outward quads of an axis-aligned box."""
    s = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)], float)
    quads = [[0, 1, 3, 2], [4, 6, 7, 5], [0, 4, 5, 1], [2, 3, 7, 6], [0, 2, 6, 4], [1, 5, 7, 3]]
    return np.asarray(centre) + s * np.asarray(half), quads


def prism() -> tuple[np.ndarray, list[list[int]]]:
    """The bus: 12 corners and its faces (two hexagons, six side quads), outward."""
    v = np.vstack([hexagon(-H_BUS / 2), hexagon(H_BUS / 2)])
    faces = [[5, 4, 3, 2, 1, 0], [6, 7, 8, 9, 10, 11]]
    faces += [[i, (i + 1) % 6, 6 + (i + 1) % 6, 6 + i] for i in range(6)]
    return v, faces


def main() -> None:
    """Write the OBJ, MTL and keypoints files."""
    bus_y = R_BUS * np.sqrt(3) / 2  # the +y side face of the hexagon (corners at 60, 120 deg)
    parts = [
        ("gold", *prism()),
        ("grey", *box([0.0, bus_y + 0.1, 0.0], [0.03, 0.1, 0.03])),
        ("panel", *box([0.0, bus_y + 0.2 + 1.0, 0.0], [0.45, 1.0, 0.02])),
        ("white", *box([-0.25, 0.1, H_BUS / 2 + 0.1], [0.1, 0.08, 0.1])),
    ]
    lines = [
        "# single-wing example target (tools/make_single_wing.py), metres",
        "mtllib single_wing.mtl",
    ]
    base = 1
    for material, verts, faces in parts:
        lines.append(f"o {material}")
        lines += [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in verts]
        lines.append(f"usemtl {material}")
        lines += ["f " + " ".join(str(base + i) for i in f) for f in faces]
        base += len(verts)
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / "single_wing.obj").write_text("\n".join(lines) + "\n")
    mtl = []
    for name, (kd, ks) in MATERIALS.items():
        mtl += [f"newmtl {name}", "Kd {:.3f} {:.3f} {:.3f}".format(*kd)]
        mtl += ["Ks {:.3f} {:.3f} {:.3f}".format(*ks), "d 1.0", ""]
    (OUT / "single_wing.mtl").write_text("\n".join(mtl))
    top, bottom = hexagon(H_BUS / 2), hexagon(-H_BUS / 2)
    tip = bus_y + 0.2 + 2.0
    points = [(f"bus_top_{k * 60}", top[k]) for k in range(6)]
    points += [(f"bus_bottom_{k * 60}", bottom[k]) for k in (0, 2, 4)]
    points += [("wing_tip_+x", [0.45, tip, 0.0]), ("wing_tip_-x", [-0.45, tip, 0.0])]
    keypoints = {
        "target": "single-wing",
        "units": "m",
        "keypoints": [{"name": n, "position": [round(float(c), 6) for c in p]} for n, p in points],
    }
    (OUT / "keypoints.json").write_text(json.dumps(keypoints, indent=1) + "\n")


if __name__ == "__main__":
    main()
