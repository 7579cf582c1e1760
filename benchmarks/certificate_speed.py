"""Seconds of the certificate's two calls in a rendezvous plan, now and (optionally) before.

Usage::

    python benchmarks/certificate_speed.py RUN_DIR ENVELOPE.json DT EPS [OLD_certificate.py]

The plan command spends its certificate time in two calls: the surrogate's set-up
(:class:`planner.certificate.CertificateSurrogate`, the dynamics-only separation SDP) and the
reported bound (:func:`planner.certificate.certified_D_lower`) of each plan. For every plan of
``RUN_DIR/trajectories.parquet`` this prints both calls' seconds (median of 3, the separation
cache cleared before each, as in a fresh process) and the values. ``OLD_certificate.py`` (e.g.
``git show 18829c5:planner/certificate.py > /tmp/old.py``) is timed the same way, interleaved
with the current module, with its calls as the plan command made them (``refine = 0``).
"""

from __future__ import annotations

import importlib.util
import statistics
import sys
import time
from pathlib import Path

import planner.certificate as current
from envelope.envelope_file import load_envelope
from planner.cw import ClohessyWiltshire
from planner.sensors import QuadraticSensor
from planner.trajectories import read_trajectories


def _load(path: str):
    spec = importlib.util.spec_from_file_location("certificate_before", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


def _time(fn, reps: int = 3) -> tuple[float, object]:
    seconds, out = [], None
    for _ in range(reps):
        current._SEPARATION_CACHE.clear()
        t0 = time.perf_counter()
        out = fn()
        seconds.append(time.perf_counter() - t0)
    return statistics.median(seconds), out


def main(run_dir: str, envelope: str, dt: str, eps: str, old: str | None = None) -> None:
    model = ClohessyWiltshire(float(dt))
    sensor = QuadraticSensor.from_envelope(load_envelope(Path(envelope)))
    runs = read_trajectories(Path(run_dir) / "trajectories.parquet")
    e = float(eps)
    modules = [("now", current, {})] + ([("before", _load(old), {"refine": 0})] if old else [])
    print("| run | code | surrogate set-up s | D_lower s | D_lower | surrogate |")
    print("| --- | --- | --- | --- | --- | --- |")
    for run, traj in enumerate(runs):
        X, U = traj.X, traj.U
        T = U.shape[0]
        for name, mod, kw in modules:
            t_sur, sur = _time(lambda m=mod, T=T: m.CertificateSurrogate(model, sensor, T, e))
            t_cert, cert = _time(
                lambda m=mod, k=kw, X=X, U=U: m.certified_D_lower(model, sensor, X, U, e, **k)
            )
            print(
                f"| {run} | {name} | {t_sur:.3f} | {t_cert:.3f} | {cert.value:.3f} | "
                f"{sur.value(X):.3f} |",
                flush=True,
            )


if __name__ == "__main__":
    main(*sys.argv[1:6])
