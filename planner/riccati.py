"""The ``RICCATI`` subproblem solver as callers use it: its ahead-of-time build where one exists,
else the same kernel compiled by numba at first use.

The kernel is :func:`planner.riccati_ipm.solve` (the problem, the method and the array shapes
are in that module's docstring). ``setup.sh`` builds it ahead of time with numba's ``pycc``
into ``planner/_riccati_aot_<sha>`` (:mod:`planner.riccati_build`), where ``<sha>`` is the
first 16 hex digits of the SHA-256 of ``riccati_ipm.py``: a build of other source is never
loaded, and importing the built module costs no numba import and no JIT start-up (about
0.4 s per process). Without a matching build (another machine, no C compiler, an edited
kernel) the JIT kernel runs, compiled once per install and cached by numba. Both target this
CPU and agree to round-off, not always bit for bit: the JIT kernel run from the cache that the
build filled matches it bit for bit on the tests' instance, a JIT compile with a cold cache
(inlined differently) to about 3e-8 relative, and on the default pipeline's plans the two differ
by at most 7e-7 deg.
"""

from __future__ import annotations

import functools
import hashlib
import importlib
from collections.abc import Callable
from pathlib import Path

import numpy as np

OPTIMAL, ITERATION_CAP, NUMERICAL = 0, 1, 2
"""Status codes of :func:`solve`."""

STATUS = {OPTIMAL: "optimal", ITERATION_CAP: "iteration cap", NUMERICAL: "numerical failure"}
"""The status codes in words."""

TOL = 1e-9
"""Default relative tolerance of the residuals and the gap."""

MAX_ITER = 60
"""Default iteration cap."""

SOURCE = Path(__file__).with_name("riccati_ipm.py")
"""The kernel's source, whose digest names its ahead-of-time build."""


def build_name() -> str:
    """The module name of the ahead-of-time build of the present kernel source."""
    return "_riccati_aot_" + hashlib.sha256(SOURCE.read_bytes()).hexdigest()[:16]


@functools.cache
def kernel() -> tuple[Callable[..., tuple], str]:
    """``(solve, "ahead-of-time" | "jit")``: the built module's ``solve`` (cones as five
    arrays) where the build of this source exists, else the numba kernel (cones as a tuple)."""
    try:
        built = importlib.import_module(f"planner.{build_name()}")
    except ImportError:
        from planner import riccati_ipm

        return riccati_ipm.solve, "jit"
    return (lambda *a: built.solve(*a[:13], *a[13], *a[14:])), "ahead-of-time"


def solve(
    A: np.ndarray,
    B: np.ndarray,
    x0: np.ndarray,
    Q: np.ndarray,
    q: np.ndarray,
    R: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    penalty: float,
    G: np.ndarray,
    g: np.ndarray,
    has_mu: bool,
    c_mu: float,
    cones: tuple[np.ndarray, ...],
    tol: float = TOL,
    max_iter: int = MAX_ITER,
) -> tuple:
    """:func:`planner.riccati_ipm.solve` on C-contiguous float arrays (the build's signature):
    ``(X: [T+1, n], U: [T, m], S: [T+1, q], mu, objective, status, Newton steps)``."""
    f = functools.partial(np.ascontiguousarray, dtype=float)
    node, e, top, M, m0 = cones
    return kernel()[0](
        f(A), f(B), f(x0), f(Q), f(q), f(R), f(lo), f(hi), float(penalty), f(G), f(g),
        bool(has_mu), float(c_mu),
        (np.ascontiguousarray(node, dtype=np.int64), f(e), f(top), f(M), f(m0)),
        float(tol), int(max_iter),
    )  # fmt: skip
