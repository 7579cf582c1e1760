"""The target satellite asset: parts with materials, and the body-frame keypoints.

The model is data, shipped as ``data/target/target.json``: a box bus with a silver radiator on
its ``+x`` face, two solar arrays on yokes along ``+/-y``, and an antenna (mast and dish) on
``+z``, about 4.4 m across. Each part has its own material (colour and specular colour). The
keypoints are 11 body-frame points a CNN can learn (as in the SPEED target): the 8 bus corners,
the ``+x`` outer corner of each array tip and the centre of the dish face.

Notation: body frame ``B`` (origin at the bus centre); points ``P_B: [K, 3]`` in metres.
"""

from __future__ import annotations

import functools
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

DEFAULT_TARGET = Path(__file__).resolve().parent.parent / "data" / "target" / "target.json"


@dataclass(frozen=True)
class Part:
    """One rigid part of the target: a primitive shape placed in the body frame.

    ``shape`` is ``"box"`` (``size = half extents [3]``) or ``"cylinder"`` along body ``z``
    (``size = [radius, length]``); ``position: [3]`` in the body frame; ``rgba: [4]`` and
    ``specular: [3]`` are its material.
    """

    name: str
    shape: str
    size: tuple[float, ...]
    position: tuple[float, float, float]
    rgba: tuple[float, float, float, float]
    specular: tuple[float, float, float]

    def vertices(self) -> np.ndarray:
        """Points bounding the part in the body frame, ``[V, 3]`` (box corners, cylinder rims)."""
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
    """The target model: parts, keypoint names and keypoints ``P_B: [K, 3]`` (body frame, m)."""

    name: str
    parts: tuple[Part, ...]
    keypoint_names: tuple[str, ...]
    keypoints: np.ndarray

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


def load_target(path: Path = DEFAULT_TARGET) -> Target:
    """Load a target model file (JSON, see ``data/target/target.json``).

    Raises
    ------
    ValueError
        If the file is missing, not JSON, or has fewer than 4 keypoints (PnP needs 4).
    """
    try:
        data = json.loads(Path(path).read_text())
    except FileNotFoundError as exc:
        raise ValueError(f"target model file not found: {path}") from exc
    except json.JSONDecodeError as exc:
        raise ValueError(f"target model file {path} is not valid JSON: {exc}") from exc
    keypoints = np.array([k["position"] for k in data["keypoints"]], dtype=float)
    if keypoints.ndim != 2 or keypoints.shape[0] < 4 or keypoints.shape[1] != 3:
        raise ValueError(f"target model {path}: need at least 4 keypoints with 3 coordinates")
    keypoints.setflags(write=False)
    return Target(
        name=data["name"],
        parts=tuple(_part(p) for p in data["parts"]),
        keypoint_names=tuple(k["name"] for k in data["keypoints"]),
        keypoints=keypoints,
    )
