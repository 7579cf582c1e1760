"""``eatraj perception build``: from a target to a trained, evaluated keypoint sensor in one command.

Runs the curriculum of a build config (:mod:`perception.build`) into ``RUN``:
``RUN/phases/<name>/data`` (the phase's render set, ``eatraj render``),
``RUN/phases/<name>/train`` (``eatraj perception train`` from the previous phase's weights),
then ``RUN/model.safetensors`` (the last phase's weights with the target's content hash and the
seeds of every phase and of the evaluation in its provenance) and ``RUN/eval`` (``eatraj
perception eval`` on the test protocol), ``RUN/keypoints.json`` (the target's keypoints, chosen
on the mesh when no keypoints file is given) and ``RUN/summary.json`` (stage times, eval
headline). The per-phase TOML files it runs are written next to their outputs.

Resume: a finished phase leaves ``done.json`` (its resolved options' hash) and is skipped; an
interrupted render resumes shard by shard and an interrupted training from its last epoch's
checkpoint; the same command continues. Everything is resolved and checked before anything is
written (unknown keys, the target, seeds shared by training and evaluation, a ``RUN`` holding
another build).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

from eatraj.config import build, config_hash, read_toml, resolve, to_dict
from eatraj.outputs import RunWriter, package_version
from perception.build import BuildConfig, eta_seconds, merge, stage_weights, with_scene

BUILD_FORMAT = "eatraj-build/1"


def register_build(sub: argparse._SubParsersAction) -> None:
    """Add ``perception build`` to the ``perception`` sub-commands."""
    parser = sub.add_parser(
        "build",
        help="render the training sets, train the curriculum, evaluate: one command to a sensor",
        description="Run a build config's curriculum (phases of render set + training), write "
        "RUN/model.safetensors with the target's hash and every seed, and evaluate it on the "
        "test protocol. Running the same command again resumes.",
    )
    parser.add_argument("--config", type=Path, required=True, help="build TOML file")
    parser.add_argument("--out", type=Path, required=True, help="run directory")
    parser.add_argument("--workers", type=int, default=None, help="render and eval workers")
    parser.set_defaults(func=handler)


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | float):
        if isinstance(value, float) and not math.isfinite(value):
            raise ValueError(f"cannot write {value!r} to TOML")
        return repr(value)
    if isinstance(value, str | Path):
        return json.dumps(str(value))
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise ValueError(f"cannot write {type(value).__name__} to TOML")


def to_toml(values: dict[str, Any], prefix: str = "") -> str:
    """TOML text of a nested option table (``None`` values are left out: the default)."""
    lines = [
        f"{k} = {_toml_value(v)}" for k, v in values.items() if not isinstance(v, dict | type(None))
    ]
    for key, table in values.items():
        if isinstance(table, dict):
            name = f"{prefix}{key}"
            body = to_toml(table, f"{name}.")
            lines += ["", f"[{name}]", body] if body else []
    return "\n".join(lines).strip("\n")


def _run(argv: list[str]) -> int:
    """Run an ``eatraj`` sub-command's handler in this process (its own option checks)."""
    from eatraj.commands import perception, render

    parser = argparse.ArgumentParser(prog="eatraj")
    sub = parser.add_subparsers()
    render.register(sub)
    perception.register(sub)
    args = parser.parse_args(argv)
    return args.func(args)


