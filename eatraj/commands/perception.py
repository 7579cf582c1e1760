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
model file. The test protocol (options, fresh seeds, size, targets) is
:mod:`perception.eval_protocol`, what a model file records :mod:`perception.provenance`. See
docs/perception.md.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import shlex
import sys
import time
from pathlib import Path
from typing import Any

from eatraj import package_version
from eatraj.config import config_hash, to_dict
from eatraj.job_options import add_command, add_group, add_schema_flags, resolve_job
from eatraj.perception_build import register_build
from perception.eval_protocol import (
    EvalConfig,
    EvalRun,
    check_eval_seeds,
    check_test_size,
    eval_line,
    eval_record,
    eval_summary,
    seed_dir,
)
from perception.options import TrainConfig
from perception.shipped import DEFAULT_MODEL
from render.checked_records import checked_json
from render.outputs import RunWriter


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``perception train``, ``eval``, ``record-selection`` and ``build``."""
    sub = add_group(
        subparsers,
        "perception",
        "train and evaluate the keypoint CNN",
        "Keypoint CNN for the target satellite: training on render datasets and evaluation of "
        "the perception map (keypoints + PnP) on a fresh held-out render set.",
        "ACTION",
    )
    train = add_command(
        sub,
        "train",
        train_handler,
        "train the keypoint network on a render dataset",
        "Train the keypoint CNN on a dataset written by `eatraj render`. Writes "
        "model.safetensors, summary.json and training.png to --out; a checkpoint after every "
        "epoch lets the same command resume.",
        config="TOML file (train options)",
        out="run directory",
    )
    add_schema_flags(
        train,
        TrainConfig,
        (
            ("data", {}, "render dataset directory"),
            ("epochs", {}, "training epochs"),
            ("seed", {}, "training seed"),
            ("init", {}, "start from this model's weights"),
        ),
    )
    train.add_argument(
        "--selection-seed",
        type=int,
        action="append",
        default=None,
        help="root seed of a validation set this run's settings were chosen on (repeatable; "
        "recorded in the model with the init model's)",
    )
    _register_eval(sub)
    record = add_command(
        sub,
        "record-selection",
        record_selection_handler,
        "record validation seeds in a model file",
        "Add root seeds of validation sets that were used to choose the model or its sensor "
        "settings to the model file's selection_root_seeds (the tensors are kept; `perception "
        "eval` then refuses them as test seeds).",
    )
    record.add_argument("--model", type=Path, required=True, help="weights file (rewritten)")
    record.add_argument(
        "--seed", type=int, action="append", required=True, help="validation root seed"
    )
    register_build(sub)


def _register_eval(sub: argparse._SubParsersAction) -> None:
    evaluate = add_command(
        sub,
        "eval",
        eval_handler,
        "evaluate a model on a fresh test render set",
        "Render a test set (root seeds used neither in the model's training nor in its "
        "selection, pooled), run keypoints + PnP and write summary.json with keypoint errors, "
        "PnP acceptance and relative position errors for well-lit and poorly lit states and by "
        "range, with state-bootstrap intervals.",
        config="TOML file (eval options)",
        out="run directory",
        job=True,
    )
    add_schema_flags(evaluate, EvalConfig, [("model", {}, "weights file")])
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


def train_handler(args: argparse.Namespace) -> int:
    """Resolve options, load the dataset, train (or resume), write the model and summary."""
    from perception.dataset import load_render_dataset
    from perception.figures import training_figure
    from perception.network import ARCHITECTURE
    from perception.provenance import training_provenance
    from perception.train import train, training_summary
    from perception.weights import ModelInfo, save_weights

    cfg = resolve_job(TrainConfig, args)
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
    provenance = training_provenance(
        cfg,
        data,
        history,
        getattr(args, "selection_seed", None),
        config=to_dict(cfg),
        command=shlex.join(["eatraj", *sys.argv[1:]]),
        version=package_version(),
    )
    info = ModelInfo(ARCHITECTURE, data.keypoint_names, data.image_size, provenance)
    with RunWriter(args.out) as run:
        save_weights(run.path("model.safetensors"), net, info)
        training_figure(history, run.path("training.png"))
        seconds = time.perf_counter() - start
        summary = training_summary(
            to_dict(cfg), package_version(), net, data, history, provenance, seconds
        )
        run.write_json("summary.json", summary)
    last = history[-1]
    print(
        f"trained {len(history)} epochs: held-out keypoint error median "
        f"{last['holdout_median_px']:.2f} px, p90 {last['holdout_p90_px']:.2f} px -> "
        f"{Path(args.out) / 'model.safetensors'}"
    )
    return 0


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


def _measure_seeds(cfg: EvalConfig, model: Path, out: Path) -> tuple[dict[int, Any], Any]:
    """The measurement job of every root seed (``out/measurements/seed-S``): their results and
    the pooled rows (column ``root_seed`` added)."""
    import pandas as pd

    from perception.measure import measure_job
    from render.job import grid_spec, read_rows
    from render.options import job_config

    base = {k: v for k, v in job_config(to_dict(cfg)).items() if k != "root_seeds"}
    results, frames = {}, []
    for seed in cfg.root_seeds:
        spec = grid_spec(cfg, seed)
        config = base | {"root_seed": seed}
        results[seed] = measure_job(cfg, spec, seed_dir(out, seed), model, config=config)
        frames.append(read_rows(seed_dir(out, seed)).assign(root_seed=seed))
    return results, pd.concat(frames, ignore_index=True)


def eval_handler(args: argparse.Namespace) -> int:
    """Check the seeds and the test set's size, render the set of each root seed with the
    measurement job, pool them and summarise the errors with their intervals."""
    from perception.evaluate import scene_metrics
    from perception.figures import errors_figure
    from perception.weights import load_weights

    cfg = resolve_job(EvalConfig, args, root_seeds=args.seed)
    model = cfg.model or DEFAULT_MODEL
    _, info = load_weights(model)
    check_eval_seeds(cfg.root_seeds, info, args.validation)
    if not args.validation:
        check_test_size(cfg)
    results, rows = _measure_seeds(cfg, model, args.out)
    metrics = scene_metrics(
        rows,
        cfg.range_edges_m,
        cfg.scene,
        lit_deg=cfg.lit_deg,
        dark_deg=cfg.dark_deg,
        n_boot=cfg.n_boot,
        level=cfg.level,
    )
    evaluation = EvalRun(cfg, to_dict(cfg), model, args.validation, metrics)
    summary = eval_summary(evaluation, package_version(), info, results, args.out)
    command = _eval_command(args)
    with RunWriter(args.out) as run:
        errors_figure(rows, (cfg.lit_deg, cfg.dark_deg), run.path("errors.png"))
        run.write_text("summary.json", checked_json(summary))  # read back by perception build
        run.write_json("record.json", eval_record(evaluation, len(rows), command))
    print(eval_line(summary, len(rows), args.out))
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
