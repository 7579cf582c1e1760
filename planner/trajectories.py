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


def trajectory_columns(
    runs: Sequence[tuple[np.ndarray, np.ndarray]],
    dt: float,
    labels: Mapping[str, Sequence[float]] | None = None,
) -> dict[str, np.ndarray]:
    """The columns of ``runs``: ``(X: [T+1, n], U: [T, m])`` per run, ``dt`` seconds per step;
    each column ``[sum of T+1 over the runs]``.

    ``labels`` maps a column name to one value per run (written after ``run``).
    """
    parts: list[dict[str, np.ndarray]] = []
    for i, (X, U) in enumerate(runs):
        X, U = np.asarray(X, dtype=float), np.asarray(U, dtype=float)
        T1 = X.shape[0]
        data: dict[str, np.ndarray] = {"run": np.full(T1, i)}
        data |= {name: np.full(T1, values[i]) for name, values in (labels or {}).items()}
        data["t"] = np.arange(T1) * dt
        data |= {f"x{j}": X[:, j] for j in range(X.shape[1])}
        Upad = np.vstack([U, np.full((1, U.shape[1]), np.nan)])
        data |= {f"u{j}": Upad[:, j] for j in range(U.shape[1])}
        parts.append(data)
    return {name: np.concatenate([part[name] for part in parts]) for name in parts[0]}


def write_columns(path: Path, columns: Mapping[str, np.ndarray]) -> None:
    """Write equal-length numeric ``columns`` (``[N]`` each) to the parquet file ``path``.

    The arrays go to pyarrow through their buffers (``pa.Array.from_buffers``): ``pa.array`` and
    ``pa.table`` probe for pandas and import it (0.2 s of a plan command's start-up), which this
    path does not need. NaN stays a float NaN (not a null); ``pandas.read_parquet`` reads the file
    back equal to the frame of the same columns.
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    arrays = []
    for values in columns.values():
        v = np.ascontiguousarray(values)
        arrays.append(
            pa.Array.from_buffers(pa.from_numpy_dtype(v.dtype), v.size, [None, pa.py_buffer(v)])
        )
    pq.write_table(pa.Table.from_arrays(arrays, names=list(columns)), path)


def write_trajectories(
    path: Path,
    runs: Sequence[tuple[np.ndarray, np.ndarray]],
    dt: float,
    labels: Mapping[str, Sequence[float]] | None = None,
) -> None:
    """Write :func:`trajectory_columns` of the arguments to the parquet file ``path``."""
    write_columns(path, trajectory_columns(runs, dt, labels))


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
