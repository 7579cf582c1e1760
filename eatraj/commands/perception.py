"""``eatraj perception train`` and ``eatraj perception eval``: the keypoint network.

``train`` fits the keypoint CNN on a render dataset (``eatraj render``) and writes
``model.safetensors``, ``summary.json`` and ``training.png`` (checkpoints every epoch; running
the same command again resumes). ``eval`` renders a fresh test set (root seeds never used for
the model's training data nor for choosing the model or its settings: the model file records
both, ``dataset_root_seeds`` and ``selection_root_seeds``), pools the seeds, runs the detector and
PnP on it with the measurement job, and writes ``summary.json`` (keypoint errors, acceptance and
relative position errors for well-lit and poorly lit states and by range, with state-bootstrap
95 % intervals), ``record.json`` (the same numbers in the layout of ``data/models/*.eval.json``),
``errors.png`` and the measurement rows in ``measurements/seed-S/``. ``--validation`` measures on
selection seeds instead and labels the result so. ``record-selection`` adds selection seeds to a
model file. See docs/perception.md.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import shlex
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from eatraj.config import config_hash, resolve, to_dict
from eatraj.job_options import add_job_arguments, check_job_fields, job_config, job_overrides
from eatraj.outputs import RunWriter, package_version
from eatraj.perception_build import register_build
from perception.options import DetectorConfig, PnPConfig, TrainConfig
from perception.shipped import DEFAULT_MODEL
from render.grids import GridConfig
from render.scene import SceneConfig


def _eval_grid() -> GridConfig:
    """Held-out states: ranges and directions between those of the training grid."""
    return GridConfig(
        kind="spherical",
        range_m=[9.5, 12.5, 15.5, 18.5, 21.5, 24.5, 27.5, 30.5, 33.5, 36.5, 39.5],
        azimuth_deg=[float(a) for a in range(10, 360, 30)],
        elevation_deg=[-70.0, -50.0, -30.0, -10.0, 10.0, 30.0, 50.0, 70.0],
    )


TEST_ROOT_SEEDS = (9101, 9102, 9103)
"""The default test set's root seeds (fresh: used for neither training nor selection)."""


