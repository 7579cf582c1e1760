"""Running a keypoint sensor's curriculum (:mod:`perception.build`) into a run directory ``RUN``.

Each phase renders its set into ``RUN/phases/<name>/data`` and trains on it into
``RUN/phases/<name>/train`` (from the previous phase's weights); ``RUN/model.safetensors`` is
the last phase's weights with the target's hash and every seed in its provenance
(:func:`perception.provenance.build_provenance`), evaluated into ``RUN/eval``. How a render,
a training or an evaluation runs is the caller's (:class:`Commands`: the ``eatraj`` commands);
this module orders the stages, skips finished phases and reports progress.

Resume: a finished phase leaves ``done.json`` with its key (the hash of its resolved options)
and is skipped when the key matches; ``RUN/build.json`` holds the build's hash, and a ``RUN``
holding another build or unrelated files is refused (:func:`check_run_dir`). Both records carry
the SHA-256 of their content (:mod:`render.checked_records`), checked when they are read: a
``done.json`` that is damaged, malformed or a link is refused (:func:`_phase_done`: running its
phase again would rewrite the phase's model, and for the last phase the finished build's model,
which its eval's measurement job would then refuse), and so is a ``build.json`` that is damaged
or a link, since the build it records is unknown; both are left as they are. One written before
records carried a checksum counts only when it holds this build's hash or the phase's key itself
(:func:`_recorded_hash`); a ``done.json`` of another key means the phase is not done.
"""

from __future__ import annotations

import re
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

from perception.build import eta_seconds, stage_weights
from perception.build_timing import BuildTiming
from render.checked_records import UncheckedRecord, read_checked_json, write_checked_json
from render.manifest import TMP_PREFIX, remove_dead_writes

BUILD_RECORD = "build.json"
"""The build's record in ``RUN``: its format, config hash and options, with a checksum."""
DONE = "done.json"
"""A finished phase's record in its directory: its key and name, with a checksum."""


@dataclass(frozen=True)
class PhaseRun:
    """A resolved phase: its directory, its render and train options (``render``:
    :class:`render.options.RenderConfig`, ``train``: :class:`perception.options.TrainConfig`),
    the rows it renders and its resume ``key``."""

    name: str
    dir: Path
    render: Any
    train: Any
    rows: int
    key: str


@dataclass(frozen=True)
class Curriculum:
    """The resolved build: its phases, the eval options (``evaluation``:
    :class:`perception.eval_protocol.EvalConfig`, ``None``: no evaluation), its seeds and rows,
    and the validation seeds its settings were chosen on (``selection_seeds``)."""

    phases: list[PhaseRun]
    evaluation: Any
    eval_seeds: list[int]
    eval_rows: int
    selection_seeds: list[int]


class Commands(Protocol):
    """How the stages run: each writes its results into ``out``."""

    def render(self, cfg: Any, out: Path) -> None: ...

    def train(self, cfg: Any, out: Path) -> None: ...

    def evaluate(self, cfg: Any, out: Path) -> None: ...


def _recorded_hash(path: Path, field: str) -> Any:
    """The ``field`` of the record ``path``, its checksum verified. Of a record without one
    (written before records carried it) as it stands: it is only compared with a hash this
    build computes, which a damaged value cannot match.

    Raises
    ------
    ValueError
        The file is missing, a link, malformed or damaged (one line naming it).
    OSError
        The file cannot be read.
    """
    try:
        return read_checked_json(path).get(field)
    except UncheckedRecord as exc:
        return exc.record.get(field)


def check_run_dir(out: Path, digest: str) -> None:
    """Refuse a run directory that holds another build (``digest``: this build's hash), a
    ``build.json`` that is damaged or a link, or unrelated files.

    Raises
    ------
    ValueError
        One line naming the directory or the file.
    """
    if not out.exists():
        return
    if not out.is_dir():
        raise ValueError(f"--out {out} is not a directory")
    record = out / BUILD_RECORD
    if record.is_file() or record.is_symlink():
        try:
            held = _recorded_hash(record, "config_hash")
        except (ValueError, OSError) as exc:
            raise ValueError(f"{exc}; the build it records is unknown: use another --out") from exc
        if held != digest:
            raise ValueError(
                f"output directory {out} holds another build (config hash {str(held)[:12]}, this "
                f"build {digest[:12]}); use another --out"
            )
    elif any(out.iterdir()):
        raise ValueError(f"output directory {out} holds other files; use an empty or new --out")


