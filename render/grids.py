"""State grids: Cartesian and spherical (range x azimuth x elevation), with velocity axes.

States are ``x = [p, v]`` in the Hill frame; velocities do not change the image but are part of
the state (the envelope is fitted over all six coordinates). Spherical coordinates (as in the
paper's Sun-angle figure): ``p = r [cos(el) cos(az), cos(el) sin(az), sin(el)]``, azimuth from
Hill ``+x`` towards ``+y``, elevation towards ``+z``. With the default Sun ``s = [-1, 0, 0]``
the Sun angle is ``arccos(-cos(el) cos(az))`` (0 at ``az = 180 deg, el = 0``).

A grid is the Cartesian product of its axes in the order of the fields; the flat state index
runs over the last axis fastest (C order).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from render.limits import check_states


def product(*axes: np.ndarray) -> np.ndarray:
    """Cartesian product of 1-D axes, ``[prod(len), len(axes)]``, last axis fastest."""
    mesh = np.meshgrid(*[np.asarray(a, dtype=float) for a in axes], indexing="ij")
    return np.stack([m.reshape(-1) for m in mesh], axis=1)


def spherical_grid(
    range_m: np.ndarray,
    azimuth_rad: np.ndarray,
    elevation_rad: np.ndarray,
    vx: np.ndarray = (0.0,),
    vy: np.ndarray = (0.0,),
    vz: np.ndarray = (0.0,),
) -> np.ndarray:
    """States ``[S, 6]`` on a range x azimuth x elevation x velocity grid."""
    g = product(range_m, azimuth_rad, elevation_rad, vx, vy, vz)
    r, az, el = g[:, 0], g[:, 1], g[:, 2]
    p = r[:, None] * np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], 1)
    return np.column_stack([p, g[:, 3:]])


@dataclass(frozen=True)
class GridConfig:
    """The ``[grid]`` table: ``kind`` selects which axes are used.

    ``spherical``: ``range_m, azimuth_deg, elevation_deg``; ``cartesian``: ``x_m, y_m, z_m``;
    both with the velocity axes ``vx, vy, vz`` (m/s). ``list``: explicit ``states`` (rows of 6).
    """

    kind: Literal["spherical", "cartesian", "list"] = "spherical"
    range_m: list[float] = field(default_factory=lambda: [10.0, 15.0, 20.0, 25.0, 30.0])
    azimuth_deg: list[float] = field(default_factory=lambda: [float(a) for a in range(0, 360, 45)])
    elevation_deg: list[float] = field(default_factory=lambda: [-60.0, -30.0, 0.0, 30.0, 60.0])
    x_m: list[float] = field(default_factory=list)
    y_m: list[float] = field(default_factory=list)
    z_m: list[float] = field(default_factory=list)
    vx: list[float] = field(default_factory=lambda: [0.0])
    vy: list[float] = field(default_factory=lambda: [0.0])
    vz: list[float] = field(default_factory=lambda: [0.0])
    states: list[list[float]] = field(default_factory=list)


def grid_size(grid: GridConfig) -> int:
    """Number of states ``S`` of a grid config, computed from its axis lengths (nothing built)."""
    if grid.kind == "list":
        return len(grid.states)
    axes = (grid.range_m, grid.azimuth_deg, grid.elevation_deg)
    if grid.kind == "cartesian":
        axes = (grid.x_m, grid.y_m, grid.z_m)
    return math.prod(len(a) for a in (*axes, grid.vx, grid.vy, grid.vz))


def states_from_grid(grid: GridConfig) -> np.ndarray:
    """The states ``[S, 6]`` of a grid config.

    Raises
    ------
    ValueError
        If the grid has zero states, more than the limit of :mod:`render.limits` (checked
        before the grid is built), or a listed state does not have 6 values.
    """
    check_states(grid_size(grid))
    if grid.kind == "spherical":
        states = spherical_grid(
            grid.range_m,
            np.radians(grid.azimuth_deg),
            np.radians(grid.elevation_deg),
            grid.vx,
            grid.vy,
            grid.vz,
        )
    elif grid.kind == "cartesian":
        states = product(grid.x_m, grid.y_m, grid.z_m, grid.vx, grid.vy, grid.vz)
    else:
        bad = [i for i, s in enumerate(grid.states) if len(s) != 6]
        if bad:
            raise ValueError(f"grid.states[{bad[0]}] must have 6 values (x = [p, v])")
        states = np.asarray(grid.states, dtype=float).reshape(-1, 6)
    if states.shape[0] == 0:
        raise ValueError(f"the {grid.kind} grid has zero states (an axis is empty)")
    return states
