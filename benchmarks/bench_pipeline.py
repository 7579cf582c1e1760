"""Per-stage wall time of ``eatraj pipeline``, fresh and re-run (stage skipping).

Runs the pipeline on a config (default: the embedded default) into a fresh directory (``--out``
must be new or empty; nothing is removed), prints each stage's wall seconds and the jobs' sample
rates, then runs it again unchanged and prints the re-run time. Measures only; asserts nothing.

    python benchmarks/bench_pipeline.py [--config FILE] [--workers N] [--out DIR]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

from eatraj.cli import main
from eatraj.pipeline.chain import SUMMARY
from eatraj.stages import read_marker
from render.checked_records import read_checked_json


def _run(args: list[str]) -> float:
    start = time.perf_counter()
    code = main(args)
    if code != 0:
        sys.exit(f"pipeline failed with exit code {code}")
    return time.perf_counter() - start


def bench(config: Path | None, workers: int | None, out: Path) -> None:
    args = ["pipeline", "--out", str(out)]
    args += ["--config", str(config)] if config else []
    args += ["--workers", str(workers)] if workers is not None else []
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        sys.exit(f"bench_pipeline: --out {out} is not a new or empty directory (nothing removed)")
    fresh = _run(args)
    # Records this run has just written: their checksums are verified.
    summary = read_checked_json(out / SUMMARY)
    measure = read_marker(out / "measure")["summary"]
    evaluate = read_marker(out / "evaluate")["summary"]
    rerun = _run(args)
    print(f"\n{'stage':<10} {'wall s':>8}")
    for name, stage in summary["stages"].items():
        print(f"{name:<10} {stage['seconds']:>8.1f}")
    print(f"{'total':<10} {summary['total_seconds']:>8.1f}  (command {fresh:.1f} s)")
    n_eval = evaluate["inside"]["n_measurements"]
    for name, n, job in (
        ("measure job", measure["samples"], measure),
        ("perception-in-the-loop job", n_eval, evaluate),
    ):
        print(
            f"{name}: {n} samples, {job['job_seconds']:.1f} s wall "
            f"({n / job['job_seconds']:.1f} samples/s), {job['worker_seconds']:.1f} worker s "
            f"({1e3 * job['worker_seconds'] / n:.2f} ms/sample/worker)"
        )
    print(f"re-run with nothing changed: {rerun:.2f} s")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", type=Path, default=None)
    parser.add_argument("--workers", type=int, default=None)
    parser.add_argument("--out", type=Path, default=None, help="run directory (default: a temp)")
    a = parser.parse_args()
    out = a.out or Path(tempfile.mkdtemp(prefix="bench-pipeline-")) / "run"
    bench(a.config, a.workers, out)
