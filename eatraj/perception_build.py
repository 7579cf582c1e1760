"""``eatraj perception build``: from a target to a trained, evaluated keypoint sensor in one command.

Resolves and checks a build config's curriculum (:mod:`perception.build`) before anything is
written (unknown keys, the target, eval seeds that a training set used or that the settings
were chosen on, a ``RUN`` holding another build), then runs it (:mod:`perception.curriculum`)
with the ``eatraj`` commands:
``RUN/phases/<name>/data`` (``eatraj render``), ``RUN/phases/<name>/train`` (``eatraj perception
train`` from the previous phase's weights), ``RUN/model.safetensors`` and ``RUN/eval`` (``eatraj
perception eval`` on the test protocol); each from a TOML file of its resolved options written
next to its output. ``RUN/keypoints.json`` holds the target's keypoints (chosen on the mesh when
no keypoints file is given), ``RUN/summary.json`` the stage times (this run's, and summed over
every run from ``RUN/timing.json``, :mod:`perception.build_timing`) and the eval headline. The
same command resumes.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from eatraj import package_version
from eatraj.config import build, config_hash, read_toml, to_dict, to_toml
from eatraj.job_options import add_command, resolve_job
from perception.build import BuildConfig, merge, with_scene
from perception.build_timing import BuildTiming
from perception.curriculum import (
    BUILD_RECORD,
    Curriculum,
    PhaseRun,
    build_summary,
    check_run_dir,
    check_seeds,
    run_curriculum,
)
from render.checked_records import write_checked_json
from render.manifest import write_json
from render.outputs import RunWriter

BUILD_FORMAT = "eatraj-build/1"


def register_build(sub: argparse._SubParsersAction) -> None:
    """Add ``perception build`` to the ``perception`` sub-commands."""
    parser = add_command(
        sub,
        "build",
        handler,
        "render the training sets, train the curriculum, evaluate: one command to a sensor",
        "Run a build config's curriculum (phases of render set + training), write "
        "RUN/model.safetensors with the target's hash and every seed, and evaluate it on the "
        "test protocol. Running the same command again resumes.",
        out="run directory",
    )
    parser.add_argument("--config", type=Path, required=True, help="build TOML file")
    parser.add_argument("--workers", type=int, default=None, help="render and eval workers")


def _run(argv: list[str]) -> int:
    """Run an ``eatraj`` sub-command's handler in this process (its own option checks)."""
    from eatraj.commands import perception, render

    parser = argparse.ArgumentParser(prog="eatraj")
    sub = parser.add_subparsers()
    render.register(sub)
    perception.register(sub)
    args = parser.parse_args(argv)
    return args.func(args)


def _command(argv: list[str], cfg: Any, toml: Path, out: Path) -> None:
    toml.write_text(to_toml(to_dict(cfg)) + "\n")
    _run([*argv, "--config", str(toml), "--out", str(out)])


class _Commands:
    """The curriculum's stages as ``eatraj`` commands (:class:`perception.curriculum.Commands`)."""

    def render(self, cfg: Any, out: Path) -> None:
        _command(["render"], cfg, out / "render.toml", out / "data")

    def train(self, cfg: Any, out: Path) -> None:
        _command(["perception", "train"], cfg, out / "train.toml", out / "train")

    def evaluate(self, cfg: Any, out: Path) -> None:
        _command(["perception", "eval"], cfg, out / "eval.toml", out / "eval")


def _options(
    schema: type, path: Path | None, over: Any, extra: dict, what: str, scene: Any = None
) -> Any:
    """``schema`` from the TOML file ``path`` with ``over``, then the build's ``scene``, merged
    and ``extra`` set; errors name ``what``."""
    try:
        values = with_scene(merge(read_toml(path) if path is not None else {}, over), scene)
        return build(schema, values | extra)
    except ValueError as exc:
        raise ValueError(f"{what}: {exc}") from exc


def _plan(cfg: BuildConfig, out: Path) -> Curriculum:
    """Every phase's resolved render and train options and the eval options, checked."""
    from perception.eval_protocol import EvalConfig
    from perception.options import TrainConfig
    from perception.weights import read_info
    from render.grids import states_from_grid
    from render.options import RenderConfig

    phases, prev, targets, seeds, chosen = [], None, set(), [], list(cfg.selection_seeds)
    workers = {"workers": cfg.workers}
    for phase in cfg.phases:
        base = out / "phases" / phase.name
        what = f"phase {phase.name}"
        rcfg = _options(
            RenderConfig, phase.render, phase.render_options, workers, f"{what} render", cfg.scene
        )
        init = phase.init if prev is None else prev / "train" / "model.safetensors"
        data = {"data": str(base / "data"), "init": None if init is None else str(init)}
        tcfg = _options(TrainConfig, phase.train, phase.train_options, data, f"{what} train")
        if phase.init is not None:
            init_info = read_info(phase.init)
            seeds += init_info.training_seeds
            chosen += init_info.selection_seeds
        seeds.append(rcfg.root_seed)
        targets.add(rcfg.scene.load_target().sha256)
        rows = len(states_from_grid(rcfg.grid)) * rcfg.samples_per_state
        key = config_hash(rcfg) + config_hash(tcfg)
        phases.append(PhaseRun(phase.name, base, rcfg, tcfg, rows, key))
        prev = base
    if len(targets) > 1:
        raise ValueError("phases render different targets; set the target once in [scene]")
    e_values = with_scene(dict(cfg.eval_options or {}), cfg.scene)
    ecfg = build(EvalConfig, e_values | {"model": str(out / "model.safetensors")} | workers)
    eval_seeds = list(ecfg.root_seeds)
    if cfg.evaluate:
        check_seeds(seeds, eval_seeds, chosen)
    rows = len(states_from_grid(ecfg.grid)) * ecfg.samples_per_state * len(eval_seeds)
    evaluation = ecfg if cfg.evaluate else None
    return Curriculum(phases, evaluation, eval_seeds, rows, list(cfg.selection_seeds))


def handler(args: argparse.Namespace) -> int:
    """Resolve and check the whole build, then run (or resume) its stages."""
    cfg = resolve_job(BuildConfig, args)
    out = Path(args.out)
    plan = _plan(cfg, out)
    digest = config_hash(cfg)
    check_run_dir(out, digest)
    target = plan.phases[0].render.scene.load_target()
    out.mkdir(parents=True, exist_ok=True)
    record = {"format": BUILD_FORMAT, "config_hash": digest, "config": to_dict(cfg)}
    write_checked_json(out / BUILD_RECORD, record)
    write_json(out / "keypoints.json", target.keypoints_json())
    timing = BuildTiming.load(out)
    seconds, total = run_curriculum(plan, out, target, _Commands(), timing)
    summary = build_summary(
        to_dict(cfg), package_version(), plan, out, target, seconds, total, timing
    )
    with RunWriter(out) as run:
        run.write_json("summary.json", summary)
    runs = timing.summary()
    bound = "" if runs["complete"] else " at least"
    print(
        f"built {out / 'model.safetensors'} ({len(plan.phases)} phases, {total / 60:.1f} min "
        f"this run,{bound} {runs['seconds_all_runs'] / 60:.1f} min over {runs['runs']} run(s))"
    )
    return 0
