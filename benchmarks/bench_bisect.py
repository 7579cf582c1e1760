"""One measurement of a dependency bisect (issue 22): prints one JSON line with the versions.

Run it with the interpreter of each venv (or each ``PYTHONPATH`` overlay of older releases) in
turn, alternating, and compare the lines. Cases:

* ``render``: bench_render.py's raw ``getCameraImage`` and in-process ``Scene.render`` cases on
  ``--samples`` samples, best of 2; CPU and wall milliseconds per sample;
* ``rendezvous``: the SCvx solve of the default ``lambda_obs = 1`` plan, compiled once, one
  warm-up solve, then ``--repeats`` solves (certificate and Monte Carlo not timed); median CPU
  and wall seconds and the iterations;
* ``render-loop``: only the in-process render loop, run inside ``functools.reduce`` so that
  ``valgrind --tool=callgrind --collect-atstart=no --toggle-collect=functools_reduce`` counts the
  loop's instructions and nothing else (deterministic, whatever the load).

    python benchmarks/bench_bisect.py render --samples 480
    python benchmarks/bench_bisect.py rendezvous --repeats 3
    valgrind --tool=callgrind --collect-atstart=no --toggle-collect=functools_reduce \\
        python benchmarks/bench_bisect.py render-loop --samples 64
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import statistics
import sys
import time
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

PACKAGES = ("numpy", "scipy", "opencv-python-headless", "pybullet", "cvxpy", "qoco", "clarabel")


def versions() -> dict[str, str]:
    """Installed versions of :data:`PACKAGES` (``"-"`` for a missing one)."""
    found = {}
    for name in PACKAGES:
        try:
            found[name] = version(name)
        except PackageNotFoundError:
            found[name] = "-"
    return found


def render(samples: int, loop_only: bool) -> dict[str, float]:
    """Raw and in-process render CPU / wall ms per sample (best of 2), or only the loop."""
    import bench_render as br

    from render.scene import Scene, SceneConfig

    states = br._states(max(samples, 8), 8)
    scene = Scene(SceneConfig())
    scene.render(states[0], seed=0)
    if loop_only:
        functools.reduce(lambda _, i: scene.render(states[i // 8], seed=i), range(samples), None)
        return {}
    out: dict[str, float] = {}
    for _ in range(2):
        for key, run in (("raw", br.raw), ("scene", br.in_process)):
            m = run(scene, states, 8)
            cpu, wall = m["cpu_ms"], 1e3 / m["rate"]
            out[f"{key}_cpu_ms"] = min(cpu, out.get(f"{key}_cpu_ms", cpu))
            out[f"{key}_wall_ms"] = min(wall, out.get(f"{key}_wall_ms", wall))
    return out


def rendezvous(repeats: int) -> dict[str, object]:
    """Median CPU / wall seconds of the default ``lambda_obs = 1`` SCvx solve."""
    from planner.rendezvous import Rendezvous, RendezvousScenario, default_envelope
    from planner.rendezvous_scenario import RENDEZVOUS_SCVX

    rz = Rendezvous(RendezvousScenario(), default_envelope(), RENDEZVOUS_SCVX)
    x0 = np.asarray(rz.scenario.x0)
    rz.lambda_obs.value = 1.0
    X_ref, U0 = rz.initial_reference(x0)
    solver = rz.solver_for(1.0)
    solver.solve(x0, X_ref, U0)
    cpu, wall, iterations = [], [], []
    for _ in range(repeats):
        c, w = time.process_time(), time.perf_counter()
        result = solver.solve(x0, X_ref, U0)
        cpu.append(time.process_time() - c)
        wall.append(time.perf_counter() - w)
        iterations.append(result.iterations)
    return {"cpu_s": statistics.median(cpu), "wall_s": statistics.median(wall), "its": iterations}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("case", choices=["render", "rendezvous", "render-loop"])
    parser.add_argument("--samples", type=int, default=480, help="render samples")
    parser.add_argument("--repeats", type=int, default=3, help="rendezvous solves")
    args = parser.parse_args()
    if args.case == "rendezvous":
        measured = rendezvous(args.repeats)
    else:
        measured = render(args.samples, args.case == "render-loop")
    line = {"case": args.case, "versions": versions(), **measured}
    print(json.dumps({**line, "load": os.getloadavg()[0]}))


if __name__ == "__main__":
    main()
