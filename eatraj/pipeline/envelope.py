"""Pipeline stage ``envelope``: the envelope fit of the measure stage's dataset.

:func:`envelope.fit_dataset.fit_dataset` with the ``[envelope]`` options on
``measure/dataset-<hash>/``, written into ``envelope/`` (``envelope.json``, per-estimator files,
``summary.json``, ``states.parquet``, the fit figure); the stage summary holds the primary
estimator's diagnostics (coverage, violation, coordinates).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from eatraj import package_version
from eatraj.config import to_dict
from eatraj.pipeline.context import Context
from eatraj.stages import Stage
from render.outputs import RunWriter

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
    "calibration",
    "calibrated_holdout",
)
"""The primary estimator's diagnostics copied into the stage summary."""


def _run(ctx: Context, stage_dir: Path, results: dict[str, Any]) -> dict[str, Any]:
    from envelope.fit_dataset import fit_dataset

    data = ctx.out / results["measure"]["dataset"]
    version = package_version()
    fit = fit_dataset(data, ctx.cfg.envelope, version)
    config = to_dict(ctx.cfg.envelope) | {"data": str(data), "out": str(stage_dir)}
    with RunWriter(stage_dir) as run:
        fit.write(run, config, version)
    diag = fit.estimators[fit.primary]["diagnostics"]
    return {
        "estimator": fit.primary,
        "envelope_file": "envelope/envelope.json",
        "figure": f"envelope/fit-{fit.primary}.png",
        "states": fit.dataset["n_states"],
        "rejection_rate": fit.dataset["rejection_rate"],
        **{k: diag.get(k) for k in DIAGNOSTICS},
    }


def stage(ctx: Context) -> Stage:
    """The envelope stage of ``ctx`` (see the module docstring)."""
    return Stage("envelope", ctx.cfg.envelope, lambda d, r: _run(ctx, d, r))
