"""Robustness of the rendezvous SCvx on seeded random starts (issue 18), printed.

`python benchmarks/bench_random_starts.py SEED [--count N] [--lambda-obs L]`: plans
``lambda_obs = L`` from ``N`` starts of :func:`planner.rendezvous_scenario.random_starts` on the
default 150-node scenario with the shipped envelope, and prints how many converged, the SCvx
iteration counts, the smallest inter-sample keep-out margin and which solver took the
subproblems (fallbacks counted). Use a seed the tests do not use
(they use 7) to measure on starts no setting was chosen on.
"""

from __future__ import annotations

import argparse
from collections import Counter

import numpy as np

from planner.rendezvous import Rendezvous, default_envelope
from planner.rendezvous_scenario import RendezvousScenario, random_starts


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("seed", type=int)
    parser.add_argument("--count", type=int, default=50)
    parser.add_argument("--lambda-obs", type=float, default=1.0)
    args = parser.parse_args()
    rz = Rendezvous(RendezvousScenario(), default_envelope())
    plans = [rz.plan(args.lambda_obs, x0) for x0 in random_starts(args.count, seed=args.seed)]
    its = [p.scvx.iterations for p in plans]
    steps = [h for p in plans for h in p.scvx.history]
    used = Counter(h["solver"] for h in steps)
    fallbacks = sum(bool(h["solver_failures"]) for h in steps)
    print(
        f"seed {args.seed}: {sum(p.converged for p in plans)}/{args.count} converged, "
        f"iterations median {int(np.median(its))} max {max(its)}, "
        f"min intersample margin {min(p.min_intersample_margin for p in plans):.3g} m; "
        f"{len(steps)} subproblems, solved by {dict(used)}, {fallbacks} after a fallback"
    )


if __name__ == "__main__":
    main()
