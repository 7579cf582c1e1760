"""``eatraj perception train`` and ``eatraj perception eval``: the keypoint network.

``train`` fits the keypoint CNN on a render dataset (``eatraj render``) and writes
``model.safetensors``, ``summary.json`` and ``training.png`` (checkpoints every epoch; running
the same command again resumes). ``eval`` renders a fresh held-out set (a root seed never used
for the model's training data), runs the detector and PnP on it with the measurement job, and
writes ``summary.json`` (keypoint errors, acceptance and relative position errors for well-lit
and poorly lit states and by range), ``errors.png`` and the measurement rows in
``measurements/``. See docs/perception.md.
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


@dataclass(frozen=True)
class EvalConfig:
    """Options of ``eatraj perception eval`` (TOML keys; see docs/perception.md)."""

    model: Path | None = None
    grid: GridConfig = field(default_factory=_eval_grid)
    scene: SceneConfig = field(default_factory=SceneConfig)
    samples_per_state: int = 2
    root_seed: int = 7001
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
    train.set_defaults(func=train_handler)
    evaluate = sub.add_parser(
        "eval",
        help="evaluate a model on a fresh held-out render set",
        description="Render a held-out set (a seed never used in the model's training), run "
        "keypoints + PnP and write summary.json with keypoint errors, PnP acceptance and "
        "relative position errors for well-lit and poorly lit states and by range.",
    )
    evaluate.add_argument("--model", type=Path, default=None, help="weights file")
    evaluate.add_argument("--out", type=Path, required=True, help="run directory")
    evaluate.add_argument("--config", type=Path, default=None, help="TOML file (eval options)")
    evaluate.add_argument("--seed", type=int, default=None, help="root seed of the eval set")
    add_job_arguments(evaluate)
    evaluate.set_defaults(func=eval_handler)


def _training_provenance(cfg: TrainConfig, data: Any, history: list[dict]) -> dict[str, Any]:
    """The model file's provenance: dataset, its root seeds (with the init model's), command."""
    from perception.weights import read_info
    from render.manifest import Dataset

    manifest = Dataset.read_manifest(Path(cfg.data))
    seeds = [int(manifest["job"]["root_seed"])]
    if cfg.init is not None:
        init_prov = read_info(cfg.init).provenance
        seeds += init_prov.get("dataset_root_seeds") or [init_prov.get("dataset_root_seed")]
    return {
        "dataset": str(cfg.data),
        "dataset_manifest_hash": data.manifest_hash,
        "dataset_root_seed": manifest["job"]["root_seed"],
        "dataset_root_seeds": seeds,
        "init": None if cfg.init is None else str(cfg.init),
        "dataset_rows": len(data.images),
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
    provenance = _training_provenance(cfg, data, history)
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


EVAL_TARGETS = {"well_lit_acceptance_min": 0.95, "well_lit_rel_median_max": 0.015}
"""The shipped model's targets on well-lit held-out states (docs/perception.md)."""

MODEL_PROVENANCE_KEYS = (
    "dataset",
    "dataset_root_seeds",
    "dataset_manifest_hash",
    "command",
    "init",
)


def _eval_summary(
    cfg: EvalConfig, model: Path, info: Any, data_dir: Path, result: Any, metrics: dict
) -> dict[str, Any]:
    """``summary.json`` of ``perception eval``: model, eval set, metrics and targets."""
    lit = metrics["well_lit"]
    met = (
        lit.get("acceptance", 0) >= EVAL_TARGETS["well_lit_acceptance_min"]
        and (lit.get("rel_median") or 1.0) <= EVAL_TARGETS["well_lit_rel_median_max"]
    )
    return {
        "version": package_version(),
        "config": to_dict(cfg),
        "model": str(model),
        "model_provenance": {k: info.provenance.get(k) for k in MODEL_PROVENANCE_KEYS},
        "eval_set": {
            "dir": str(data_dir),
            "rows": result.n_rows,
            "root_seed": cfg.root_seed,
            "manifest_hash": result.manifest.get("job_hash"),
            "seconds": result.seconds,
        },
        **metrics,
        "targets": EVAL_TARGETS | {"met": bool(met)},
    }


def eval_handler(args: argparse.Namespace) -> int:
    """Render the held-out set with the measurement job and summarise the errors."""
    from perception.evaluate import summarize
    from perception.figures import errors_figure
    from perception.measure import run_measurement
    from perception.weights import load_weights
    from render.grids import states_from_grid
    from render.job import JobSpec, read_rows

    overrides = {
        "model": args.model,
        "root_seed": args.seed,
        **job_overrides(args),
    }
    cfg = resolve(EvalConfig, args.config, overrides)
    model = cfg.model or DEFAULT_MODEL
    _, info = load_weights(model)
    train_seeds = info.provenance.get("dataset_root_seeds") or [
        info.provenance.get("dataset_root_seed")
    ]
    if cfg.root_seed in train_seeds:
        raise ValueError(
            f"root_seed {cfg.root_seed} is a seed of the model's training data "
            f"({train_seeds}); evaluate on a fresh seed"
        )
    cam = cfg.scene.camera
    spec = JobSpec(states_from_grid(cfg.grid), cfg.samples_per_state, cfg.root_seed, cfg.shard_size)
    data_dir = Path(args.out) / "measurements"
    result = run_measurement(
        spec,
        data_dir,
        model,
        cfg.scene,
        cfg.pnp,
        cfg.detector,
        engine=cfg.engine,
        workers=cfg.workers,
        scheduler=cfg.scheduler,
        config=job_config(to_dict(cfg)),
    )
    rows = read_rows(data_dir)
    metrics = summarize(
        rows, cfg.range_edges_m, cam.K, (cam.height, cam.width), cfg.lit_deg, cfg.dark_deg
    )
    lit = metrics["well_lit"]
    with RunWriter(args.out) as run:
        errors_figure(rows, (cfg.lit_deg, cfg.dark_deg), run.path("errors.png"))
        run.write_json("summary.json", _eval_summary(cfg, model, info, data_dir, result, metrics))
    dark_ratio = metrics["state_dependence"]["poorly_vs_well_lit"]["rel_median_ratio"]
    print(
        f"well-lit: acceptance {lit.get('acceptance', float('nan')):.3f}, median ||z||/range "
        f"{100 * (lit.get('rel_median') or float('nan')):.2f}%; poorly lit: acceptance "
        f"{metrics['poorly_lit'].get('acceptance', float('nan')):.3f}, median ||z||/range "
        f"{100 * (metrics['poorly_lit'].get('rel_median') or float('nan')):.2f}% "
        f"({dark_ratio or float('nan'):.2f}x) -> {Path(args.out) / 'summary.json'}"
    )
    return 0