def _plan(cfg: BuildConfig, out: Path) -> dict[str, Any]:
    """Every phase's resolved render and train options and the eval options, checked."""
    from eatraj.commands.perception import EvalConfig
    from eatraj.commands.render import RenderConfig
    from perception.options import TrainConfig
    from perception.weights import read_info
    from render.grids import states_from_grid

    phases, prev, targets, seeds = [], None, set(), []
    for phase in cfg.phases:
        base = out / "phases" / phase.name
        try:
            r_values = read_toml(phase.render) if phase.render is not None else {}
            r_values = with_scene(merge(r_values, phase.render_options), cfg.scene)
            rcfg = build(RenderConfig, r_values | {"workers": cfg.workers})
        except ValueError as exc:
            raise ValueError(f"phase {phase.name} render: {exc}") from exc
        try:
            t_values = merge(
                read_toml(phase.train) if phase.train is not None else {}, phase.train_options
            )
            init = phase.init if prev is None else prev / "train" / "model.safetensors"
            t_values |= {"data": str(base / "data"), "init": None if init is None else str(init)}
            tcfg = build(TrainConfig, t_values)
        except ValueError as exc:
            raise ValueError(f"phase {phase.name} train: {exc}") from exc
        if phase.init is not None:
            seeds += read_info(phase.init).training_seeds
        seeds.append(rcfg.root_seed)
        targets.add(rcfg.scene.load_target().sha256)
        rows = len(states_from_grid(rcfg.grid)) * rcfg.samples_per_state
        phases.append(
            {"name": phase.name, "dir": base, "render": rcfg, "train": tcfg, "rows": rows}
        )
        prev = base
    if len(targets) > 1:
        raise ValueError("phases render different targets; set the target once in [scene]")
    e_values = with_scene(dict(cfg.eval_options or {}), cfg.scene)
    e_values |= {"model": str(out / "model.safetensors"), "workers": cfg.workers}
    ecfg = build(EvalConfig, e_values)
    eval_seeds = list(getattr(ecfg, "root_seeds", None) or [ecfg.root_seed])
    shared = sorted(set(seeds) & set(eval_seeds))
    if cfg.evaluate and shared:
        raise ValueError(
            f"eval root seed {shared[0]} is also a training set's root seed; evaluate on fresh seeds"
        )
    states = len(states_from_grid(ecfg.grid)) * ecfg.samples_per_state * len(eval_seeds)
    return {"phases": phases, "eval": ecfg, "eval_seeds": eval_seeds, "eval_rows": states}


def _check_out(out: Path, digest: str) -> None:
    """Refuse a run directory that holds another build or unrelated files."""
    if not out.exists():
        return
    if not out.is_dir():
        raise ValueError(f"--out {out} is not a directory")
    record = out / "build.json"
    if record.is_file():
        held = json.loads(record.read_text()).get("config_hash")
        if held != digest:
            raise ValueError(
                f"output directory {out} holds another build (config hash {str(held)[:12]}, this "
                f"build {digest[:12]}); use another --out"
            )
    elif any(out.iterdir()):
        raise ValueError(f"output directory {out} holds other files; use an empty or new --out")


def _write_json(path: Path, data: dict[str, Any]) -> None:
    tmp = path.with_name(f".tmp-{path.name}")
    tmp.write_text(json.dumps(data, indent=1, sort_keys=True, default=str) + "\n")
    tmp.replace(path)


class _Progress:
    """Build-wide progress: a bar on a terminal, a line per stage with the ETA."""

    def __init__(self, stages: list[tuple[str, int, float]]) -> None:
        from tqdm import tqdm

        self.total = sum(w for _, _, w in stages)
        self.done, self.start = 0.0, time.perf_counter()
        self.bar = tqdm(total=self.total, unit="w", desc="build", disable=not sys.stderr.isatty())

    def step(self, label: str, weight: float) -> None:
        self.done += weight
        self.bar.update(weight)
        elapsed = time.perf_counter() - self.start
        eta = eta_seconds(elapsed, self.done, self.total)
        print(
            f"build: {label} done ({100 * self.done / self.total:.0f}% of the work, "
            f"{elapsed / 60:.1f} min, ETA {eta / 60:.1f} min)",
            file=sys.stderr,
            flush=True,
        )


def _final_model(plan: dict[str, Any], out: Path, target: Any) -> None:
    """``RUN/model.safetensors``: the last phase's weights, provenance with target and seeds."""
    from perception.model_target import TARGET_FIELD
    from perception.weights import ModelInfo, load_weights, read_info, save_weights

    last = plan["phases"][-1]["dir"] / "train" / "model.safetensors"
    net, info = load_weights(last)
    provenance = dict(info.provenance)
    provenance[TARGET_FIELD] = target.sha256
    provenance["build"] = {
        "target": target.name,
        "phases": [
            {
                "name": p["name"],
                "render_root_seed": p["render"].root_seed,
                "train_seed": p["train"].seed,
                "epochs": p["train"].epochs,
                "rows": p["rows"],
            }
            for p in plan["phases"]
        ],
        "eval_root_seeds": plan["eval_seeds"],
    }
    path = out / "model.safetensors"
    if path.is_file() and read_info(path).provenance == provenance:
        return  # written by an earlier run (safetensors headers are not byte-stable)
    final = ModelInfo(info.architecture, info.keypoints, info.image_size, provenance)
    save_weights(path, net, final)


