"""Read and validate a measurement dataset directory (conventions.md, "Dataset").

A dataset directory holds ``manifest.json`` and ``shard-00000.parquet``, ... with one row per
sample. The envelope needs the columns :data:`REQUIRED_COLUMNS`: the grid state ``x0..x5``
(``[p (m), v (m/s)]``, Hill frame) and its ``state_index``, the error ``z0..z2`` (m) and its norm
``z_norm``, the PnP acceptance flag ``ok``, and ``range_m`` and ``sun_angle_rad`` (for figures).

Every problem is reported as a ``ValueError`` with one line naming it: a missing directory or
manifest, a job that has not finished (``complete: false``), a listed shard that is missing or
does not match its row count or checksum, no shards or no rows, missing columns, non-finite states, NaN or inf errors in
accepted samples, a ``z_norm`` that is not the norm of ``z``, rows of one state with different
``x``, and states without any accepted sample (unless ``drop_empty_states``: then those states
are left out and listed in ``dropped_states``). Rejected samples (``ok`` false) may carry NaN
errors; they only count towards the rejection rate.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from envelope.envelope_file import file_sha256

STATE_COLUMNS = tuple(f"x{i}" for i in range(6))
ERROR_COLUMNS = ("z0", "z1", "z2")
REQUIRED_COLUMNS = (
    "state_index",
    *STATE_COLUMNS,
    *ERROR_COLUMNS,
    "z_norm",
    "ok",
    "range_m",
    "sun_angle_rad",
)
NORM_RTOL = 1e-6


@dataclass(frozen=True)
class MeasurementDataset:
    """A validated measurement dataset.

    Attributes
    ----------
    path : the directory.
    manifest : the parsed ``manifest.json``.
    manifest_hash : SHA-256 of ``manifest.json``.
    frame : one row per sample, the :data:`REQUIRED_COLUMNS` (``ok`` as bool).
    dropped_states : ``state_index`` of the states left out because none of their samples was
        accepted (only with ``drop_empty_states``).
    n_dropped_rows : the samples of those states.
    """

    path: Path
    manifest: dict[str, Any]
    manifest_hash: str
    frame: pd.DataFrame
    dropped_states: list[int] = field(default_factory=list)
    n_dropped_rows: int = 0


def _shard_name(k: int) -> str:
    return f"shard-{k:05d}.parquet"


def _listed_shards(manifest: dict[str, Any]) -> list[tuple[str, int | None, str | None]]:
    """``(file name, row count, sha256)`` of the shards the manifest lists (empty: none listed).

    Two layouts are understood: the render job's ``{"n_shards": n, "shards": {"0": {"rows": ..,
    "sha256": ..}, ...}}`` and a list of ``{"file": .., "rows": .., "sha256": ..}``.
    """
    shards = manifest.get("shards")
    listed: list[tuple[str, int | None, str | None]] = []
    if isinstance(shards, dict):
        n = manifest.get("n_shards")
        keys = [str(k) for k in range(n)] if isinstance(n, int) else sorted(shards, key=int)
        for key in keys:
            entry = shards.get(key)
            if not isinstance(entry, dict):
                raise ValueError(f"shard {key} is not recorded in manifest.json")
            listed.append((_shard_name(int(key)), entry.get("rows"), entry.get("sha256")))
    elif isinstance(shards, list):
        for entry in shards:
            name = entry.get("file") if isinstance(entry, dict) else entry
            if isinstance(name, str):
                info = entry if isinstance(entry, dict) else {}
                listed.append((Path(name).name, info.get("rows"), info.get("sha256")))
    return listed


def _read_shards(path: Path, manifest: dict[str, Any]) -> pd.DataFrame:
    if manifest.get("complete") is False:
        raise ValueError(
            f"dataset {path} is incomplete (manifest.json says complete: false; re-run its job "
            "to resume)"
        )
    try:
        listed = _listed_shards(manifest)
    except ValueError as exc:
        raise ValueError(f"dataset {path} is incomplete: {exc}") from exc
    if listed:
        files = []
        for name, rows, sha in listed:
            file = path / name
            if not file.is_file():
                raise ValueError(
                    f"dataset {path} is incomplete: {name} listed in manifest.json is missing"
                )
            if sha is not None and file_sha256(file) != sha:
                raise ValueError(
                    f"dataset {path}: {name} does not match its checksum in manifest.json"
                )
            if rows is not None and pq.read_metadata(file).num_rows != rows:
                raise ValueError(
                    f"dataset {path}: {name} does not have the {rows} rows the manifest lists"
                )
            files.append(file)
    else:
        files = sorted(path.glob("shard-*.parquet"))
    if not files:
        raise ValueError(f"dataset {path} is empty: no shard-*.parquet files")
    tables = []
    for file in files:
        try:
            columns = pq.read_schema(file).names
        except (pa.ArrowException, OSError) as exc:
            raise ValueError(f"dataset {path}: cannot read {file.name} ({exc})") from exc
        missing = [c for c in REQUIRED_COLUMNS if c not in columns]
        if missing:
            raise ValueError(
                f"dataset {path}: {file.name} lacks the column(s) {', '.join(missing)}"
            )
        tables.append(pq.read_table(file, columns=list(REQUIRED_COLUMNS)))
    return pa.concat_tables(tables, promote_options="permissive").to_pandas()


def _check_frame(
    path: Path, frame: pd.DataFrame, drop_empty: bool
) -> tuple[pd.DataFrame, list[int]]:
    if len(frame) == 0:
        raise ValueError(f"dataset {path} is empty: the shards hold no rows")
    for col in REQUIRED_COLUMNS:
        if col == "ok":
            continue
        if not pd.api.types.is_numeric_dtype(frame[col]) or pd.api.types.is_bool_dtype(frame[col]):
            raise ValueError(
                f"dataset {path}: column {col} must be numeric, got {frame[col].dtype}"
            )
    if not (pd.api.types.is_bool_dtype(frame["ok"]) or pd.api.types.is_integer_dtype(frame["ok"])):
        raise ValueError(f"dataset {path}: column ok must be boolean, got {frame['ok'].dtype}")
    frame = frame.assign(ok=frame["ok"].astype(bool))
    state = frame["state_index"].to_numpy()
    for col in ("state_index", *STATE_COLUMNS, "range_m", "sun_angle_rad"):
        bad = ~np.isfinite(frame[col].to_numpy(dtype=float))
        if bad.any():
            raise ValueError(
                f"dataset {path}: NaN or inf in column {col} ({bad.sum()} rows, first at state "
                f"{state[np.argmax(bad)]})"
            )
    acc = frame["ok"].to_numpy()
    Z = frame.loc[acc, list(ERROR_COLUMNS)].to_numpy(dtype=float)
    norm = frame.loc[acc, "z_norm"].to_numpy(dtype=float)
    for j, col in enumerate((*ERROR_COLUMNS, "z_norm")):
        values = Z[:, j] if j < 3 else norm
        bad = ~np.isfinite(values)
        if bad.any():
            raise ValueError(
                f"dataset {path}: NaN or inf error in column {col} of {bad.sum()} accepted "
                f"samples (first at state {state[acc][np.argmax(bad)]})"
            )
    mismatch = np.abs(norm - np.linalg.norm(Z, axis=1)) > NORM_RTOL * (1.0 + norm)
    if mismatch.any():
        raise ValueError(
            f"dataset {path}: z_norm is not the norm of (z0, z1, z2) in {mismatch.sum()} accepted "
            f"samples (first at state {state[acc][np.argmax(mismatch)]})"
        )
    by_state = frame.groupby("state_index")[list(STATE_COLUMNS)]
    spread = by_state.max() - by_state.min()
    scale = 1e-9 * (1.0 + frame[list(STATE_COLUMNS)].abs().to_numpy().max())
    inconsistent = spread.index[(spread.to_numpy() > scale).any(axis=1)]
    if len(inconsistent):
        raise ValueError(
            f"dataset {path}: state {inconsistent[0]} has rows with different x0..x5 "
            f"({len(inconsistent)} such states)"
        )
    n_ok = frame.groupby("state_index")["ok"].agg(["sum", "size"])
    empty = n_ok.index[n_ok["sum"].to_numpy() == 0]
    if len(empty) and not drop_empty:
        rows = int(n_ok.loc[empty[0], "size"])
        raise ValueError(
            f"dataset {path}: state {empty[0]} has no accepted samples (all {rows} rejected; "
            f"{len(empty)} such states)"
        )
    if len(empty) == len(n_ok):
        raise ValueError(f"dataset {path}: no state has an accepted sample")
    keep = ~frame["state_index"].isin(empty).to_numpy()
    return frame.loc[keep].reset_index(drop=True), [int(i) for i in empty]


def read_dataset(path: Path, drop_empty_states: bool = False) -> MeasurementDataset:
    """Read and validate the measurement dataset in ``path`` (see the module docstring).

    ``drop_empty_states`` leaves out the states none of whose samples was accepted instead of
    raising.
    """
    path = Path(path)
    if not path.is_dir():
        raise ValueError(f"dataset directory not found: {path}")
    manifest_path = path / "manifest.json"
    if not manifest_path.is_file():
        raise ValueError(f"dataset {path} has no manifest.json")
    try:
        manifest = json.loads(manifest_path.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"dataset {path}: manifest.json is not valid JSON ({exc})") from exc
    if not isinstance(manifest, dict):
        raise ValueError(f"dataset {path}: manifest.json must hold a JSON object")
    full = _read_shards(path, manifest)
    frame, dropped = _check_frame(path, full, drop_empty_states)
    return MeasurementDataset(
        path, manifest, file_sha256(manifest_path), frame, dropped, len(full) - len(frame)
    )
