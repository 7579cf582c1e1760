"""The test protocol of ``eatraj perception eval``: its options, fresh seeds, size and targets.

A test set is rendered at held-out states (:func:`eval_grid`) from root seeds that neither the
model's training data nor its selection used (:func:`check_eval_seeds`; the model file records
both); it must hold at least ``min_well_lit`` well-lit samples (Sun angle below ``lit_deg``,
:func:`check_test_size`, counted before anything is rendered), and the well-lit group is judged
against :data:`EVAL_TARGETS` (:func:`eval_targets`). A validation set (``--validation``) may use
selection seeds and gets no verdict. :func:`eval_summary` and :func:`eval_record` lay out an
eval run's (:class:`EvalRun`) ``summary.json`` and ``record.json`` (its jobs in
:func:`seed_dir`), :func:`eval_line` is its one-line result. See docs/perception.md.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from perception.options import DetectorConfig, PnPConfig
from render.grids import GridConfig, states_from_grid
from render.options import check_job_fields
from render.scene import SceneConfig


def eval_grid() -> GridConfig:
    """Held-out states: ranges and directions between those of the training grid (whose ranges
    are every metre, azimuths and elevations every 20 degrees): 16 ranges 8.5-38.5 m every 2 m
    x 18 azimuths x 8 elevations = 2304 states, 512 of them well lit in the default scene."""
    return GridConfig(
        kind="spherical",
        range_m=[8.5 + 2.0 * i for i in range(16)],
        azimuth_deg=[10.0 + 20.0 * i for i in range(18)],
        elevation_deg=[-70.0, -50.0, -30.0, -10.0, 10.0, 30.0, 50.0, 70.0],
    )


TEST_ROOT_SEEDS = (9101, 9102, 9103)
"""The default test set's root seeds (fresh: used for neither training nor selection)."""

EVAL_TARGETS = {
    "well_lit_acceptance_min": 0.95,
    "well_lit_rel_median_max": 0.015,
    "well_lit_rel_median_ci_high_max": 0.016,
}
"""The shipped model's targets on the well-lit test states (docs/perception.md): acceptance,
median ``||z|| / range`` and the upper end of its bootstrap interval."""


@dataclass(frozen=True)
class EvalConfig:
    """Options of ``eatraj perception eval`` (TOML keys; see docs/perception.md).

    ``root_seeds`` are pooled (each renders the grid once; the samples of a state join its
    cluster in the bootstrap); ``min_well_lit`` is the fewest well-lit samples a test set may
    have (the issue's 1300; on the default grid 512 well-lit states x 2 samples x 3 seeds =
    3072 give a 95 % interval of the well-lit median of about +-0.07 point of range, where the
    earlier grid's 220 states gave +-0.12);
    ``n_boot`` and ``level`` set the bootstrap intervals.
    """

    model: Path | None = None
    grid: GridConfig = field(default_factory=eval_grid)
    scene: SceneConfig = field(default_factory=SceneConfig)
    samples_per_state: int = 2
    root_seeds: list[int] = field(default_factory=lambda: list(TEST_ROOT_SEEDS))
    min_well_lit: int = 1300
    n_boot: int = 2000
    level: float = 0.95
    shard_size: int = 64
    range_edges_m: list[float] = field(default_factory=lambda: [8.0, 16.0, 24.0, 32.0, 40.0])
    lit_deg: float = 60.0
    dark_deg: float = 120.0
    pnp: PnPConfig = field(default_factory=PnPConfig)
    detector: DetectorConfig = field(default_factory=DetectorConfig)
    workers: int = 2
    engine: Literal["local", "dask"] = "local"
    scheduler: str | None = None

    def __post_init__(self) -> None:
        check_job_fields(self)
        if not 0 < self.lit_deg <= self.dark_deg < 180:
            raise ValueError("need 0 < lit_deg <= dark_deg < 180")
        if not self.root_seeds:
            raise ValueError("root_seeds: give at least one seed")
        if any(s < 0 for s in self.root_seeds):
            raise ValueError("root_seeds must be non-negative")
        repeated = sorted({s for s in self.root_seeds if self.root_seeds.count(s) > 1})
        if repeated:
            raise ValueError(f"root_seeds: seed {repeated[0]} is given twice")
        if self.min_well_lit < 0:
            raise ValueError("min_well_lit must be non-negative")
        if self.n_boot < 100:
            raise ValueError("n_boot must be at least 100")
        if not 0 < self.level < 1:
            raise ValueError("level must be in (0, 1)")