def handler(args: argparse.Namespace) -> int:
    """Resolve and check the whole build, then run (or resume) its stages."""
    cfg = resolve(BuildConfig, args.config, {"workers": args.workers})
    out = Path(args.out)
    plan = _plan(cfg, out)
    digest = config_hash(cfg)
    _check_out(out, digest)
    target = plan["phases"][0]["render"].scene.load_target()
    out.mkdir(parents=True, exist_ok=True)
    _write_json(
        out / "build.json", {"format": BUILD_FORMAT, "config_hash": digest, "config": to_dict(cfg)}
    )
    _write_json(out / "keypoints.json", target.keypoints_json())
    phases = plan["phases"]
    stages = stage_weights(
        [p["rows"] for p in phases],
        [p["rows"] for p in phases],
        [p["train"].epochs for p in phases],
        plan["eval_rows"] if cfg.evaluate else 0,
    )
    progress, seconds = _Progress(stages), {}
    for kind, i, weight in stages:
        label = "eval" if kind == "eval" else f"phase {phases[i]['name']} {kind}"
        start = time.perf_counter()
        if kind == "eval":
            _final_model(plan, out, target)
            (out / "eval.toml").write_text(to_toml(to_dict(plan["eval"])) + "\n")
            _run(
                [
                    "perception",
                    "eval",
                    "--config",
                    str(out / "eval.toml"),
                    "--out",
                    str(out / "eval"),
                ]
            )
        else:
            _phase_stage(phases[i], kind)
        seconds[label] = time.perf_counter() - start
        progress.step(label, weight)
    if not cfg.evaluate:
        _final_model(plan, out, target)
    _summary(cfg, plan, out, target, seconds, time.perf_counter() - progress.start)
    return 0


def _phase_stage(phase: dict[str, Any], kind: str) -> None:
    """Render or train one phase (skipped when its ``done.json`` matches)."""
    base: Path = phase["dir"]
    key = config_hash(phase["render"]) + config_hash(phase["train"])
    done = base / "done.json"
    if done.is_file() and json.loads(done.read_text()).get("hash") == key:
        return
    base.mkdir(parents=True, exist_ok=True)
    if kind == "render":
        (base / "render.toml").write_text(to_toml(to_dict(phase["render"])) + "\n")
        _run(["render", "--config", str(base / "render.toml"), "--out", str(base / "data")])
        return
    (base / "train.toml").write_text(to_toml(to_dict(phase["train"])) + "\n")
    _run(
        ["perception", "train", "--config", str(base / "train.toml"), "--out", str(base / "train")]
    )
    _write_json(done, {"hash": key, "phase": phase["name"]})


def _summary(
    cfg: BuildConfig, plan: dict, out: Path, target: Any, seconds: dict, total: float
) -> None:
    """``RUN/summary.json``: target, phases, stage times, the eval headline."""
    evaluation = None
    if cfg.evaluate and (out / "eval" / "summary.json").is_file():
        summary = json.loads((out / "eval" / "summary.json").read_text())
        evaluation = {k: summary.get(k) for k in ("well_lit", "poorly_lit", "targets", "eval_set")}
    with RunWriter(out) as run:
        run.write_json(
            "summary.json",
            {
                "version": package_version(),
                "config": to_dict(cfg),
                "target": {"name": target.name, "sha256": target.sha256},
                "keypoints_chosen": target.keypoints_chosen,
                "phases": [p["name"] for p in plan["phases"]],
                "eval_root_seeds": plan["eval_seeds"],
                "stage_seconds": seconds,
                "seconds_this_run": total,
                "eval": evaluation,
            },
        )
    print(f"built {out / 'model.safetensors'} ({len(plan['phases'])} phases, {total / 60:.1f} min)")
