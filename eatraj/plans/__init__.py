"""Scenarios of ``eatraj plan``: each module here defines ``register(subparsers)``.

The scenarios share their command line (:func:`add_plan_command`: the swept weight,
``--rollouts``, ``--seed``, ``--config``, ``--out``), its checks (:func:`check_plan`) and its
resolution (:func:`resolve_plan`: the TOML file, the flags of the config's fields over it, as
for every command, ``--out`` checked before any planning). Each scenario's config nests the planner's own dataclasses as TOML tables
(``[scenario]``, ...), which validate themselves.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from typing import Any

from eatraj.config import check_sweep
from eatraj.job_options import add_command, resolve_job
from eatraj.limits import check_rollouts, check_sweep_bound


def add_plan_command(
    subparsers: argparse._SubParsersAction,
    name: str,
    handler: Callable[[argparse.Namespace], int],
    summary: str,
    description: str,
    sweep: str,
    sweep_help: str,
) -> argparse.ArgumentParser:
    """Add the scenario command ``name`` running ``handler`` (:func:`eatraj.job_options.add_command`
    with ``--config`` and ``--out``) with the flags every scenario has: ``--<sweep>`` (the swept
    weights, e.g. ``gamma``), ``--rollouts``, ``--seed`` and ``--no-figures``."""
    parser = add_command(
        subparsers,
        name,
        handler,
        summary,
        description,
        config="TOML file with these options",
        out="run directory",
    )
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
    return parser


def check_plan(sweep: str, values: list[float], limit: float, rollouts: int, seed: int) -> None:
    """Raise ``ValueError`` for a bad swept weight ``sweep`` (empty, negative, non-finite, above
    ``limit``), fewer than one or too many roll-outs, or a negative seed."""
    check_sweep(sweep, values)
    if rollouts < 1:
        raise ValueError(f"rollouts must be >= 1, got {rollouts}")
    check_sweep_bound(sweep, values, limit)
    check_rollouts(rollouts)
    if seed < 0:
        raise ValueError(f"seed must be >= 0, got {seed}")


def resolve_plan(config_cls: type, args: argparse.Namespace) -> Any:
    """The scenario's config: ``args.config`` with the flags of its fields over it
    (:func:`eatraj.job_options.resolve_job`); ``--out`` is checked before any planning (a file
    there, or no write access, is refused)."""
    from render.outputs import check_out_dir

    cfg = resolve_job(config_cls, args)
    check_out_dir(args.out)
    return cfg
