"""The envelope file: a convex quadratic bound on the measurement-set size (conventions.md).

``Lambda(x) = x' Q x + b' x + c`` with ``Q: [d, d]`` symmetric PSD, ``b: [d]``, ``c``; ``x`` is
the state (``d = state_dim``, 6 for the rendezvous: ``[p, v]`` in the Hill frame, metres and
m/s), ``Lambda`` is in metres. The JSON layout::

    {"kind": "quadratic", "state_dim": 6, "Q": [[...]], "b": [...], "c": 0.0,
     "estimator": "...", "units": "m", "frame": "hill", "fit": {...}, "provenance": {...}}

:func:`load_envelope` validates everything a planner relies on (shape, finiteness, symmetry,
PSD) and raises ``ValueError`` with one clear line otherwise.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

PSD_TOL = 1e-9
"""Relative tolerance on the smallest eigenvalue of ``Q`` (relative to ``max |eig|``)."""


@dataclass(frozen=True)
class QuadraticEnvelope:
    """A quadratic size envelope ``Lambda(x) = x' Q x + b' x + c``.

    Attributes
    ----------
    Q : ``[d, d]`` symmetric PSD.
    b : ``[d]``.
    c : float.
    estimator : name of the per-state size estimator the envelope was fitted to.
    fit, provenance : free-form metadata (see conventions.md).
    """

    Q: np.ndarray
    b: np.ndarray
    c: float
    estimator: str = "unknown"
    units: str = "m"
    frame: str = "hill"
    fit: dict[str, Any] = field(default_factory=dict)
    provenance: dict[str, Any] = field(default_factory=dict)

    @property
    def state_dim(self) -> int:
        return int(self.b.shape[0])

    def __call__(self, X: np.ndarray) -> np.ndarray:
        """``Lambda(X)``. ``X: [..., d]`` -> ``[...]``."""
        X = np.asarray(X, dtype=float)
        return np.einsum("...i,ij,...j->...", X, self.Q, X) + X @ self.b + self.c

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dictionary in the conventions.md layout."""
        return {
            "kind": "quadratic",
            "state_dim": self.state_dim,
            "Q": self.Q.tolist(),
            "b": self.b.tolist(),
            "c": float(self.c),
            "estimator": self.estimator,
            "units": self.units,
            "frame": self.frame,
            "fit": self.fit,
            "provenance": self.provenance,
        }


def validate_envelope(env: QuadraticEnvelope, state_dim: int | None = None) -> None:
    """Raise ``ValueError`` unless ``env`` is a finite convex quadratic of the right size."""
    d = env.b.shape[0] if env.b.ndim == 1 else -1
    if env.b.ndim != 1 or env.Q.shape != (d, d):
        raise ValueError(
            f"envelope: Q must be [d, d] and b [d], got {env.Q.shape} and {env.b.shape}"
        )
    if state_dim is not None and d != state_dim:
        raise ValueError(f"envelope: state_dim is {d}, this problem needs {state_dim}")
    if not (np.all(np.isfinite(env.Q)) and np.all(np.isfinite(env.b)) and np.isfinite(env.c)):
        raise ValueError("envelope: Q, b and c must be finite (found NaN or inf)")
    if not np.allclose(env.Q, env.Q.T, rtol=1e-9, atol=1e-12):
        raise ValueError("envelope: Q is not symmetric")
    eig = np.linalg.eigvalsh(env.Q)
    scale = max(float(np.max(np.abs(eig))), 1e-300)
    if eig[0] < -PSD_TOL * scale:
        raise ValueError(
            f"envelope: Q is not positive semidefinite (smallest eigenvalue {eig[0]:.3g})"
        )


def envelope_from_dict(data: Any, state_dim: int | None = None) -> QuadraticEnvelope:
    """Parse and validate the conventions.md dictionary; raise ``ValueError`` when invalid."""
    if not isinstance(data, dict):
        raise ValueError("envelope: the file must hold a JSON object")
    if data.get("kind") != "quadratic":
        raise ValueError(f"envelope: kind must be 'quadratic', got {data.get('kind')!r}")
    missing = [k for k in ("state_dim", "Q", "b", "c") if k not in data]
    if missing:
        raise ValueError(f"envelope: missing key '{missing[0]}'")
    try:
        Q = np.asarray(data["Q"], dtype=float)
        b = np.asarray(data["b"], dtype=float)
        c = float(data["c"])
    except (TypeError, ValueError) as exc:
        raise ValueError(f"envelope: Q, b and c must be numbers ({exc})") from exc
    env = QuadraticEnvelope(
        Q=Q,
        b=b,
        c=c,
        estimator=str(data.get("estimator", "unknown")),
        units=str(data.get("units", "m")),
        frame=str(data.get("frame", "hill")),
        fit=dict(data.get("fit") or {}),
        provenance=dict(data.get("provenance") or {}),
    )
    if data["state_dim"] != env.b.shape[0]:
        raise ValueError(
            f"envelope: state_dim {data['state_dim']} does not match b of length {b.shape[0]}"
        )
    validate_envelope(env, state_dim)
    return env


def load_envelope(path: Path, state_dim: int | None = None) -> QuadraticEnvelope:
    """Load and validate an envelope JSON file (see :func:`envelope_from_dict`)."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError as exc:
        raise ValueError(f"envelope file not found: {path}") from exc
    except json.JSONDecodeError as exc:
        raise ValueError(f"envelope file {path} is not valid JSON: {exc}") from exc
    try:
        return envelope_from_dict(data, state_dim)
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from exc


def file_sha256(path: Path) -> str:
    """SHA-256 hex digest of a file's bytes (for provenance and summary.json)."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()