def check_eval_seeds(seeds: list[int], info: Any, validation: bool = False) -> None:
    """Refuse eval seeds the model was trained on, and (unless ``validation``) seeds it was
    selected on (``info``: the model's :class:`~perception.weights.ModelInfo`).

    Raises
    ------
    ValueError
        Naming the first such seed and the recorded seeds.
    """
    train = info.training_seeds
    for s in seeds:
        if s in train:
            raise ValueError(
                f"root seed {s} is a seed of the model's training data ({sorted(train)}); "
                "evaluate on fresh seeds"
            )
    if not validation:
        for s in seeds:
            if s in info.selection_seeds:
                raise ValueError(
                    f"root seed {s} was used to select the model or its settings (selection "
                    f"seeds {sorted(info.selection_seeds)}); a test seed must be fresh "
                    "(--validation measures on it as a validation set)"
                )


def expected_well_lit(cfg: EvalConfig) -> tuple[int, int]:
    """Well-lit samples ``n`` the test set will have and its well-lit states ``k``, from the
    grid's Sun angles before anything is rendered: ``n = k * samples_per_state * seeds``."""
    p = states_from_grid(cfg.grid)[:, :3]
    k = int((np.degrees(cfg.scene.sun.sun_angle(p)) < cfg.lit_deg).sum())
    return k * cfg.samples_per_state * len(cfg.root_seeds), k


def check_test_size(cfg: EvalConfig) -> None:
    """Refuse a test set with fewer expected well-lit samples than ``cfg.min_well_lit``."""
    n, k = expected_well_lit(cfg)
    if n < cfg.min_well_lit:
        raise ValueError(
            f"test set too small: {n} well-lit samples ({k} well-lit states x "
            f"{cfg.samples_per_state} samples x {len(cfg.root_seeds)} "
            f"seed{'s' if len(cfg.root_seeds) != 1 else ''}), fewer than min_well_lit = "
            f"{cfg.min_well_lit} of the test protocol; add seeds or samples_per_state"
        )


def eval_targets(well_lit: dict[str, Any], validation: bool) -> dict[str, Any]:
    """:data:`EVAL_TARGETS` and whether the well-lit group meets them (``None`` on a
    validation set: the verdict belongs to the test protocol)."""
    acc = well_lit.get("acceptance", 0.0)
    median = well_lit.get("rel_median")
    ci = well_lit.get("rel_median_ci")
    met = (
        median is not None
        and ci is not None
        and acc >= EVAL_TARGETS["well_lit_acceptance_min"]
        and median <= EVAL_TARGETS["well_lit_rel_median_max"]
        and ci[1] <= EVAL_TARGETS["well_lit_rel_median_ci_high_max"]
    )
    return EVAL_TARGETS | {"met": None if validation else bool(met)}


def _pct(group: dict[str, Any], key: str = "rel_median") -> str:
    """``1.66% [1.58, 1.75]``: a group's median (or acceptance) with its interval, in %."""
    value, ci = group.get(key), group.get(f"{key}_ci")
    if value is None:
        return "n/a"
    text = f"{100 * value:.2f}%"
    return text + (f" [{100 * ci[0]:.2f}, {100 * ci[1]:.2f}]" if ci else "")