@dataclass(frozen=True)
class EvalConfig:
    """Options of ``eatraj perception eval`` (TOML keys; see docs/perception.md).

    ``root_seeds`` are pooled (each renders the grid once; the samples of a state join its
    cluster in the bootstrap); ``min_well_lit`` is the fewest well-lit samples a test set may
    have (the issue's 1300; on the default grid 220 well-lit states x 2 samples x 3 seeds =
    1320 give a 95 % interval of the well-lit median of about +-0.12 point of range);
    ``n_boot`` and ``level`` set the bootstrap intervals.
    """

    model: Path | None = None
    grid: GridConfig = field(default_factory=_eval_grid)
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


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``perception train`` and ``perception eval``."""
    parser = subparsers.add_parser(
        "perception",
        help="train and evaluate the keypoint CNN",
        description="Keypoint CNN for the target satellite: training on render datasets and "
        "evaluation of the perception map (keypoints + PnP) on a fresh held-out render set.",
    )
    sub = parser.add_subparsers(dest="subcommand", metavar="ACTION", required=True)
    train = sub.add_parser(
        "train",
        help="train the keypoint network on a render dataset",
        description="Train the keypoint CNN on a dataset written by `eatraj render`. Writes "
        "model.safetensors, summary.json and training.png to --out; a checkpoint after every "
        "epoch lets the same command resume.",
    )
    train.add_argument("--data", type=Path, default=None, help="render dataset directory")
    train.add_argument("--out", type=Path, required=True, help="run directory")
    train.add_argument("--config", type=Path, default=None, help="TOML file (train options)")
    train.add_argument("--epochs", type=int, default=None, help="training epochs")
    train.add_argument("--seed", type=int, default=None, help="training seed")
    train.add_argument("--init", type=Path, default=None, help="start from this model's weights")
    train.add_argument(
        "--selection-seed",
        type=int,
        action="append",
        default=None,
        help="root seed of a validation set this run's settings were chosen on (repeatable; "
        "recorded in the model with the init model's)",
    )
    train.set_defaults(func=train_handler)
    evaluate = sub.add_parser(
        "eval",
        help="evaluate a model on a fresh test render set",
        description="Render a test set (root seeds used neither in the model's training nor "
        "in its selection, pooled), run keypoints + PnP and write summary.json with keypoint "
        "errors, PnP acceptance and relative position errors for well-lit and poorly lit "
        "states and by range, with state-bootstrap intervals.",
    )
    evaluate.add_argument("--model", type=Path, default=None, help="weights file")
    evaluate.add_argument("--out", type=Path, required=True, help="run directory")
    evaluate.add_argument("--config", type=Path, default=None, help="TOML file (eval options)")
    evaluate.add_argument(
        "--seed",
        type=int,
        action="append",
        default=None,
        help="root seed of the eval set (repeatable: the seeds are pooled; replaces root_seeds)",
    )
    evaluate.add_argument(
        "--validation",
        action="store_true",
        help="measure on validation (selection) seeds: no test-set size check, no target verdict",
    )
    add_job_arguments(evaluate)
    evaluate.set_defaults(func=eval_handler)
    record = sub.add_parser(
        "record-selection",
        help="record validation seeds in a model file",
        description="Add root seeds of validation sets that were used to choose the model or "
        "its sensor settings to the model file's selection_root_seeds (the tensors are kept; "
        "`perception eval` then refuses them as test seeds).",
    )
    record.add_argument("--model", type=Path, required=True, help="weights file (rewritten)")
    record.add_argument(
        "--seed", type=int, action="append", required=True, help="validation root seed"
    )
    record.set_defaults(func=record_selection_handler)
    register_build(sub)


def _training_provenance(
    cfg: TrainConfig, data: Any, history: list[dict], selection_seeds: list[int] | None = None
) -> dict[str, Any]:
    """The model file's provenance: dataset, its root seeds and the selection seeds (each with
    the init model's), command."""
    from perception.weights import SELECTION_SEEDS, read_info
    from render.manifest import Dataset

    manifest = Dataset.read_manifest(Path(cfg.data))
    seeds = [int(manifest["job"]["root_seed"])]
    selection = set(selection_seeds or [])
    if cfg.init is not None:
        init_info = read_info(cfg.init)
        seeds += init_info.training_seeds
        selection |= set(init_info.selection_seeds)
    return {
        "dataset": str(cfg.data),
        "dataset_manifest_hash": data.manifest_hash,
        "dataset_root_seed": manifest["job"]["root_seed"],
        "dataset_root_seeds": seeds,
        SELECTION_SEEDS: sorted(selection),
        "init": None if cfg.init is None else str(cfg.init),
        "dataset_rows": len(data.images),
        "target_sha256": data.target_sha256 or None,
        "config": to_dict(cfg),
        "command": shlex.join(["eatraj", *sys.argv[1:]]),
        "history": history,
        "version": package_version(),
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }


def train_handler(args: argparse.Namespace) -> int:
    """Resolve options, load the dataset, train (or resume), write the model and summary."""
    from perception.dataset import load_render_dataset
    from perception.figures import training_figure
    from perception.network import ARCHITECTURE
    from perception.train import train
    from perception.weights import ModelInfo, save_weights

    overrides = {"data": args.data, "epochs": args.epochs, "seed": args.seed, "init": args.init}
    cfg = resolve(TrainConfig, args.config, overrides)
    if cfg.data is None:
        raise ValueError("no training data: give --data DIR (or data = ... in the config)")
    data = load_render_dataset(cfg.data)
    h, w = data.image_size
    if h != w or h % 16:
        raise ValueError(f"training images must be square with a side divisible by 16, got {h}x{w}")
    digest = hashlib.sha256(
        (config_hash(dataclasses.replace(cfg, data=None)) + data.manifest_hash).encode()
    ).hexdigest()
    start = time.perf_counter()
    net, history = train(data, args.out, cfg, digest)
    provenance = _training_provenance(cfg, data, history, getattr(args, "selection_seed", None))
    info = ModelInfo(ARCHITECTURE, data.keypoint_names, data.image_size, provenance)
    with RunWriter(args.out) as run:
        save_weights(run.path("model.safetensors"), net, info)
        training_figure(history, run.path("training.png"))
        run.write_json(
            "summary.json",
            {
                "version": package_version(),
                "config": to_dict(cfg),
                "architecture": ARCHITECTURE,
                "parameters": sum(p.numel() for p in net.parameters()),
                "dataset": provenance["dataset"],
                "dataset_manifest_hash": data.manifest_hash,
                "dataset_rows": len(data.images),
                "epochs": len(history),
                "holdout_median_px": history[-1]["holdout_median_px"],
                "holdout_p90_px": history[-1]["holdout_p90_px"],
                "history": history,
                "seconds_this_run": time.perf_counter() - start,
            },
        )
    last = history[-1]
    print(
        f"trained {len(history)} epochs: held-out keypoint error median "
        f"{last['holdout_median_px']:.2f} px, p90 {last['holdout_p90_px']:.2f} px -> "
        f"{Path(args.out) / 'model.safetensors'}"
    )
    return 0


