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
import datetime as dt
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from eatraj.config import resolve, to_dict

COORDS = tuple(f"x{i}" for i in range(6))
ESTIMATOR_NAMES = ("paper", "subgaussian", "max", "quantile", "bound")


@dataclass(frozen=True)
class EnvelopeFitConfig:
    """Options of ``eatraj envelope fit`` (see docs/envelope.md)."""

    data: Path | None = None
    out: Path | None = None
    form: Literal["lp", "lsq"] = "lp"
    estimators: list[str] = field(default_factory=lambda: ["max"])
    coords: list[str] = field(default_factory=lambda: list(COORDS))
    holdout: float = 0.2
    margin: float = 0.0
    max_gap: float | None = None
    weight: Literal["uniform", "samples"] = "uniform"
    empty_states: Literal["error", "drop"] = "error"
    method: Literal["auto", "direct", "cg"] = "auto"
    compare: bool = True
    seed: int = 0
    lsq_solver: Literal["CLARABEL", "SCS"] = "CLARABEL"
    quantile_level: float = 0.95
    bound_level: float = 0.95
    bound_confidence: float = 0.95
    figures: bool = True

    def __post_init__(self) -> None:
        if not self.estimators:
            raise ValueError("estimators: give at least one")
        for name in self.estimators:
            if name not in ESTIMATOR_NAMES:
                raise ValueError(
                    f"estimators: unknown '{name}' (known: {', '.join(ESTIMATOR_NAMES)})"
                )
        if len(set(self.estimators)) != len(self.estimators):
            raise ValueError("estimators: each estimator once")
        if not self.coords or len(set(self.coords)) != len(self.coords):
            raise ValueError("coords: give distinct coordinates")
        for name in self.coords:
            if name not in COORDS:
                raise ValueError(f"coords: unknown '{name}' (known: {', '.join(COORDS)})")
        if not 0.0 <= self.holdout < 1.0:
            raise ValueError(f"holdout must lie in [0, 1), got {self.holdout}")
        if self.margin < 0:
            raise ValueError(f"margin must be >= 0, got {self.margin}")
        if self.max_gap is not None and self.max_gap <= self.margin:
            raise ValueError(
                f"infeasible options: max_gap={self.max_gap} must exceed margin={self.margin}"
            )
        for name in ("quantile_level", "bound_level", "bound_confidence"):
            if not 0.0 < getattr(self, name) < 1.0:
                raise ValueError(f"{name} must lie in (0, 1), got {getattr(self, name)}")


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``envelope fit`` and ``envelope show``."""
    parser = subparsers.add_parser(
        "envelope",
        help="fit the convex quadratic envelope of the measurement-set size",
        description="Per-state error statistics and convex quadratic size envelopes.",
    )
    sub = parser.add_subparsers(dest="subcommand", metavar="SUBCOMMAND", required=True)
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
    fit.add_argument(
        "--form",
        choices=["lp", "lsq"],
        help="lp (default): total gap, diagonally "
        "dominant Q, HiGHS; lsq: squared gap, PSD cone (eq:envqp)",
    )
    fit.add_argument(
        "--estimator",
        dest="estimators",
        nargs="+",
        metavar="NAME",
        help=f"size estimator(s), first one -> envelope.json: {', '.join(ESTIMATOR_NAMES)} "
        "(default: max)",
    )
    fit.add_argument(
        "--coords",
        nargs="+",
        metavar="XK",
        help="state coordinates in the quadratic (default: x0 .. x5)",
    )
    fit.add_argument("--holdout", type=float, help="share of states held out (default 0.2)")
    fit.add_argument("--margin", type=float, help="metres added to every target (default 0)")
    fit.add_argument(
        "--max-gap",
        dest="max_gap",
        type=float,
        help="cap on Lambda - L at every training state (metres)",
    )
    fit.add_argument(
        "--weight",
        choices=["uniform", "samples"],
        help="per-state weight in the objective (samples: accepted sample count)",
    )
    fit.add_argument(
        "--empty-states",
        dest="empty_states",
        choices=["error", "drop"],
        help="grid states whose samples were all rejected: an error (default) or left out of "
        "the fit (counted in summary.json)",
    )
    fit.add_argument(
        "--method",
        choices=["auto", "direct", "cg"],
        help="direct solve or constraint generation (auto: cg above 2000 states)",
    )
    fit.add_argument(
        "--compare",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="also fit the other form and compare (default: on)",
    )
    fit.add_argument(
        "--figures",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="write the figures (default: on)",
    )
    fit.add_argument("--seed", type=int, help="seed of the holdout split (default 0)")
    fit.add_argument(
        "--lsq-solver",
        dest="lsq_solver",
        choices=["CLARABEL", "SCS"],
        help="conic solver of the lsq form (default CLARABEL)",
    )
    fit.add_argument(
        "--quantile-level",
        dest="quantile_level",
        type=float,
        metavar="Q",
        help="level of the quantile estimator (default 0.95)",
    )
    fit.add_argument(
        "--bound-level",
        dest="bound_level",
        type=float,
        metavar="Q",
        help="quantile level the bound estimator covers (default 0.95)",
    )
    fit.add_argument(
        "--bound-confidence",
        dest="bound_confidence",
        type=float,
        metavar="C",
        help="probability with which the bound holds (default 0.95)",
    )
    fit.set_defaults(func=run_fit)
    show = sub.add_parser(
        "show",
        help="print an envelope file",
        description="Print an envelope JSON file readably (validated as the planner loads it).",
    )
    show.add_argument("file", type=Path, help="envelope JSON file")
    show.set_defaults(func=run_show)


def _overrides(args: argparse.Namespace) -> dict[str, Any]:
    names = [f for f in EnvelopeFitConfig.__dataclass_fields__ if hasattr(args, f)]
    return {name: getattr(args, name) for name in names}


def run_fit(args: argparse.Namespace) -> int:
    """Handler of ``eatraj envelope fit``."""
    cfg = resolve(EnvelopeFitConfig, args.config, _overrides(args))
    if cfg.data is None:
        raise ValueError("no dataset: give --data DIR (or data in the config file)")
    if cfg.out is None:
        raise ValueError("no output directory: give --out DIR (or out in the config file)")
    import numpy as np

    from eatraj.outputs import RunWriter, package_version
    from envelope.dataset import read_dataset
    from envelope.diagnostics import compare_forms, envelope_diagnostics, holdout_split
    from envelope.envelope_file import validate_envelope
    from envelope.features import n_features
    from envelope.figures import plot_envelope
    from envelope.fit import FitOptions, fit_envelope
    from envelope.statistics import ESTIMATORS, EstimatorSettings, state_statistics

    dataset = read_dataset(cfg.data, drop_empty_states=cfg.empty_states == "drop")
    settings = EstimatorSettings(cfg.quantile_level, cfg.bound_level, cfg.bound_confidence)
    stats = state_statistics(dataset.frame, cfg.estimators, settings)
    M = len(stats.states)
    train, hold = holdout_split(M, cfg.holdout, cfg.seed)
    coords = [COORDS.index(c) for c in cfg.coords]
    need = n_features(len(coords))
    if train.size < need:
        raise ValueError(
            f"infeasible options: holdout={cfg.holdout} leaves {train.size} of {M} states for "
            f"training, the quadratic in {len(coords)} coordinates needs at least {need}"
        )
    X = stats.X()
    weights = np.ones(M) if cfg.weight == "uniform" else stats.states["n_accepted"].to_numpy(float)
    forms = [cfg.form] + ([f for f in ("lp", "lsq") if f != cfg.form] if cfg.compare else [])
    version = package_version()
    provenance = {
        "dataset": str(Path(cfg.data).resolve()),
        "manifest_hash": dataset.manifest_hash,
        "created": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
        "version": version,
    }
    results: dict[str, Any] = {}
    envelopes = {}
    for name in cfg.estimators:
        L = stats.sizes(name)
        fits = {}
        for form in forms:
            options = FitOptions(
                form=form,
                method=cfg.method,
                margin=cfg.margin,
                max_gap=cfg.max_gap,
                lsq_solver=cfg.lsq_solver,
            )
            fits[form] = fit_envelope(X[train], L[train], coords, weights[train], options)
        primary = fits[cfg.form]
        diag = envelope_diagnostics(
            primary, X, L, train, hold, stats.sample_state, stats.sample_norm
        )
        fit_info = {
            key: diag[key]
            for key in (
                "objective",
                "max_violation",
                "min_eig_Q",
                "n_points",
                "coverage_train",
                "coverage_holdout",
                "sample_coverage_holdout",
                "solver",
                "seconds",
                "method",
            )
        } | {"form": cfg.form, "margin": cfg.margin, "coords": diag["coords"]}
        env = primary.envelope(name, fit_info, provenance)
        validate_envelope(env, state_dim=6)
        envelopes[name] = env
        results[name] = {
            "description": ESTIMATORS[name],
            "envelope_file": f"envelope-{name}.json",
            "diagnostics": diag,
            "comparison": compare_forms(fits, X[train], L[train]) if len(fits) > 1 else None,
        }
    states = stats.states.assign(holdout=np.isin(np.arange(M), hold))
    summary = {
        "version": version,
        "config": to_dict(cfg),
        "dataset": {
            "path": provenance["dataset"],
            "manifest_hash": dataset.manifest_hash,
            "n_rows": len(dataset.frame) + dataset.n_dropped_rows,
            "n_states": M,
            "n_train": int(train.size),
            "n_holdout": int(hold.size),
            "n_accepted": int(stats.states["n_accepted"].sum()),
            "n_states_without_accepted": len(dataset.dropped_states),
            "states_without_accepted": dataset.dropped_states,
            "rejection_rate": float(
                1.0
                - stats.states["n_accepted"].sum() / (len(dataset.frame) + dataset.n_dropped_rows)
            ),
        },
        "primary_estimator": cfg.estimators[0],
        "envelope_file": "envelope.json",
        "estimators": results,
    }
    with RunWriter(cfg.out) as run:
        run.write_json("envelope.json", envelopes[cfg.estimators[0]].to_dict())
        for name, env in envelopes.items():
            run.write_json(f"envelope-{name}.json", env.to_dict())
        run.write_json("summary.json", summary)
        states.to_parquet(run.path("states.parquet"), index=False)
        if cfg.figures:
            for name, env in envelopes.items():
                plot_envelope(
                    run.path(f"fit-{name}.png"),
                    stats.states["sun_angle_rad"].to_numpy(),
                    stats.states["range_m"].to_numpy(),
                    stats.sizes(name),
                    env(X),
                    f"{cfg.form} envelope, estimator {name}",
                )
    print(
        f"{'estimator':<12} {'cov train':>9} {'cov hold':>9} {'samples hold':>12} "
        f"{'mean gap':>9} {'seconds':>8}"
    )
    for name, res in results.items():
        d = res["diagnostics"]
        hold_cov = "-" if d["coverage_holdout"] is None else f"{d['coverage_holdout']:.3f}"
        samp = d["sample_coverage_holdout"]
        samp_txt = "-" if samp is None else f"{samp:.3f}"
        print(
            f"{name:<12} {d['coverage_train']:>9.3f} {hold_cov:>9} {samp_txt:>12} "
            f"{d['mean_gap_train']:>9.4f} {d['seconds']:>8.3f}"
        )
    print(f"wrote {Path(cfg.out) / 'envelope.json'} (estimator {cfg.estimators[0]})")
    return 0


def _fmt_row(values: Any) -> str:
    return "[" + "  ".join(f"{v + 0.0: .4e}" for v in values) + "]"


def run_show(args: argparse.Namespace) -> int:
    """Handler of ``eatraj envelope show``."""
    import numpy as np

    from envelope.envelope_file import load_envelope

    env = load_envelope(args.file)
    eig = np.linalg.eigvalsh(env.Q)
    lines = [
        f"envelope {args.file}",
        f"  Lambda(x) = x' Q x + b' x + c   ({env.units}, frame {env.frame}, state_dim "
        f"{env.state_dim}, estimator {env.estimator})",
        "  Q =",
        *(f"    {_fmt_row(row)}" for row in env.Q),
        f"  eigenvalues of Q: {_fmt_row(eig)}",
        f"  b = {_fmt_row(env.b)}",
        f"  c = {env.c:.6g}",
    ]
    for title, data in (("fit", env.fit), ("provenance", env.provenance)):
        if data:
            lines.append(f"  {title}:")
            lines += [f"    {k}: {v}" for k, v in data.items()]
    print("\n".join(lines))
    return 0
