"""Fit the size envelope to a measurement dataset directory: the envelope package's entry point.

From the rows of a measurement dataset (conventions.md; :func:`envelope.dataset.read_dataset`)
the per-state error statistics and size estimates ``L_i`` (:mod:`envelope.statistics`) are
computed for every requested estimator, the states are split into training and held-out sets,
and ``Lambda(x) = x' Q x + b' x + c`` (``Q`` PSD) is fitted above the training targets
(:func:`envelope.fit.fit_envelope`; eq:envqp) for each estimator, with the diagnostics of
:mod:`envelope.diagnostics` (coverage on both sets, gap, violation). :meth:`DatasetFit.write`
writes the results through a run writer (``envelope.json``, ``envelope-<estimator>.json``,
``summary.json``, ``states.parquet``, ``fit-<estimator>.png``). Used by ``eatraj envelope fit``
and the pipeline's envelope stage.
"""

from __future__ import annotations

import datetime as dt
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import pandas as pd

from envelope.envelope_file import QuadraticEnvelope
from envelope.options import COORDS, EnvelopeOptions

FIT_INFO_KEYS = (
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
"""The diagnostics recorded in each envelope file's ``fit`` metadata."""


class ResultWriter(Protocol):
    """Where results go (e.g. :class:`render.outputs.RunWriter`): staged paths and JSON."""

    def path(self, name: str) -> Path: ...

    def write_json(self, name: str, data: Any) -> Path: ...


@dataclass(frozen=True)
class DatasetFit:
    """The envelopes fitted to one dataset, one per estimator (the first is the primary).

    Attributes
    ----------
    options : the fit's options.
    envelopes : estimator name -> fitted envelope.
    estimators : estimator name -> ``description``, ``envelope_file``, ``diagnostics`` and the
        lp/lsq ``comparison`` (``None`` without ``compare``).
    dataset : the dataset's summary (path, manifest hash, row, state and acceptance counts).
    states : per-state statistics ``[M rows]`` with the ``holdout`` flag.
    X : ``[M, 6]`` the states.
    sizes : estimator name -> ``L: [M]``, the per-state size estimates.
    """

    options: EnvelopeOptions
    envelopes: dict[str, QuadraticEnvelope]
    estimators: dict[str, dict[str, Any]]
    dataset: dict[str, Any]
    states: pd.DataFrame
    X: np.ndarray
    sizes: dict[str, np.ndarray]

    @property
    def primary(self) -> str:
        """The primary estimator (its envelope is ``envelope.json``)."""
        return self.options.estimators[0]

    def summary(self, config: dict[str, Any], version: str) -> dict[str, Any]:
        """The content of ``summary.json``; ``config`` is the caller's resolved options."""
        return {
            "version": version,
            "config": config,
            "dataset": self.dataset,
            "primary_estimator": self.primary,
            "envelope_file": "envelope.json",
            "estimators": self.estimators,
        }

    def table(self) -> str:
        """Coverage, gap and time per estimator, one line each (with its calibration line for a
        calibrated estimator): what ``eatraj envelope fit`` prints."""
        lines = [
            f"{'estimator':<12} {'cov train':>9} {'cov hold':>9} {'samples hold':>12} "
            f"{'mean gap':>9} {'seconds':>8}"
        ]
        for name, res in self.estimators.items():
            d = res["diagnostics"]
            hold_cov = "-" if d["coverage_holdout"] is None else f"{d['coverage_holdout']:.3f}"
            samp = d["sample_coverage_holdout"]
            samp_txt = "-" if samp is None else f"{samp:.3f}"
            lines.append(
                f"{name:<12} {d['coverage_train']:>9.3f} {hold_cov:>9} {samp_txt:>12} "
                f"{d['mean_gap_train']:>9.4f} {d['seconds']:>8.3f}"
            )
            if "calibrated_holdout" in d:
                c, r = d["calibration"], d["calibrated_holdout"]
                lo, hi = r["coverage_ci"]
                cells = f" (largest of {len(c['groups'])} cells)" if c["groups"] else ""
                lines.append(
                    f"  calibrated: {c['kind']} {c['value']:.4f}{cells} on {c['n']} states; held-out "
                    f"samples inside {r['sample_coverage']:.4f} [{lo:.4f}, {hi:.4f}] against "
                    f"{r['promise']:g}; mean Lambda / q_{r['promise']:g} {r['mean_ratio']:.3f}"
                )
        return "\n".join(lines)

    def write(self, run: ResultWriter, config: dict[str, Any], version: str) -> None:
        """Write the envelope files, ``summary.json``, ``states.parquet`` and the figures."""
        from envelope.figures import plot_envelope

        run.write_json("envelope.json", self.envelopes[self.primary].to_dict())
        for name, env in self.envelopes.items():
            run.write_json(f"envelope-{name}.json", env.to_dict())
        run.write_json("summary.json", self.summary(config, version))
        self.states.to_parquet(run.path("states.parquet"), index=False)
        if not self.options.figures:
            return
        for name, env in self.envelopes.items():
            plot_envelope(
                run.path(f"fit-{name}.png"),
                self.states["sun_angle_rad"].to_numpy(),
                self.states["range_m"].to_numpy(),
                self.sizes[name],
                env(self.X),
                f"{self.options.form} envelope, estimator {name}",
            )


def _check_training_size(options: EnvelopeOptions, n_train: int, M: int) -> None:
    from envelope.features import n_features

    need = n_features(len(options.coords))
    if n_train < need:
        raise ValueError(
            f"infeasible options: holdout={options.holdout} leaves {n_train} of {M} states for "
            f"training, the quadratic in {len(options.coords)} coordinates needs at least {need}"
        )


def _dataset_block(dataset: Any, stats: Any, n_train: int, n_hold: int, path: str) -> dict:
    n_rows = len(dataset.frame) + dataset.n_dropped_rows
    n_accepted = int(stats.states["n_accepted"].sum())
    return {
        "path": path,
        "manifest_hash": dataset.manifest_hash,
        "n_rows": n_rows,
        "n_states": len(stats.states),
        "n_train": n_train,
        "n_holdout": n_hold,
        "n_accepted": n_accepted,
        "n_states_without_accepted": len(dataset.dropped_states),
        "states_without_accepted": dataset.dropped_states,
        "rejection_rate": float(1.0 - stats.states["n_accepted"].sum() / n_rows),
    }


def _fit_estimator(
    options: EnvelopeOptions, stats: Any, name: str, split: tuple, provenance: dict[str, Any]
) -> tuple[QuadraticEnvelope, dict[str, Any]]:
    """One estimator's envelope (primary form, and the other form when comparing)."""
    from envelope.diagnostics import compare_forms, envelope_diagnostics
    from envelope.envelope_file import validate_envelope
    from envelope.fit import FitOptions, fit_envelope
    from envelope.statistics import ESTIMATORS

    train, hold, weights = split
    X, L = stats.X(), stats.sizes(name)
    if options.weight == "relative":
        weights = _relative_weights(L, name)
    coords = [COORDS.index(c) for c in options.coords]
    others = [f for f in ("lp", "lsq") if f != options.form] if options.compare else []
    fits = {}
    for form in [options.form, *others]:
        fit_options = FitOptions(
            form=form,
            method=options.method,
            margin=options.margin,
            max_gap=options.max_gap,
            lsq_solver=options.lsq_solver,
            symmetry=tuple(options.symmetry),
        )
        fits[form] = fit_envelope(X[train], L[train], coords, weights[train], fit_options)
    if options.calibrate:
        fits[options.form] = _calibrated(options, stats, L, train, weights, coords)
    diag = envelope_diagnostics(
        fits[options.form], X, L, train, hold, stats.sample_state, stats.sample_norm
    )
    diag |= _calibration_diagnostics(options, fits[options.form], stats, L, hold)
    fit_info = {key: diag[key] for key in FIT_INFO_KEYS}
    if options.calibrate:
        fit_info["calibration"] = diag["calibration"]
    fit_info |= {"form": options.form, "margin": options.margin, "coords": diag["coords"]}
    env = fits[options.form].envelope(name, fit_info, provenance)
    validate_envelope(env, state_dim=6)
    return env, {
        "description": ESTIMATORS[name],
        "envelope_file": f"envelope-{name}.json",
        "diagnostics": diag,
        "comparison": compare_forms(fits, X[train], L[train]) if len(fits) > 1 else None,
    }


def _relative_weights(L: np.ndarray, name: str) -> np.ndarray:
    """``1 / L^2`` (``L: [M]``); raises ``ValueError`` naming a state whose size is not > 0."""
    if np.any(L <= 0):
        i = int(np.argmax(L <= 0))
        raise ValueError(f"weight relative: estimator {name} gives size {L[i]:g} at state {i}")
    return 1.0 / L**2


def _calibrated(
    options: EnvelopeOptions,
    stats: Any,
    L: np.ndarray,
    train: np.ndarray,
    weights: np.ndarray,
    coords: list[int],
) -> Any:
    """The calibrated envelope (central lsq fit or lp upper envelope, then the conformal scale)
    fitted and calibrated on the training states ``train`` only."""
    from envelope.calibrated_fit import CalibrationOptions, fit_calibrated, range_sun_groups
    from envelope.fit import FitOptions

    fit_options = FitOptions(
        form=options.form,
        method=options.method,
        margin=options.margin if options.form == "lp" else 0.0,
        max_gap=options.max_gap if options.form == "lp" else None,
        lsq_solver=options.lsq_solver,
        upper=options.form == "lp",
        symmetry=tuple(options.symmetry),
    )
    calibration = CalibrationOptions(
        alpha=options.alpha,
        calibration=options.calibration,
        samples=options.calibration_samples,
        seed=options.seed,
    )
    state_group, names = None, []
    if options.calibration_range_edges_m or options.calibration_sun_edges_deg:
        state_group, names = range_sun_groups(
            stats.states["range_m"].to_numpy(),
            stats.states["sun_angle_rad"].to_numpy(),
            options.calibration_range_edges_m,
            options.calibration_sun_edges_deg,
        )
    cf = fit_calibrated(
        stats.X(),
        L,
        stats.sample_state,
        stats.sample_norm,
        train,
        coords,
        weights,
        fit_options,
        calibration,
        state_group,
        names,
    )
    return cf.fit


def _calibration_diagnostics(
    options: EnvelopeOptions, fit: Any, stats: Any, L: np.ndarray, hold: np.ndarray
) -> dict[str, Any]:
    """The calibration, the held-out coverage against ``1 - alpha`` (Clopper-Pearson) and the
    looseness ``Lambda / q_(1-alpha)``, and the mirror asymmetry of data and fit per axis."""
    from envelope.diagnostics import coverage_report
    from envelope.statistics import per_state_quantile
    from envelope.symmetry import AXES, data_asymmetry, fit_asymmetry, reflection_signs

    X = stats.X()
    out: dict[str, Any] = {}
    if options.calibrate:
        out["calibration"] = fit.info["calibration"]
        if hold.size:
            q = per_state_quantile(stats, 1.0 - options.alpha)
            report = coverage_report(fit(X), hold, q, stats.sample_state, stats.sample_norm)
            out["calibrated_holdout"] = report | {"promise": 1.0 - options.alpha}
    symmetry = {}
    for axis in AXES:
        signs = reflection_signs([axis])
        data = data_asymmetry(X, L, signs)
        if data["n_pairs"] or axis in options.symmetry:
            symmetry[axis] = {
                "declared": axis in options.symmetry,
                "data": data,
                "fit_max_relative": fit_asymmetry(fit, X, signs),
            }
    out["symmetry"] = symmetry
    return out


def fit_dataset(data: Path, options: EnvelopeOptions, version: str) -> DatasetFit:
    """Fit the envelope of every estimator in ``options`` to the dataset directory ``data``.

    ``version`` is recorded in the envelopes' provenance.

    Raises
    ------
    ValueError
        For a bad dataset, options the data cannot satisfy (too few training states) or a
        failed fit.
    """
    from envelope.dataset import read_dataset
    from envelope.diagnostics import holdout_split
    from envelope.statistics import EstimatorSettings, state_statistics

    dataset = read_dataset(data, drop_empty_states=options.empty_states == "drop")
    settings = EstimatorSettings(
        options.quantile_level,
        options.bound_level,
        options.bound_confidence,
        psi2_alpha=options.alpha,
    )
    stats = state_statistics(dataset.frame, options.estimators, settings)
    M = len(stats.states)
    train, hold = holdout_split(M, options.holdout, options.seed)
    _check_training_size(options, train.size, M)
    by_samples = options.weight == "samples"
    weights = stats.states["n_accepted"].to_numpy(float) if by_samples else np.ones(M)
    provenance = {
        "dataset": str(Path(data).resolve()),
        "manifest_hash": dataset.manifest_hash,
        "created": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
        "version": version,
    }
    envelopes, estimators = {}, {}
    for name in options.estimators:
        split = (train, hold, weights)
        envelopes[name], estimators[name] = _fit_estimator(options, stats, name, split, provenance)
    block = _dataset_block(dataset, stats, int(train.size), int(hold.size), provenance["dataset"])
    return DatasetFit(
        options=options,
        envelopes=envelopes,
        estimators=estimators,
        dataset=block,
        states=stats.states.assign(holdout=np.isin(np.arange(M), hold)),
        X=stats.X(),
        sizes={name: stats.sizes(name) for name in options.estimators},
    )