EVAL_TARGETS = {
    "well_lit_acceptance_min": 0.95,
    "well_lit_rel_median_max": 0.015,
    "well_lit_rel_median_ci_high_max": 0.016,
}
"""The shipped model's targets on the well-lit test states (docs/perception.md): acceptance,
median ``||z|| / range`` and the upper end of its bootstrap interval."""

MODEL_PROVENANCE_KEYS = (
    "dataset",
    "dataset_root_seeds",
    "selection_root_seeds",
    "dataset_manifest_hash",
    "command",
    "init",
)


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
    import numpy as np

    from render.grids import states_from_grid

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


def _eval_command(args: argparse.Namespace) -> str:
    """The command that reproduces an eval record (its ``--out`` left as ``DIR``)."""
    argv = ["eatraj", "perception", "eval"]
    if args.config is not None:
        argv += ["--config", str(args.config)]
    if args.model is not None:
        argv += ["--model", str(args.model)]
    for s in args.seed or []:
        argv += ["--seed", str(s)]
    if args.validation:
        argv.append("--validation")
    return shlex.join([*argv, "--out", "DIR"])


def _eval_record(
    args: argparse.Namespace, cfg: EvalConfig, model: Path, n_rows: int, metrics: dict
) -> dict[str, Any]:
    """``record.json``: the metrics and targets with what produced them, without paths or
    timings (the layout of ``data/models/*.eval.json``; same command, same bytes)."""
    from perception.measure import file_sha256

    return {
        "protocol": "validation" if args.validation else "test",
        **metrics,
        "targets": eval_targets(metrics["well_lit"], args.validation),
        "source": {
            "command": _eval_command(args),
            "eval_root_seeds": list(cfg.root_seeds),
            "rows": n_rows,
            "n_boot": cfg.n_boot,
            "level": cfg.level,
            "model_sha256": file_sha256(model),
            "scene_sun": to_dict(cfg.scene.sun),
            "pnp": to_dict(cfg.pnp),
            "detector": to_dict(cfg.detector),
        },
    }


def _eval_summary(
    args: argparse.Namespace,
    cfg: EvalConfig,
    model: Path,
    info: Any,
    results: dict[int, Any],
    metrics: dict,
) -> dict[str, Any]:
    """``summary.json`` of ``perception eval``: model, eval set, metrics and targets."""
    return {
        "version": package_version(),
        "protocol": "validation" if args.validation else "test",
        "config": to_dict(cfg),
        "model": str(model),
        "model_provenance": {k: info.provenance.get(k) for k in MODEL_PROVENANCE_KEYS},
        "eval_set": {
            "root_seeds": list(cfg.root_seeds),
            "rows": sum(r.n_rows for r in results.values()),
            "expected_well_lit": expected_well_lit(cfg)[0],
            "seeds": {
                str(s): {
                    "dir": str(_seed_dir(args.out, s)),
                    "rows": r.n_rows,
                    "manifest_hash": r.manifest.get("job_hash"),
                    "seconds": r.seconds,
                }
                for s, r in results.items()
            },
        },
        **metrics,
        "targets": eval_targets(metrics["well_lit"], args.validation),
    }


def _seed_dir(out: Path, seed: int) -> Path:
    return Path(out) / "measurements" / f"seed-{seed}"


