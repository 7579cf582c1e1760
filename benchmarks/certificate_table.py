"""D_O (optimized) next to the certified bound, its planner surrogate and Eq:Obs_lb2, against eps.

Usage::

    python benchmarks/certificate_table.py RUN_DIR ENVELOPE.json DT EPS[,EPS...]

``RUN_DIR`` holds the ``trajectories.parquet`` of ``eatraj plan rendezvous`` (or of the
pipeline's plan stage). Prints one markdown row per plan and ``eps``: ``D_O`` (dense sampling
plus 20 Powell starts, :func:`planner.observability.optimized_D_O`), the certificate
(:func:`planner.certificate.certified_D_lower`) with its form and the sum of its node weights
``theta``, the surrogate the planner maximizes (:class:`planner.certificate.CertificateSurrogate`),
the stacked bound of Eq:Obs_lb2, the two terms of the certificate (separation ``lambda_min(K)
eps``, ``sum_t theta_t 2 Lambda_t``) and the certificate's seconds.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

from envelope.envelope_file import load_envelope
from planner.certificate import CertificateSurrogate, certified_D_lower
from planner.cw import ClohessyWiltshire
from planner.observability import D_lower, optimized_D_O
from planner.sensors import QuadraticSensor
from planner.trajectories import read_trajectories


def main(run_dir: str, envelope: str, dt: str, eps_list: str) -> None:
    model = ClohessyWiltshire(float(dt))
    sensor = QuadraticSensor.from_envelope(load_envelope(Path(envelope)))
    runs = read_trajectories(Path(run_dir) / "trajectories.parquet")
    print(
        "| run | eps | D_O | D_lower (cert.) | form, sum theta | surrogate | stacked Eq:Obs_lb2 |"
        " separation | sum theta 2 Lambda | cert. s |"
    )
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for run, traj in enumerate(runs):
        X, U = traj.X, traj.U
        T = U.shape[0]
        A = np.broadcast_to(model.A, (T, 6, 6))
        for eps in (float(e) for e in eps_list.split(",")):
            t0 = time.perf_counter()
            cert = certified_D_lower(model, sensor, X, U, eps)
            seconds = time.perf_counter() - t0
            D_O, _ = optimized_D_O(model, sensor, X, U, eps, starts=20, extra=cert.d[None])
            sur = CertificateSurrogate(model, sensor, T, eps)
            stacked = D_lower(sensor, X, A, model.C, eps, "stacked", "exact", clip=False)
            print(
                f"| {run} | {eps:g} | {D_O:.3f} | {cert.value:.3f} ({cert.bound:.2f}) | "
                f"{cert.form}, {cert.weights.sum():.1f} | {sur.value(X):.2f} | {stacked:.1f} | "
                f"{cert.separation * eps:.2f} | {cert.uncertainty:.2f} | {seconds:.2f} |",
                flush=True,
            )


if __name__ == "__main__":
    main(*sys.argv[1:5])