def check_seeds(
    training_seeds: list[int], eval_seeds: list[int], selection_seeds: list[int]
) -> None:
    """Refuse an evaluation on a root seed that a training set of the build used or that the
    settings of the build or of its init model were chosen on (``selection_seeds``)."""
    uses = {"a training set's root seed": training_seeds, "a selection seed": selection_seeds}
    for what, seeds in uses.items():
        shared = sorted(set(seeds) & set(eval_seeds))
        if shared:
            raise ValueError(f"eval root seed {shared[0]} is also {what}; evaluate on fresh seeds")


_JSON_TEMPORARY = re.compile(r"^\.tmp-(done|build|keypoints|timing)\.json\.(?P<pid>\d+)$")
"""Temporaries of the build's own JSON files (:func:`render.manifest.atomic_write`, which
``write_json`` and ``write_checked_json`` use): ``.tmp-<file>.<pid>``."""


def remove_dead_json_temporaries(out: Path, phases: list[PhaseRun]) -> list[Path]:
    """Remove what a killed build left of its JSON writes in ``out`` and the phase folders
    (regular files named as :func:`render.manifest.atomic_write` names them, whose writer is
    gone); returns them."""
    folders = [Path(out), *(p.dir for p in phases)]
    return [
        path
        for folder in folders
        if folder.is_dir()
        for path in remove_dead_writes(folder, TMP_PREFIX, _JSON_TEMPORARY, folders=False)
    ]


class Progress:
    """Build-wide progress: a bar on a terminal, a line per stage with the ETA.

    The rate behind the ETA is the seconds the finished stages took over every run of the build
    (the ledger's, :mod:`perception.build_timing`) per unit of their weight, so a resumed build,
    whose finished stages are skipped in no time, does not take them for fast work.
    """

    def __init__(self, stages: list[tuple[str, int, float]]) -> None:
        from tqdm import tqdm

        self.total = sum(w for _, _, w in stages)
        self.done, self.spent, self.start = 0.0, 0.0, time.perf_counter()
        self.bar = tqdm(total=self.total, unit="w", desc="build", disable=not sys.stderr.isatty())

    def step(self, label: str, weight: float, seconds_all_runs: float) -> float:
        """Count stage ``label`` (``weight``) done, ``seconds_all_runs`` spent on it in every run
        of the build; print the line and return the ETA in seconds."""
        self.done += weight
        self.spent += seconds_all_runs
        self.bar.update(weight)
        elapsed = time.perf_counter() - self.start
        eta = eta_seconds(self.spent, self.done, self.total)
        print(
            f"build: {label} done ({100 * self.done / self.total:.0f}% of the work, "
            f"{elapsed / 60:.1f} min this run, {self.spent / 60:.1f} min over all runs, "
            f"ETA {eta / 60:.1f} min)",
            file=sys.stderr,
            flush=True,
        )
        return eta


def final_model(plan: Curriculum, out: Path, target: Any) -> None:
    """``RUN/model.safetensors``: the last phase's weights, provenance with target and seeds,
    the build's ``selection_seeds`` added to ``selection_root_seeds`` (kept when an earlier run
    wrote the same provenance)."""
    from perception.provenance import build_provenance
    from perception.weights import ModelInfo, load_weights, read_info, save_weights

    net, info = load_weights(plan.phases[-1].dir / "train" / "model.safetensors")
    phases = [
        {
            "name": p.name,
            "render_root_seed": p.render.root_seed,
            "train_seed": p.train.seed,
            "epochs": p.train.epochs,
            "rows": p.rows,
        }
        for p in plan.phases
    ]
    provenance = build_provenance(
        info.provenance, target, phases, plan.eval_seeds, plan.selection_seeds
    )
    path = out / "model.safetensors"
    if path.is_file() and read_info(path).provenance == provenance:
        return  # written by an earlier run (safetensors headers are not byte-stable)
    save_weights(
        path, net, ModelInfo(info.architecture, info.keypoints, info.image_size, provenance)
    )


def _phase_done(phase: PhaseRun, eval_dir: Path | None = None) -> bool:
    """Whether the phase finished: its ``done.json`` holds its key (:func:`_recorded_hash`).
    ``eval_dir``: for the last phase of a build that evaluates, the eval's folder
    (``RUN/eval``), which the message names too.

    Raises
    ------
    ValueError
        The ``done.json`` is damaged, malformed, a link or unreadable (one line naming it; the
        file is left as it is). Running the phase again would rewrite its model, and a finished
        build's last model is the one its eval's measurement job is bound to: rerun alone, it
        would make that job refuse every later run ("holds a different job"), losing the build;
        so the message for the last phase says to delete ``RUN/eval`` as well.
    """
    done = phase.dir / DONE
    if not done.exists() and not done.is_symlink():
        return False
    try:
        return _recorded_hash(done, "hash") == phase.key
    except (ValueError, OSError) as exc:
        redo = (
            f"it to run phase {phase.name}"
            if eval_dir is None
            else f"it and {eval_dir} to run phase {phase.name} and the eval"
        )
        raise ValueError(f"{exc}; delete {redo} again, or use another --out") from exc


