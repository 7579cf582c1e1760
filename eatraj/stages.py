"""Resumable stage chains: each stage runs once per configuration and is skipped afterwards.

A stage writes into ``out/<name>/`` and, when it completes, records ``out/<name>/stage.json``
with its *key* (the hash of its own configuration chained with the keys of the stages before
it), its summary and its outputs with their SHA-256 (:mod:`eatraj.stage_outputs`), and the
SHA-256 of that record (:mod:`render.checked_records`). On a later run a stage whose
``stage.json`` is intact, holds the same key and whose recorded outputs are intact is skipped
(its recorded summary is reused), so re-running an unchanged chain takes seconds and a changed
setting reruns that stage and every stage after it. A damaged or missing output, or a
``stage.json`` that cannot be trusted (damaged, malformed, or without its checksum: written
before records carried one), reruns the stage and those after it, with one log line naming the
file. ``from_stage`` forces a rerun from a named stage on. After a rerun, the files the previous
run recorded (in an intact ``stage.json``) and this one did not write are removed; no other file
in the stage's directory is touched. A stage directory or a ``stage.json`` that is a symbolic
link is refused before anything is written (a rerun replaces ``stage.json``, and the link is not
the program's to remove).

A failure inside a stage is re-raised as :class:`StageError` naming the stage; the outputs of
the stages before it are untouched.
"""

from __future__ import annotations

import hashlib
import json
import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from eatraj import stage_outputs
from eatraj.config import config_hash
from render.checked_records import read_checked_json, write_checked_json
from render.outputs import dumps_json

MARKER = "stage.json"

log = logging.getLogger("eatraj.stages")


class StageError(ValueError):
    """A stage failed; the message starts with ``stage <name>:``."""


@dataclass(frozen=True)
class Stage:
    """One step of a chain.

    Attributes
    ----------
    name : directory name and the name users pass to ``--from``.
    config : the stage's own configuration (a config dataclass; hashed).
    run : ``run(stage_dir, results) -> summary``; ``results`` maps earlier stage names to
        their summaries. The summary must be JSON-ready.
    job_dirs : ``job_dirs(stage_dir) -> [dir]``, the job directories the last run used (all
        their files are the stage's outputs, rewritten or not); none by default.
    """

    name: str
    config: Any
    run: Callable[[Path, dict[str, dict[str, Any]]], dict[str, Any]]
    job_dirs: Callable[[Path], list[Path]] | None = None


def _chain_key(previous: str, config: Any) -> str:
    return hashlib.sha256(f"{previous}:{config_hash(config)}".encode()).hexdigest()


def read_marker(stage_dir: Path, *, accept_unchecked: bool = False) -> dict[str, Any]:
    """The record ``stage_dir/stage.json`` of the stage's last completed run, its checksum
    verified (:func:`render.checked_records.read_checked_json`). ``accept_unchecked``: one
    without a checksum (written by an earlier version) is returned as it stands, for readers of
    earlier run directories (the benchmarks); the chain itself never reuses one.

    Raises
    ------
    ValueError
        The file is missing, a symbolic link, malformed, damaged, or without its checksum unless
        ``accept_unchecked`` (one line naming it).
    OSError
        The file cannot be read.
    """
    return read_checked_json(stage_dir / MARKER, accept_unchecked=accept_unchecked)


def _trusted_marker(stage_dir: Path, name: str, may_skip: bool) -> dict[str, Any] | None:
    """The verified record of stage ``name``; ``None`` when there is none or it cannot be
    trusted, with one warning naming the file when the stage could have been skipped
    (``may_skip``; a stage that reruns anyway needs none)."""
    path = stage_dir / MARKER
    if not path.exists() and not path.is_symlink():
        return None
    try:
        return read_marker(stage_dir)
    except (ValueError, OSError) as exc:
        if may_skip:
            log.warning("stage %s: %s; rerunning %s and the stages after it", name, exc, name)
        return None


