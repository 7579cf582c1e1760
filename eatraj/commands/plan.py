"""``eatraj plan SCENARIO``: estimation-aware planning; scenarios live in :mod:`eatraj.plans`."""

from __future__ import annotations

import argparse
import importlib
import pkgutil

from eatraj import plans
from eatraj.job_options import add_group


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``plan`` and one sub-parser per scenario module in :mod:`eatraj.plans`."""
    scenarios = add_group(
        subparsers,
        "plan",
        "estimation-aware trajectory planning",
        "Plan estimation-aware trajectories for a scenario and evaluate them with observer Monte "
        "Carlo.",
        "SCENARIO",
    )
    for info in sorted(pkgutil.iter_modules(plans.__path__), key=lambda m: m.name):
        importlib.import_module(f"{plans.__name__}.{info.name}").register(scenarios)
