"""Start-up cost of the ``eatraj`` command line: whole processes against in-process work.

Measures, with the console script next to this interpreter (``<venv>/bin/eatraj``):

* ``eatraj --help``: wall seconds of the whole process, several runs;
* a bad-input error (``eatraj plan rendezvous --rollouts 0 --out DIR``: one error line, exit 1):
  wall seconds of the whole process;
* ``eatraj plan rendezvous --lambda-obs 1 --rollouts 1 --no-figures --out DIR`` as a process
  (wall, and CPU seconds of the child from ``resource.getrusage(RUSAGE_CHILDREN)``);
* the same command in this warm interpreter (``eatraj.cli.main([...])`` after one warm-up call,
  so imports are paid once and every call builds, compiles and plans anew), wall and CPU, twice:
  with the process-wide cache of the certificate's separation multipliers
  (``planner.certificate.separation_multipliers``, one SDP per dynamics) emptied before each
  call, which is the work one command does, and with it kept (a long-lived library user's case);
* the ratio process / in-process (issue 22: at most 2), against each.

Processes and in-process calls alternate, so both see the same load; medians are printed.
Nothing is asserted: machines are noisy (and the CPU columns are the load-robust ones).

    python benchmarks/bench_startup.py [--repeats 3] [--help-runs 5]
"""

from __future__ import annotations

import argparse
import contextlib
import io
import os
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

PLAN = ["plan", "rendezvous", "--lambda-obs", "1", "--rollouts", "1", "--no-figures", "--out"]
"""The plan command of issue 22's Must-show (``--out DIR`` appended)."""
BAD = ["plan", "rendezvous", "--rollouts", "0", "--out"]
"""A bad-input command: refused with one error line, exit 1."""


def console_script() -> str:
    """The ``eatraj`` script installed beside this interpreter (falls back to ``PATH``)."""
    local = Path(sys.executable).parent / "eatraj"
    found = str(local) if local.exists() else shutil.which("eatraj")
    if found is None:
        raise SystemExit("bench_startup: no eatraj console script found (run setup.sh)")
    return found


def _children_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def process(argv: Sequence[str], expect: int = 0) -> tuple[float, float]:
    """Run ``eatraj ARGV`` as a process: (wall s, CPU s of the child)."""
    cpu, wall = _children_cpu(), time.perf_counter()
    done = subprocess.run([console_script(), *argv], capture_output=True, text=True)
    wall, cpu = time.perf_counter() - wall, _children_cpu() - cpu
    if done.returncode != expect:
        raise SystemExit(f"bench_startup: {argv} exited {done.returncode}: {done.stderr[-500:]}")
    return wall, cpu


def in_process(argv: Sequence[str], fresh: bool = True) -> tuple[float, float]:
    """Run ``eatraj.cli.main(ARGV)`` in this interpreter: (wall s, CPU s); its log is muted.
    ``fresh``: empty the separation-multiplier cache first, so the call solves the SDP that
    every new process solves (otherwise a repeat reuses the warm-up's answer)."""
    from eatraj.cli import main
    from planner import certificate

    if fresh:
        certificate._SEPARATION_CACHE.clear()
    sink = io.StringIO()
    cpu, wall = time.process_time(), time.perf_counter()
    with contextlib.redirect_stderr(sink):
        code = main(list(argv))
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    if code != 0:
        raise SystemExit(f"bench_startup: in-process {argv} returned {code}: {sink.getvalue()}")
    return wall, cpu


def _median(pairs: list[tuple[float, float]]) -> tuple[float, float]:
    return statistics.median(p[0] for p in pairs), statistics.median(p[1] for p in pairs)


def _runs(pairs: list[tuple[float, float]]) -> str:
    return ", ".join(f"{w:.2f}" for w, _ in pairs)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3, help="plan runs of each kind")
    parser.add_argument("--help-runs", type=int, default=5, help="eatraj --help runs")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench-startup-") as tmp:
        root = Path(tmp)
        helps = [process(["--help"]) for _ in range(args.help_runs)]
        bads = [process([*BAD, str(root / f"bad{i}")], expect=1) for i in range(args.help_runs)]
        in_process([*PLAN, str(root / "warm-up")])  # imports and first compile paid here
        procs, inproc, cached = [], [], []
        for i in range(args.repeats):  # alternating, so that all three see the same load
            procs.append(process([*PLAN, str(root / f"p{i}")]))
            inproc.append(in_process([*PLAN, str(root / f"i{i}")]))
            cached.append(in_process([*PLAN, str(root / f"c{i}")], fresh=False))
    (hw, hc), (bw, bc) = _median(helps), _median(bads)
    (pw, pc), (iw, ic), (cw, cc) = _median(procs), _median(inproc), _median(cached)
    print(
        f"{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f}; eatraj = {console_script()}"
    )
    print("| what | wall s (median) | CPU s (median) | runs (wall s) |")
    print("| --- | ---: | ---: | --- |")
    print(f"| `eatraj --help` | {hw:.2f} | {hc:.2f} | {_runs(helps)} |")
    print(f"| bad input (`{' '.join(BAD)} DIR`) | {bw:.2f} | {bc:.2f} | {_runs(bads)} |")
    print(f"| `eatraj {' '.join(PLAN)} DIR`, process | {pw:.2f} | {pc:.2f} | {_runs(procs)} |")
    print(f"| the same in-process (`eatraj.cli.main`) | {iw:.2f} | {ic:.2f} | {_runs(inproc)} |")
    print(f"| in-process, separation multipliers cached | {cw:.2f} | {cc:.2f} | {_runs(cached)} |")
    print(f"ratio process / in-process: wall {pw / iw:.2f}, CPU {pc / ic:.2f} (target <= 2)")
    print(f"ratio process / in-process with the cache: wall {pw / cw:.2f}, CPU {pc / cc:.2f}")


if __name__ == "__main__":
    main()
