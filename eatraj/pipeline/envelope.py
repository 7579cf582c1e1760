"""Pipeline stage ``envelope``: the envelope fit of the measure stage's dataset.

Runs ``eatraj envelope fit`` with the ``[envelope]`` options on ``measure/dataset-<hash>/``
into ``envelope/`` (``envelope.json``, per-estimator files, ``summary.json``, the fit figure);
its summary holds the primary estimator's diagnostics (coverage, violation, coordinates).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path
from typing import Any

from eatraj.pipeline.context import Context, keep_only
from eatraj.stages import Stage

DIAGNOSTICS = (
    "coverage_train",
    "coverage_holdout",
    "sample_coverage_train",
    "sample_coverage_holdout",
    "mean_gap_train",
    "max_violation",
    "min_eig_Q",
    "coords",
    "dropped_coords",
)
"""The primary estimator's diagnostics copied into the stage summary."""


def _run(ctx: Context, stage_dir: Path, results: dict[str, Any]) -> dict[str, Any]:
    from eatraj.commands.envelope import run_fit

    keep_only(stage_dir, set())
    env_cfg = ctx.cfg.envelope
    options = {f.name: getattr(env_cfg, f.name) for f in dataclasses.fields(env_cfg)}
    options |= {"data": ctx.out / results["measure"]["dataset"], "out": stage_dir}
    run_fit(argparse.Namespace(config=None, **options))
    fit = json.loads((stage_dir / "summary.json").read_text())
    name = fit["primary_estimator"]
    diag = fit["estimators"][name]["diagnostics"]
    return {
        "estimator": name,
        "envelope_file": "envelope/envelope.json",
        "figure": f"envelope/fit-{name}.png",
        "states": fit["dataset"]["n_states"],
        "rejection_rate": fit["dataset"]["rejection_rate"],
        **{k: diag.get(k) for k in DIAGNOSTICS},
    }


def stage(ctx: Context) -> Stage:
    """The envelope stage of ``ctx`` (see the module docstring)."""
    return Stage("envelope", ctx.cfg.envelope, lambda d, r: _run(ctx, d, r))