def eval_line(summary: dict[str, Any], n_rows: int, out: Path) -> str:
    """The one-line result of ``perception eval``: well-lit error and acceptance, poorly lit
    error and its ratio, the targets' verdict."""
    lit, dark = summary["well_lit"], summary["poorly_lit"]
    dep = summary["state_dependence"]["poorly_vs_well_lit"]
    ratio, ratio_ci = dep.get("rel_median_ratio"), dep.get("rel_median_ratio_ci")
    ratio_text = "n/a" if ratio is None else f"{ratio:.2f}x"
    if ratio is not None and ratio_ci:
        ratio_text += f" [{ratio_ci[0]:.2f}, {ratio_ci[1]:.2f}]"
    met = summary["targets"]["met"]
    seeds = summary["eval_set"]["root_seeds"]
    return (
        f"{summary['protocol']} set ({n_rows} samples, seeds {seeds}): "
        f"well lit median ||z||/range {_pct(lit)}, acceptance {_pct(lit, 'acceptance')}; poorly "
        f"lit {_pct(dark)} ({ratio_text}); targets "
        f"{'n/a (validation)' if met is None else 'met' if met else 'not met'} "
        f"-> {Path(out) / 'summary.json'}"
    )


def seed_dir(out: Path, seed: int) -> Path:
    """The measurement job directory of root seed ``seed`` in the eval run ``out``."""
    return Path(out) / "measurements" / f"seed-{seed}"


@dataclass(frozen=True)
class EvalRun:
    """An evaluation as its records report it: the options ``cfg`` (``config``: the same as a
    JSON-ready dictionary), the ``model`` file, whether the set is a ``validation`` one, and the
    ``metrics`` of its pooled rows (:func:`perception.evaluate.scene_metrics`)."""

    cfg: EvalConfig
    config: dict[str, Any]
    model: Path
    validation: bool
    metrics: dict[str, Any]

    @property
    def protocol(self) -> str:
        """``"validation"`` or ``"test"``."""
        return "validation" if self.validation else "test"

    def targets(self) -> dict[str, Any]:
        """:func:`eval_targets` of the well-lit group."""
        return eval_targets(self.metrics["well_lit"], self.validation)


def eval_record(run: EvalRun, n_rows: int, command: str) -> dict[str, Any]:
    """``record.json``: the metrics and targets with what produced them, without paths or
    timings (the layout of ``data/models/*.eval.json``; same command, same bytes); ``n_rows``
    samples were pooled, ``command`` is the command that reproduces the record."""
    from perception.measure import file_sha256

    return {
        "protocol": run.protocol,
        **run.metrics,
        "targets": run.targets(),
        "source": {
            "command": command,
            "eval_root_seeds": list(run.cfg.root_seeds),
            "rows": n_rows,
            "n_boot": run.cfg.n_boot,
            "level": run.cfg.level,
            "model_sha256": file_sha256(run.model),
            "scene_sun": run.config["scene"]["sun"],
            "pnp": run.config["pnp"],
            "detector": run.config["detector"],
        },
    }


def eval_summary(
    run: EvalRun, version: str, info: Any, results: dict[int, Any], out: Path
) -> dict[str, Any]:
    """``summary.json`` of ``perception eval``: the version, the options, the model and its
    provenance (``info``), the eval set (``results``: root seed -> :class:`render.job.JobResult`
    of its job under ``out``), then the metrics and targets."""
    from perception.provenance import model_provenance

    cfg = run.cfg
    return {
        "version": version,
        "protocol": run.protocol,
        "config": run.config,
        "model": str(run.model),
        "model_provenance": model_provenance(info),
        "eval_set": {
            "root_seeds": list(cfg.root_seeds),
            "rows": sum(r.n_rows for r in results.values()),
            "expected_well_lit": expected_well_lit(cfg)[0],
            "seeds": {
                str(s): {
                    "dir": str(seed_dir(out, s)),
                    "rows": r.n_rows,
                    "manifest_hash": r.manifest.get("job_hash"),
                    "seconds": r.seconds,
                }
                for s, r in results.items()
            },
        },
        **run.metrics,
        "targets": run.targets(),
    }
