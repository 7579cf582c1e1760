"""Synthetic measurement datasets with known error models, for tests, benchmarks and examples.

They follow the conventions.md dataset schema (``manifest.json`` + ``shard-*.parquet``, one row
per sample, the same columns a measurement job writes), but the errors come from a known model
instead of the renderer and the keypoint network: at state ``x`` with true size ``Lambda(x)``,

- ``ball``: ``z`` uniform in the ball of radius ``Lambda(x)`` (the paper's uniform set model);
- ``sphere``: ``z`` uniform on the sphere of radius ``Lambda(x)`` (every ``||z|| = Lambda``);
- ``gaussian``: ``z ~ N(0, (Lambda(x) / 2)^2 I)`` (sub-Gaussian with ``sigma = Lambda / 2``);
- ``student``: ``z = (Lambda(x) / 2) g / sqrt(w / 3)``, ``g ~ N(0, I)``, ``w ~ chi^2_3``: the
  multivariate t with 3 degrees of freedom, heavy-tailed (``P(||z|| > t) ~ t^-3``, not
  sub-Gaussian).

A sample is rejected (``ok`` false, NaN errors) with probability ``reject_prob``. Sample ``j`` of
state ``i`` draws from ``SeedSequence([seed, i, j])``. Nothing here renders anything: the
renderer, attitude and keypoint columns are filled only so that the schema is complete.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from envelope.envelope_file import file_sha256
from envelope.sun import sun_angle

ERROR_MODELS = ("ball", "sphere", "gaussian", "student")

STUDENT_DOF = 3.0
"""Degrees of freedom of the ``student`` error model."""


def grid_states(
    ranges: np.ndarray, n_directions: int, velocity_scale: float = 0.05, seed: int = 0
) -> np.ndarray:
    """Grid states on spheres: Fibonacci directions at each range, random small velocities.

    Returns ``X: [len(ranges) * n_directions, 6]``, ``[p (m), v (m/s)]``; the velocity of state
    ``i`` is ``N(0, velocity_scale^2 I)`` from ``SeedSequence([seed, i])``.
    """
    k = np.arange(n_directions) + 0.5
    polar = np.arccos(1.0 - 2.0 * k / n_directions)
    azimuth = np.pi * (1.0 + 5**0.5) * k
    D = np.stack(
        [np.cos(azimuth) * np.sin(polar), np.sin(azimuth) * np.sin(polar), np.cos(polar)], axis=1
    )
    P = (np.asarray(ranges, dtype=float)[:, None, None] * D[None]).reshape(-1, 3)
    V = np.stack(
        [
            np.random.default_rng(np.random.SeedSequence([seed, i])).normal(0, velocity_scale, 3)
            for i in range(P.shape[0])
        ]
    )
    return np.hstack([P, V])


@dataclass(frozen=True)
class QuadraticSize:
    """A convex quadratic true size ``Lambda(x) = x' Q x + b' x + c``."""

    Q: np.ndarray
    b: np.ndarray
    c: float

    def __call__(self, X: np.ndarray) -> np.ndarray:
        return np.einsum("mi,ij,mj->m", X, self.Q, X) + X @ self.b + self.c


@dataclass(frozen=True)
class SunRangeSize:
    """A non-convex true size: linear in range, with a smooth step where the view turns dark.

    ``Lambda(x) = base + slope * ||p|| * (1 + dark * sigmoid((theta - theta0) / width))`` with
    ``theta`` the Sun angle (radians).
    """

    base: float = 0.05
    slope: float = 0.004
    dark: float = 2.0
    theta0: float = 2.0
    width: float = 0.2

    def __call__(self, X: np.ndarray) -> np.ndarray:
        P = X[:, :3]
        step = 1.0 / (1.0 + np.exp(-(sun_angle(P) - self.theta0) / self.width))
        return self.base + self.slope * np.linalg.norm(P, axis=1) * (1.0 + self.dark * step)


def _draw_errors(
    radius: float, model: str, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    g = rng.normal(size=3)
    if model == "gaussian":
        z = 0.5 * radius * g
    elif model == "student":
        z = 0.5 * radius * g / np.sqrt(rng.chisquare(STUDENT_DOF) / STUDENT_DOF)
    else:
        u = g / np.linalg.norm(g)
        z = radius * u * (rng.uniform() ** (1.0 / 3.0) if model == "ball" else 1.0)
    q = rng.normal(size=4)
    return z, q / np.linalg.norm(q)


def write_dataset(out: Path, frame: pd.DataFrame, config: dict, shard_rows: int = 5000) -> Path:
    """Write ``frame`` as a dataset directory: shards (temporary name, then rename) + manifest.

    The manifest has the render job's layout (``n_shards``, ``shards: {"k": {"rows",
    "sha256"}}``, ``complete``).
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    shards = {}
    for k, start in enumerate(range(0, max(len(frame), 1), shard_rows)):
        part = frame.iloc[start : start + shard_rows]
        name = f"shard-{k:05d}.parquet"
        tmp = out / f".{name}.tmp"
        pq.write_table(pa.Table.from_pandas(part, preserve_index=False), tmp)
        os.replace(tmp, out / name)
        shards[str(k)] = {"rows": len(part), "sha256": file_sha256(out / name)}
    text = json.dumps(config, sort_keys=True)
    manifest = {
        "kind": "measurements",
        "renderer": "none (synthetic error model, envelope.synthetic)",
        "config": config,
        "config_hash": hashlib.sha256(text.encode()).hexdigest(),
        "root_seed": config.get("seed", 0),
        "versions": {"numpy": np.__version__, "pandas": pd.__version__, "pyarrow": pa.__version__},
        "n_shards": len(shards),
        "shards": shards,
        "n_rows": len(frame),
        "complete": True,
    }
    (out / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")
    return out


@dataclass(frozen=True, eq=False)
class SyntheticMeasurements:
    """A synthetic measurement dataset: ``n_samples`` samples of each state of ``X: [M, 6]``
    with errors of the model ``error_model`` (module docstring) for the true size ``size(X)``,
    rejected with probability ``reject_prob``; sample ``j`` of state ``i`` draws from
    ``SeedSequence([seed, i, j])``."""

    X: np.ndarray
    size: Callable[[np.ndarray], np.ndarray]
    n_samples: int
    error_model: str = "ball"
    reject_prob: float = 0.0
    seed: int = 0

    def __post_init__(self) -> None:
        if self.error_model not in ERROR_MODELS:
            raise ValueError(f"error_model must be one of {ERROR_MODELS}, got {self.error_model!r}")

    def frame(self) -> pd.DataFrame:
        """One row per sample (conventions.md columns)."""
        X, seed, n_samples = self.X, self.seed, self.n_samples
        Lam = self.size(X)
        M = X.shape[0]
        rows: dict[str, list] = {k: [] for k in ("z", "quat", "ok")}
        for i in range(M):
            for j in range(n_samples):
                rng = np.random.default_rng(np.random.SeedSequence([seed, i, j]))
                z, quat = _draw_errors(float(Lam[i]), self.error_model, rng)
                rows["z"].append(z)
                rows["quat"].append(quat)
                rows["ok"].append(rng.uniform() >= self.reject_prob)
        Z = np.array(rows["z"])
        ok = np.array(rows["ok"])
        Z[~ok] = np.nan
        state = np.repeat(np.arange(M), n_samples)
        Xr = X[state]
        quat = np.array(rows["quat"])
        frame = {"state_index": state, "sample_index": np.tile(np.arange(n_samples), M)}
        frame |= {f"x{k}": Xr[:, k] for k in range(6)}
        frame |= {
            "range_m": np.linalg.norm(Xr[:, :3], axis=1),
            "sun_angle_rad": sun_angle(Xr[:, :3]),
            "target_qx": quat[:, 0],
            "target_qy": quat[:, 1],
            "target_qz": quat[:, 2],
            "target_qw": quat[:, 3],
            "seed": np.full(state.size, seed),
        }
        frame |= {f"y{k}": Xr[:, k] + Z[:, k] for k in range(3)}
        frame |= {f"z{k}": Z[:, k] for k in range(3)}
        frame |= {
            "z_norm": np.linalg.norm(Z, axis=1),
            "ok": ok,
            "n_inliers": np.where(ok, 11, 0),
            "reproj_px": np.where(ok, 0.0, np.nan),
        }
        return pd.DataFrame(frame)

    def write(self, out: Path, shard_rows: int = 5000) -> Path:
        """Write :meth:`frame` as a dataset directory (:func:`write_dataset`) into ``out``."""
        config = {
            "size_model": repr(self.size),
            "n_states": int(self.X.shape[0]),
            "n_samples": self.n_samples,
            "error_model": self.error_model,
            "reject_prob": self.reject_prob,
            "seed": self.seed,
        }
        return write_dataset(out, self.frame(), config, shard_rows)
