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
MAX_ABS = 1e12
"""Largest magnitude of an entry of ``Q``, ``b`` or ``c``: a size in metres evaluated on states
of up to 1e3 m stays far from overflow (the planner squares and scales it)."""
MAX_STATE_DIM = 64
"""Largest state dimension an envelope file may declare."""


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
    largest = max(
        float(np.max(np.abs(env.Q), initial=0.0)),
        float(np.max(np.abs(env.b), initial=0.0)),
        abs(float(env.c)),
    )
    if largest > MAX_ABS:
        raise ValueError(
            f"envelope: entries of Q, b and c must be at most {MAX_ABS:g} in magnitude "
            f"(found {largest:.3g})"
        )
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
    dim = data["state_dim"]
    if type(dim) is not int or not 1 <= dim <= MAX_STATE_DIM:
        raise ValueError(
            f"envelope: state_dim must be an integer in 1..{MAX_STATE_DIM}, got {dim!r}"
        )
    Q = _numbers(f"Q (state_dim {dim})", data["Q"], (dim, dim))
    b = _numbers(f"b (state_dim {dim})", data["b"], (dim,))
    c = _numbers("c", data["c"], ())
    for key in ("fit", "provenance"):
        if not isinstance(data.get(key) or {}, dict):
            raise ValueError(f"envelope: {key} must be a JSON object, got {_kind(data[key])}")
    for key in ("estimator", "units", "frame"):
        if key in data and not isinstance(data[key], str):
            raise ValueError(f"envelope: {key} must be a string, got {_kind(data[key])}")
    env = QuadraticEnvelope(
        Q=Q,
        b=b,
        c=float(c),
        estimator=data.get("estimator", "unknown"),
        units=data.get("units", "m"),
        frame=data.get("frame", "hill"),
        fit=dict(data.get("fit") or {}),
        provenance=dict(data.get("provenance") or {}),
    )
    validate_envelope(env, state_dim)
    return env


def _kind(value: Any) -> str:
    """JSON type name of ``value`` for error messages."""
    names = {bool: "a boolean", int: "a number", float: "a number", str: "a string"}
    names |= {list: "a list", dict: "an object", type(None): "null"}
    return names.get(type(value), type(value).__name__)


def _numbers(key: str, value: Any, shape: tuple[int, ...]) -> np.ndarray:
    """``value`` as a float array of ``shape`` (JSON numbers only, no booleans or strings).

    Raises
    ------
    ValueError
        Naming ``key``, the expected shape and what was found.
    """
    want = "a number" if not shape else f"an array of shape {list(shape)}"

    def numeric(v: Any) -> bool:
        if isinstance(v, list):
            return all(numeric(x) for x in v)
        return isinstance(v, int | float) and not isinstance(v, bool)

    if not numeric(value):
        what = want if not shape else f"{want} of numbers"
        raise ValueError(f"envelope: {key} must be {what}, got {_kind(value)}")
    try:
        array = np.asarray(value, dtype=float)
    except ValueError as exc:
        raise ValueError(f"envelope: {key} must be {want} (ragged nesting)") from exc
    if array.shape != shape:
        raise ValueError(f"envelope: {key} must be {want}, got shape {list(array.shape)}")
    return array


def load_envelope(path: Path, state_dim: int | None = None) -> QuadraticEnvelope:
    """Load and validate an envelope JSON file (see :func:`envelope_from_dict`)."""
    path = Path(path)
    try:
        data = json.loads(path.read_bytes())
    except FileNotFoundError as exc:
        raise ValueError(f"envelope file not found: {path}") from exc
    except IsADirectoryError as exc:
        raise ValueError(f"envelope file {path} is a directory, not a file") from exc
    except UnicodeDecodeError as exc:
        raise ValueError(f"envelope file {path} is not UTF-8 JSON text") from exc
    except json.JSONDecodeError as exc:
        raise ValueError(f"envelope file {path} is not valid JSON: {exc}") from exc
    except OSError as exc:
        raise ValueError(f"envelope file {path} cannot be read: {exc.strerror}") from exc
    try:
        return envelope_from_dict(data, state_dim)
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from exc


def file_sha256(path: Path) -> str:
    """SHA-256 hex digest of a file's bytes (for provenance and summary.json)."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _row_text(values: Any) -> str:
    return "[" + "  ".join(f"{v + 0.0: .4e}" for v in values) + "]"


def describe(env: QuadraticEnvelope, name: Any) -> str:
    """The envelope ``env`` (read from ``name``) as text: ``Q``, its eigenvalues, ``b``, ``c``,
    the fit and provenance blocks (``eatraj envelope show``)."""
    eig = np.linalg.eigvalsh(env.Q)
    lines = [
        f"envelope {name}",
        f"  Lambda(x) = x' Q x + b' x + c   ({env.units}, frame {env.frame}, state_dim "
        f"{env.state_dim}, estimator {env.estimator})",
        "  Q =",
        *(f"    {_row_text(row)}" for row in env.Q),
        f"  eigenvalues of Q: {_row_text(eig)}",
        f"  b = {_row_text(env.b)}",
        f"  c = {env.c:.6g}",
    ]
    for title, data in (("fit", env.fit), ("provenance", env.provenance)):
        if data:
            lines.append(f"  {title}:")
            lines += [f"    {k}: {v}" for k, v in data.items()]
    return "\n".join(lines)
