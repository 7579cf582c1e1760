"""``eatraj envelope fit|show``: fit the convex quadratic size envelope to a measurement dataset.

``fit`` reads a measurement dataset directory (conventions.md), computes the per-state error
statistics and size estimators, fits ``Lambda(x) = x' Q x + b' x + c`` for each requested
estimator, and writes to ``--out``: ``envelope.json`` (the first estimator; the file the
planner loads), ``envelope-<estimator>.json`` for every estimator, ``summary.json`` (dataset,
resolved config, diagnostics per estimator, lp against lsq), ``states.parquet`` (the per-state
statistics with the training/held-out flag) and ``fit-<estimator>.png``. ``show`` prints an
envelope file.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from eatraj.config import to_dict
from eatraj.job_options import add_command, add_group, add_schema_flags, resolve_job
from envelope.options import ESTIMATOR_NAMES, EnvelopeOptions


@dataclass(frozen=True)
class EnvelopeFitConfig(EnvelopeOptions):
    """Options of ``eatraj envelope fit`` (see docs/envelope.md): the envelope package's
    :class:`envelope.options.EnvelopeOptions` with the dataset and output directories."""

    data: Path | None = None
    out: Path | None = None


FIT_FLAGS: tuple[tuple[str, dict[str, Any], str], ...] = (
    (
        "form",
        {},
        "lp: total gap, diagonally dominant Q, HiGHS; lsq: squared gap, PSD cone (eq:envqp)",
    ),
    (
        "estimators",
        {"metavar": "NAME"},
        f"size estimator(s), first one -> envelope.json: {', '.join(ESTIMATOR_NAMES)}",
    ),
    ("coords", {"metavar": "XK"}, "state coordinates in the quadratic"),
    ("holdout", {}, "share of states held out"),
    ("margin", {}, "metres added to every target"),
    ("max_gap", {}, "cap on Lambda - L at every training state (metres)"),
    (
        "weight",
        {},
        "per-state weight in the objective (samples: accepted sample count; relative: 1/L^2, "
        "with lsq the squared relative gap)",
    ),
    (
        "empty_states",
        {},
        "grid states whose samples were all rejected: an error or left out of the fit (counted "
        "in summary.json)",
    ),
    ("method", {}, "direct solve or constraint generation (auto: cg above 2000 states)"),
    ("compare", {}, "also fit the other form and compare"),
    ("figures", {}, "write the figures"),
    ("seed", {}, "seed of the holdout split"),
    ("lsq_solver", {}, "conic solver of the lsq form"),
    ("quantile_level", {"metavar": "Q"}, "level of the quantile estimator"),
    ("bound_level", {"metavar": "Q"}, "quantile level the bound estimator covers"),
    ("bound_confidence", {"metavar": "C"}, "probability with which the bound holds"),
    ("calibrate", {}, "split-conformal calibration: P(||z|| <= Lambda(x)) >= 1 - alpha"),
    ("alpha", {}, "miscoverage level of the calibration"),
    ("calibration", {"metavar": "SHARE"}, "share of the training states that calibrate"),
    (
        "calibration_range_edges_m",
        {"metavar": "R"},
        "interior range edges (m) of the cells that calibrate separately (the largest scale "
        "applies)",
    ),
    (
        "calibration_sun_edges_deg",
        {"metavar": "DEG"},
        "interior Sun-angle edges (deg) of the cells that calibrate separately",
    ),
    ("symmetry", {"metavar": "AXIS"}, "declared mirror axes imposed on the fit: x, y, z"),
)
"""``envelope fit``'s option flags: :class:`EnvelopeFitConfig` field, argparse keywords beyond
those its type gives (:func:`eatraj.job_options.add_schema_flags`), help (the flag is the field
with dashes; ``estimators`` is ``--estimator``; the help's default is the dataclass default)."""


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``envelope fit`` and ``envelope show``."""
    sub = add_group(
        subparsers,
        "envelope",
        "fit the convex quadratic envelope of the measurement-set size",
        "Per-state error statistics and convex quadratic size envelopes.",
        "SUBCOMMAND",
    )
    fit = sub.add_parser(
        "fit",
        help="fit an envelope to a measurement dataset",
        description="Fit Lambda(x) = x'Qx + b'x + c (Q PSD) above the per-state size estimates "
        "of a measurement dataset; write envelope.json, summary.json and figures to --out.",
    )
    fit.add_argument("--data", type=Path, metavar="DIR", help="measurement dataset directory")
    fit.add_argument("--out", type=Path, metavar="DIR", help="run directory for the results")
    fit.add_argument(
        "--config", type=Path, metavar="FILE", help="TOML file with any of these options"
    )
    add_schema_flags(
        fit, EnvelopeFitConfig, FIT_FLAGS, show_defaults=True, names={"estimators": "--estimator"}
    )
    fit.set_defaults(func=run_fit)
    show = add_command(
        sub,
        "show",
        run_show,
        "print an envelope file",
        "Print an envelope JSON file readably (validated as the planner loads it).",
    )
    show.add_argument("file", type=Path, help="envelope JSON file")


def run_fit(args: argparse.Namespace) -> int:
    """Handler of ``eatraj envelope fit``: check ``--data`` and ``--out``, fit, write."""
    from eatraj import package_version
    from envelope.fit_dataset import fit_dataset
    from render.outputs import RunWriter, check_out_dir

    cfg = resolve_job(EnvelopeFitConfig, args)
    if cfg.data is None:
        raise ValueError("no dataset: give --data DIR (or data in the config file)")
    if cfg.out is None:
        raise ValueError("no output directory: give --out DIR (or out in the config file)")
    check_out_dir(Path(cfg.out), "--out", inputs={"--data": Path(cfg.data)})
    version = package_version()
    fit = fit_dataset(Path(cfg.data), cfg, version)
    with RunWriter(Path(cfg.out)) as run:
        fit.write(run, to_dict(cfg), version)
    print(fit.table())
    print(f"wrote {Path(cfg.out) / 'envelope.json'} (estimator {fit.primary})")
    return 0


def run_show(args: argparse.Namespace) -> int:
    """Handler of ``eatraj envelope show``."""
    from envelope.envelope_file import describe, load_envelope

    print(describe(load_envelope(args.file), args.file))
    return 0