def _phase_stage(phase: PhaseRun, kind: str, commands: Commands, done: bool) -> None:
    """Render or train one phase (skipped when it is ``done``, :func:`_phase_done`)."""
    if done:
        return
    phase.dir.mkdir(parents=True, exist_ok=True)
    if kind == "render":
        commands.render(phase.render, phase.dir)
        return
    commands.train(phase.train, phase.dir)
    write_checked_json(phase.dir / DONE, {"hash": phase.key, "phase": phase.name})


def run_curriculum(
    plan: Curriculum, out: Path, target: Any, commands: Commands, timing: BuildTiming
) -> tuple[dict[str, float], float]:
    """Run (or resume) every stage of ``plan`` into ``out``, then write the final model;
    returns the seconds of each stage this run and in all. Every stage's seconds (an interrupted
    one's too) are added to ``timing``, the ledger of all runs, which is saved to ``out`` after
    each stage and when the run ends (:mod:`perception.build_timing`).

    Raises
    ------
    ValueError
        A phase's ``done.json`` is damaged, malformed or a link (:func:`_phase_done`), before any
        stage runs or the ledger is written.
    """
    phases = plan.phases
    stages = stage_weights(
        [p.rows for p in phases],
        [p.rows for p in phases],
        [p.train.epochs for p in phases],
        plan.eval_rows if plan.evaluation is not None else 0,
    )
    # First: a damaged done.json is refused before anything runs.
    last_eval = Path(out) / "eval" if plan.evaluation is not None else None
    done = [_phase_done(p, last_eval if p is phases[-1] else None) for p in phases]
    remove_dead_json_temporaries(out, phases)
    progress, seconds = Progress(stages), {}
    timing.begin_run()
    timing.save(out)
    status = "interrupted"
    try:
        for kind, i, weight in stages:
            label = "eval" if kind == "eval" else f"phase {phases[i].name} {kind}"
            start = time.perf_counter()
            try:
                if kind == "eval":
                    final_model(plan, out, target)
                    commands.evaluate(plan.evaluation, out)
                else:
                    _phase_stage(phases[i], kind, commands, done[i])
            finally:
                seconds[label] = time.perf_counter() - start
                timing.add(label, seconds[label])
                timing.save(out)
            progress.step(label, weight, timing.stages[label])
        if plan.evaluation is None:
            final_model(plan, out, target)
        status = "finished"
    finally:
        timing.end_run(status)
        timing.save(out)
    return seconds, time.perf_counter() - progress.start


def build_summary(
    config: dict[str, Any],
    version: str,
    plan: Curriculum,
    out: Path,
    target: Any,
    seconds: dict[str, float],
    total: float,
    timing: BuildTiming,
) -> dict[str, Any]:
    """``RUN/summary.json`` of a build into ``out``: the options (``config``, a JSON-ready
    dictionary), the target, the phases, the seconds of each stage this run (``seconds``) and
    in all (``total``), the same summed over every run of the build (``timing``, under
    ``"timing"``), and the eval headline (well and poorly lit, targets, eval set) of
    ``RUN/eval/summary.json`` when the build evaluates, read verified (``perception eval``
    writes it with its checksum; one of an earlier version, without one, is read as it stands).

    Raises
    ------
    ValueError
        ``RUN/eval/summary.json`` is damaged or a link (one line naming it)."""
    evaluation = None
    path = out / "eval" / "summary.json"
    if plan.evaluation is not None and (path.is_file() or path.is_symlink()):
        try:
            summary = read_checked_json(path, accept_unchecked=True)
        except ValueError as exc:
            raise ValueError(f"{exc}; run the build again (its eval writes it anew)") from exc
        evaluation = {k: summary.get(k) for k in ("well_lit", "poorly_lit", "targets", "eval_set")}
    return {
        "version": version,
        "config": config,
        "target": {"name": target.name, "sha256": target.sha256},
        "keypoints_chosen": target.keypoints_chosen,
        "phases": [p.name for p in plan.phases],
        "eval_root_seeds": plan.eval_seeds,
        "stage_seconds": seconds,
        "seconds_this_run": total,
        "timing": timing.summary(),
        "eval": evaluation,
    }
