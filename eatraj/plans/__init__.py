"""Scenarios of ``eatraj plan``: each module here defines ``register(subparsers)``.

The scenarios share their command line (:func:`add_plan_arguments`: the swept weight,
``--rollouts``, ``--seed``, ``--config``, ``--out``), its checks (:func:`check_plan`) and its
resolution (:func:`resolve_plan`: the TOML file, the flags over it, ``--out`` checked before any
planning). Each scenario's config nests the planner's own dataclasses as TOML tables
(``[scenario]``, ...), which validate themselves.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from pathlib import Path
from typing import Any


def add_plan_arguments(
    parser: argparse.ArgumentParser, sweep: str, sweep_help: str, handler: Callable
) -> None:
    """Add the flags every scenario has: ``--<sweep>`` (the swept weights, e.g. ``gamma``),
    ``--rollouts``, ``--seed``, ``--no-figures``, ``--config`` and ``--out``; ``handler`` runs
    the command."""
    flag = "--" + sweep.replace("_", "-")
    parser.add_argument(flag, dest=sweep, type=float, nargs="+", default=None, help=sweep_help)
    parser.add_argument("--rollouts", type=int, default=None, help="Monte Carlo roll-outs per plan")
    parser.add_argument("--seed", type=int, default=None, help="root seed of the Monte Carlo")
    parser.add_argument(
        "--no-figures",
        dest="figures",
        action="store_false",
        default=None,
        help="write no PNG figures (the TOML key figures = false)",
    )
    parser.add_argument("--config", type=Path, default=None, help="TOML file with these options")
    parser.add_argument("--out", type=Path, required=True, help="run directory")
    parser.set_defaults(func=handler)


def check_plan(sweep: str, values: list[float], limit: float, rollouts: int, seed: int) -> None:
    """Raise ``ValueError`` for a bad swept weight ``sweep`` (empty, negative, non-finite, above
    ``limit``), fewer than one or too many roll-outs, or a negative seed."""
    from eatraj.config import check_sweep
    from eatraj.limits import check_rollouts, check_sweep_bound

    check_sweep(sweep, values)
    if rollouts < 1:
        raise ValueError(f"rollouts must be >= 1, got {rollouts}")
    check_sweep_bound(sweep, values, limit)
    check_rollouts(rollouts)
    if seed < 0:
        raise ValueError(f"seed must be >= 0, got {seed}")


def resolve_plan(config_cls: type, args: argparse.Namespace, keys: tuple[str, ...]) -> Any:
    """The scenario's config: ``args.config`` with the flags ``keys`` over it; ``--out`` is
    checked first (a file there, or no write access, is refused before any planning)."""
    from eatraj.config import resolve
    from render.outputs import check_out_dir

    keys = (*keys, "figures")
    cfg = resolve(config_cls, args.config, {key: getattr(args, key) for key in keys})
    check_out_dir(args.out)
    return cfg
