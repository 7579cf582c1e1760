"""Run (or resume) the pipeline: the stages of :data:`eatraj.pipeline.STAGES` chained.

Each name in :data:`eatraj.pipeline.STAGES` is a module ``eatraj.pipeline.<name>`` whose
``stage(ctx)`` gives the :class:`eatraj.stages.Stage`; :func:`eatraj.stages.run_chain` runs them
in order, skipping the unchanged ones, and :func:`run_pipeline` writes ``out/summary.json``.
"""

from __future__ import annotations

import dataclasses
import importlib
from pathlib import Path
from typing import Any

from eatraj import package_version, pipeline
from eatraj.config import to_dict
from eatraj.pipeline.context import Context
from eatraj.pipeline_config import PipelineConfig
from eatraj.stages import Stage, check_stage_dirs, run_chain
from render.checked_records import checked_json, read_checked_json
from render.manifest import directory_lock
from render.outputs import RunWriter
from report.pipeline import headline


def build_stages(cfg: PipelineConfig, out: Path) -> list[Stage]:
    """The stage list for ``cfg`` writing under ``out``: one per :data:`eatraj.pipeline.STAGES`.

    Raises
    ------
    OSError
        If the target model or the keypoint model file is missing.
    """
    ctx = Context.create(cfg, out)
    modules = [importlib.import_module(f"{pipeline.__name__}.{name}") for name in pipeline.STAGES]
    return [dataclasses.replace(module.stage(ctx), job_dirs=ctx.job_dirs) for module in modules]


SUMMARY = "summary.json"
REPORT_FILES = {"markdown": "report/report.md", "html": "report/report.html"}
"""The ``report`` entry of every pipeline ``summary.json`` (how a run's own summary is known)."""


def is_pipeline_summary(path: Path) -> bool:
    """Whether ``path`` is a pipeline run's ``summary.json``: a regular file (not a link) whose
    ``report`` entry is :data:`REPORT_FILES`, its checksum intact (:mod:`render.checked_records`).
    One without a checksum counts too when its ``report`` entry is :data:`REPORT_FILES`: it is
    the summary of a version before summaries carried one, known the way that version knew it.
    A damaged one (its checksum does not match) does not."""
    try:
        return read_checked_json(path, accept_unchecked=True).get("report") == REPORT_FILES
    except (OSError, ValueError):
        return False


def check_summary(out: Path) -> None:
    """Refuse an ``out`` whose ``summary.json`` this program's pipeline did not write
    (:func:`is_pipeline_summary`: another command's, a link, unreadable, or damaged), since a run
    removes its previous summary when it starts.

    Raises
    ------
    ValueError
        Naming the file.
    """
    path = Path(out) / SUMMARY
    if not path.exists() and not path.is_symlink():
        return
    if not is_pipeline_summary(path):
        raise ValueError(
            f"--out {out}: {SUMMARY} there is not a pipeline run's summary (another command's "
            "output, a link or a damaged file); move it or choose another --out"
        )


def _stage_records(records: dict[str, dict[str, Any]]) -> dict[str, dict[str, Any]]:
    return {
        name: {
            "seconds": 0.0 if rec["skipped"] else rec["seconds"],
            "skipped": rec["skipped"],
            "seconds_when_run": rec["seconds"],
            "key": rec["key"],
        }
        for name, rec in records.items()
    }


def run_pipeline(cfg: PipelineConfig, out: Path, from_stage: str | None = None) -> dict[str, Any]:
    """Run (or resume) the pipeline into ``out``; write and return ``out/summary.json``.

    The checks come first (stage directories that are links, a ``summary.json`` that is not a
    pipeline run's, the model files); then ``out`` is locked for the run
    (:func:`render.manifest.directory_lock`: a second pipeline into the same ``out`` is refused
    while this one runs) and the previous run's ``summary.json`` removed.

    Raises
    ------
    ValueError
        For an unknown ``from_stage``, a link where a stage directory or ``stage.json`` belongs, a
        ``summary.json`` that is not a pipeline run's, an ``out`` in use by another run; :class:`eatraj.stages.StageError` (a ``ValueError``) naming the
        stage that failed, with the outputs of the earlier stages kept.
    """
    out = Path(out)
    check_stage_dirs(out, pipeline.STAGES)
    check_summary(out)
    stages = build_stages(cfg, out)
    with directory_lock(out):
        check_summary(out)  # again under the lock: only the pipeline's own summary is removed
        (out / SUMMARY).unlink(missing_ok=True)  # it would describe an earlier run
        records = run_chain(stages, out, from_stage)
        summary = _summary(cfg, records)
        with RunWriter(out) as writer:
            writer.write_text(SUMMARY, checked_json(summary))
    return summary


def _summary(cfg: PipelineConfig, records: dict[str, dict[str, Any]]) -> dict[str, Any]:
    stages = _stage_records(records)
    return {
        "version": package_version(),
        "config": to_dict(cfg),
        "stages": stages,
        "total_seconds": sum(s["seconds"] for s in stages.values()),
        "report": REPORT_FILES,
        **headline({name: rec["summary"] for name, rec in records.items()}),
    }