def _pct(group: dict[str, Any], key: str = "rel_median") -> str:
    """``1.66% [1.58, 1.75]``: a group's median (or acceptance) with its interval, in %."""
    value, ci = group.get(key), group.get(f"{key}_ci")
    if value is None:
        return "n/a"
    text = f"{100 * value:.2f}%"
    return text + (f" [{100 * ci[0]:.2f}, {100 * ci[1]:.2f}]" if ci else "")


def eval_handler(args: argparse.Namespace) -> int:
    """Check the seeds and the test set's size, render the set of each root seed with the
    measurement job, pool them and summarise the errors with their intervals."""
    import pandas as pd

    from perception.evaluate import summarize
    from perception.figures import errors_figure
    from perception.measure import run_measurement
    from perception.weights import load_weights
    from render.grids import states_from_grid
    from render.job import JobSpec, read_rows

    overrides = {
        "model": args.model,
        "root_seeds": args.seed,
        **job_overrides(args),
    }
    cfg = resolve(EvalConfig, args.config, overrides)
    model = cfg.model or DEFAULT_MODEL
    _, info = load_weights(model)
    check_eval_seeds(cfg.root_seeds, info, args.validation)
    if not args.validation:
        check_test_size(cfg)
    cam = cfg.scene.camera
    states = states_from_grid(cfg.grid)
    base = {k: v for k, v in job_config(to_dict(cfg)).items() if k != "root_seeds"}
    results, frames = {}, []
    for seed in cfg.root_seeds:
        spec = JobSpec(states, cfg.samples_per_state, seed, cfg.shard_size)
        results[seed] = run_measurement(
            spec,
            _seed_dir(args.out, seed),
            model,
            cfg.scene,
            cfg.pnp,
            cfg.detector,
            engine=cfg.engine,
            workers=cfg.workers,
            scheduler=cfg.scheduler,
            config=base | {"root_seed": seed},
        )
        frames.append(read_rows(_seed_dir(args.out, seed)).assign(root_seed=seed))
    rows = pd.concat(frames, ignore_index=True)
    metrics = summarize(
        rows,
        cfg.range_edges_m,
        cam.K,
        (cam.height, cam.width),
        cfg.lit_deg,
        cfg.dark_deg,
        n_boot=cfg.n_boot,
        level=cfg.level,
        body_points=cfg.scene.load_target().keypoints,
    )
    summary = _eval_summary(args, cfg, model, info, results, metrics)
    with RunWriter(args.out) as run:
        errors_figure(rows, (cfg.lit_deg, cfg.dark_deg), run.path("errors.png"))
        run.write_json("summary.json", summary)
        run.write_json("record.json", _eval_record(args, cfg, model, len(rows), metrics))
    lit, dark = metrics["well_lit"], metrics["poorly_lit"]
    dep = metrics["state_dependence"]["poorly_vs_well_lit"]
    ratio, ratio_ci = dep.get("rel_median_ratio"), dep.get("rel_median_ratio_ci")
    ratio_text = "n/a" if ratio is None else f"{ratio:.2f}x"
    if ratio is not None and ratio_ci:
        ratio_text += f" [{ratio_ci[0]:.2f}, {ratio_ci[1]:.2f}]"
    met = summary["targets"]["met"]
    print(
        f"{summary['protocol']} set ({len(rows)} samples, seeds {cfg.root_seeds}): well lit "
        f"median ||z||/range {_pct(lit)}, acceptance {_pct(lit, 'acceptance')}; poorly lit "
        f"{_pct(dark)} ({ratio_text}); targets "
        f"{'n/a (validation)' if met is None else 'met' if met else 'not met'} "
        f"-> {Path(args.out) / 'summary.json'}"
    )
    return 0


def record_selection_handler(args: argparse.Namespace) -> int:
    """Add ``--seed`` values to the model file's ``selection_root_seeds`` (tensors kept)."""
    from perception.weights import SELECTION_SEEDS, read_info, rewrite_provenance

    if any(s < 0 for s in args.seed):
        raise ValueError("--seed must be non-negative")
    info = read_info(args.model)
    seeds = sorted(set(info.selection_seeds) | set(args.seed))
    rewrite_provenance(args.model, info.provenance | {SELECTION_SEEDS: seeds})
    print(f"{args.model}: selection_root_seeds {seeds}")
    return 0
