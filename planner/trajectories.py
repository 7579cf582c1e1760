"""Planned trajectories on disk: one ``trajectories.parquet`` layout for every planner output.

One row per node of every run: ``run``, the run's label columns (e.g. ``lambda_obs`` or
``gamma``), ``t`` (seconds, ``t = k dt`` at node ``k``), the states ``x0..x{n-1}`` and the
inputs ``u0..u{m-1}`` (NaN on the last node, which has no input). Written by
``eatraj plan dubins``, ``eatraj plan rendezvous`` and the pipeline's plan stage; read back by
the pipeline's evaluate and report stages.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import pandas as pd


@dataclass(frozen=True)
class Trajectory:
    """One planned run.

    Attributes
    ----------
    labels : the run's label values, e.g. ``{"lambda_obs": 1.0}``.
    t : ``[T+1]`` seconds.
    X : ``[T+1, n]`` states.
    U : ``[T, m]`` inputs.
    """

    labels: dict[str, float]
    t: np.ndarray
    X: np.ndarray
    U: np.ndarray


def trajectories_frame(
    runs: Sequence[tuple[np.ndarray, np.ndarray]],
    dt: float,
    labels: Mapping[str, Sequence[float]] | None = None,
) -> pd.DataFrame:
    """The rows of ``runs``: ``(X: [T+1, n], U: [T, m])`` per run, ``dt`` seconds per step.

    ``labels`` maps a column name to one value per run (written after ``run``).
    """
    import pandas as pd  # imported where used: the CLI's start-up stays light

    frames = []
    for i, (X, U) in enumerate(runs):
        X, U = np.asarray(X, dtype=float), np.asarray(U, dtype=float)
        T1 = X.shape[0]
        data: dict[str, np.ndarray] = {"run": np.full(T1, i)}
        data |= {name: np.full(T1, values[i]) for name, values in (labels or {}).items()}
        data["t"] = np.arange(T1) * dt
        data |= {f"x{j}": X[:, j] for j in range(X.shape[1])}
        Upad = np.vstack([U, np.full((1, U.shape[1]), np.nan)])
        data |= {f"u{j}": Upad[:, j] for j in range(U.shape[1])}
        frames.append(pd.DataFrame(data))
    return pd.concat(frames, ignore_index=True)


def write_trajectories(
    path: Path,
    runs: Sequence[tuple[np.ndarray, np.ndarray]],
    dt: float,
    labels: Mapping[str, Sequence[float]] | None = None,
) -> None:
    """Write :func:`trajectories_frame` of the arguments to the parquet file ``path``."""
    trajectories_frame(runs, dt, labels).to_parquet(path, index=False)


def _columns(frame: pd.DataFrame, prefix: str) -> list[str]:
    names = [c for c in frame.columns if c.startswith(prefix) and c[len(prefix) :].isdigit()]
    return sorted(names, key=lambda c: int(c[len(prefix) :]))


def read_trajectories(path: Path) -> list[Trajectory]:
    """The runs of a ``trajectories.parquet`` file, in ``run`` order.

    Raises
    ------
    ValueError
        If the file lacks the ``run`` and ``t`` columns or any state column.
    """
    import pandas as pd

    frame = pd.read_parquet(path)
    xs, us = _columns(frame, "x"), _columns(frame, "u")
    if not {"run", "t"} <= set(frame.columns) or not xs:
        raise ValueError(f"{path}: not a trajectories file (needs run, t, x0.. columns)")
    label_names = [c for c in frame.columns if c not in {"run", "t", *xs, *us}]
    runs = []
    for _, group in frame.groupby("run", sort=True):
        runs.append(
            Trajectory(
                labels={name: float(group[name].iloc[0]) for name in label_names},
                t=group["t"].to_numpy(float),
                X=group[xs].to_numpy(float),
                U=group[us].to_numpy(float)[:-1],
            )
        )
    return runs