def _reusable(stage_dir: Path, marker: dict[str, Any] | None, key: str, name: str) -> bool:
    """Whether the recorded run of the stage has ``key`` and intact outputs (logs if not)."""
    if marker is None or marker.get("key") != key:
        return False
    damaged = stage_outputs.first_damaged(stage_dir, marker.get("outputs", {}))
    if damaged is not None:
        log.warning(
            "stage %s: its output %s/%s is missing or damaged; rerunning %s and the stages "
            "after it",
            name,
            name,
            damaged,
            name,
        )
        return False
    return True


def _run_stage(
    stage: Stage, stage_dir: Path, key: str, summaries: dict[str, Any], previous: dict[str, str]
) -> dict[str, Any]:
    """Run one stage, record its outputs and remove the stale ones of the previous run."""
    (stage_dir / MARKER).unlink(missing_ok=True)
    stage_dir.mkdir(parents=True, exist_ok=True)
    before = stage_outputs.snapshot(stage_dir, MARKER)
    start = time.perf_counter()
    try:
        summary = json.loads(dumps_json(stage.run(stage_dir, summaries)))
    except (ValueError, RuntimeError, OSError) as exc:
        first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise StageError(f"stage {stage.name}: {first}") from exc
    seconds = time.perf_counter() - start
    jobs = stage.job_dirs(stage_dir) if stage.job_dirs is not None else []
    after = stage_outputs.snapshot(stage_dir, MARKER)
    outputs = stage_outputs.written(stage_dir, before, after, jobs)
    stage_outputs.remove_stale(
        stage_dir, {rel: digest for rel, digest in previous.items() if rel not in outputs}
    )
    record = {"key": key, "seconds": seconds, "summary": summary, "outputs": outputs}
    write_checked_json(stage_dir / MARKER, record)
    return record


def run_chain(
    stages: Sequence[Stage], out: Path, from_stage: str | None = None
) -> dict[str, dict[str, Any]]:
    """Run ``stages`` in order under ``out``; return per stage ``{key, seconds, skipped, summary,
    outputs}``.

    Raises
    ------
    ValueError
        If ``from_stage`` names no stage, or a stage directory or ``stage.json`` is a symbolic
        link (:func:`check_stage_dirs`).
    StageError
        If a stage raises ``ValueError``, ``RuntimeError`` or ``OSError``.
    """
    names = [s.name for s in stages]
    if from_stage is not None and from_stage not in names:
        raise ValueError(f"--from: unknown stage '{from_stage}' (stages: {', '.join(names)})")
    check_stage_dirs(out, names)
    forced = names.index(from_stage) if from_stage is not None else len(names)
    records: dict[str, dict[str, Any]] = {}
    summaries: dict[str, dict[str, Any]] = {}
    key = ""
    for i, stage in enumerate(stages):
        key = _chain_key(key, stage.config)
        stage_dir = Path(out) / stage.name
        marker = _trusted_marker(stage_dir, stage.name, i < forced)
        if i < forced and _reusable(stage_dir, marker, key, stage.name):
            records[stage.name] = {**marker, "skipped": True}
            summaries[stage.name] = marker["summary"]
            continue
        forced = min(forced, i)
        previous = (marker or {}).get("outputs", {})
        record = _run_stage(stage, stage_dir, key, summaries, previous)
        records[stage.name] = {**record, "skipped": False}
        summaries[stage.name] = record["summary"]
    return records


def check_stage_dirs(out: Path, names: Sequence[str]) -> None:
    """Refuse a run directory, stage directory or stage record (``stage.json``) that is a
    symbolic link (nothing is written through a link, and a rerun would remove the record's
    link), or a stage path that is not a directory.

    Raises
    ------
    ValueError
        Naming the path.
    """
    out = Path(out)
    if out.is_symlink():
        raise ValueError(f"--out {out} is a symbolic link; give the directory it points to")
    for name in names:
        path = out / name
        if path.is_symlink():
            raise ValueError(
                f"{path} is a symbolic link; the pipeline writes only inside --out "
                "(remove the link or use another --out)"
            )
        if path.exists() and not path.is_dir():
            raise ValueError(f"{path} exists and is not a directory (the {name} stage's)")
        if (path / MARKER).is_symlink():
            raise ValueError(
                f"{path / MARKER} is a symbolic link, not a record the {name} stage wrote; "
                "remove the link or use another --out"
            )
